"""pblfusion's differentiable body model (MJCF via pytorch-kinematics, fast batched kernel)."""

from .model import BodyModel, Kinematics
from .names import COORDINATE_NAMES, KEYPOINT_NAMES, SCALE_NAMES, SEGMENT_NAMES

__all__ = ["BodyModel", "Kinematics", "COORDINATE_NAMES", "KEYPOINT_NAMES", "SCALE_NAMES", "SEGMENT_NAMES"]
