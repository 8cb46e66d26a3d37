"""pblfusion's differentiable body model (MJCF via pytorch-kinematics, fast batched kernel).

``BodyModel`` and ``Kinematics`` are imported lazily so that ``pblfusion.body.names`` (used by the
trial loader and the CLIs) does not pay for importing torch.
"""

from .names import COORDINATE_NAMES, KEYPOINT_NAMES, SCALE_NAMES, SEGMENT_NAMES

__all__ = ["BodyModel", "Kinematics", "COORDINATE_NAMES", "KEYPOINT_NAMES", "SCALE_NAMES", "SEGMENT_NAMES"]


def __getattr__(name):
    if name in ("BodyModel", "Kinematics"):
        from . import model

        return getattr(model, name)
    raise AttributeError(name)
