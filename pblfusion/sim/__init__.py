"""Simulator of pblfusion trials: gait, handheld camera, MeTRAbs-like detector, phone and body-worn IMUs.

The entry point is :mod:`pblfusion.simulate` (``python -m pblfusion.simulate out=DIR``); see
``docs/simulator.md``. Submodules: :mod:`.signals` (smooth random signals with exact derivatives, SO(3)),
:mod:`.gait`, :mod:`.mot`, :mod:`.camera`, :mod:`.detector`, :mod:`.sensors`, :mod:`.config`.
"""

from .gait import GaitMotion, GaitParams, LegParams, draw_gait_params
from .mot import MotMotion, read_mot, write_mot

__all__ = ["GaitMotion", "GaitParams", "LegParams", "draw_gait_params", "MotMotion", "read_mot", "write_mot"]
