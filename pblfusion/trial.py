"""Read, validate and write trials in the format ``pblfusion-trial/1``.

The binding contract is ``TRIAL_FORMAT.md`` (shared with whoever records or simulates trials); its
machine-readable form is ``data_schemas/trial.schema.json`` (the manifest) and ``data_schemas/arrays.md``
(every npz key and CSV column). This module is the only place that reads or writes trial files:

- :func:`load_trial` reads a trial directory into a typed :class:`Trial`. It checks everything before any
  fitting starts and collects *all* problems into one :class:`TrialError` (a ``ValueError``) whose
  ``problems`` each name the file, the field or column, and the offending rows or values. Suspicious but
  legal input (gyro that looks like deg/s, accelerometer in g, a clock offset nobody uses, ...) becomes a
  :class:`TrialWarning` and is kept in ``Trial.warnings``. It never writes anything.
- :func:`write_trial` writes the exact format atomically (temporary directory, validated with
  :func:`load_trial`, then renamed into place), so a refused trial leaves nothing behind.
- ``python -m pblfusion.trial PATH...`` prints a summary of each trial, or its problems on stderr with
  exit status 2.

Every stream keeps its own timestamps and the name of its clock: ``"phone"`` for the video, the phone's
gyro and attitude and the reference; the IMU's ``clock`` for IMU streams (``t_phone = t_imu + delta``).
Quaternions are w, x, y, z everywhere; numpy-side rotations go through
``scipy.spatial.transform.Rotation`` with ``scalar_first=True``.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import difflib
import json
import math
import os
import shutil
import sys
import tempfile
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pandas as pd
import yaml
from scipy.spatial.transform import Rotation

from pblfusion.body.names import COORDINATE_NAMES, KEYPOINT_NAMES, KEYPOINT_SET, SEGMENT_NAMES

__all__ = [
    "FORMAT", "PHONE_CLOCK", "DEFAULT_IMU_CLOCK", "GYRO_COLUMNS", "QUAT_COLUMNS", "ACCEL_COLUMNS",
    "Problem", "TrialError", "TrialWarning", "Camera", "VideoKeypoints", "Stream", "Imu", "Phone",
    "TimeOffset", "Trial", "GroundTruth", "StreamSummary", "VideoSummary", "TrialSummary",
    "load_trial", "write_trial", "load_ground_truth", "load_calibration", "write_calibration",
    "validate_calibration", "main",
]

FORMAT = "pblfusion-trial/1"
PHONE_CLOCK = "phone"
DEFAULT_IMU_CLOCK = "imu"

GYRO_COLUMNS: tuple[str, ...] = ("wx", "wy", "wz")
QUAT_COLUMNS: tuple[str, ...] = ("qw", "qx", "qy", "qz")
ACCEL_COLUMNS: tuple[str, ...] = ("ax", "ay", "az")
IMU_STREAM_KINDS: tuple[str, ...] = ("orientation", "gyro", "accel")
_KIND_COLUMNS = {"gyro": GYRO_COLUMNS, "attitude": QUAT_COLUMNS, "orientation": QUAT_COLUMNS,
                 "accel": ACCEL_COLUMNS}

# Standard layout (TRIAL_FORMAT.md "Layout"); the writer always uses it, the loader follows the manifest.
MANIFEST_FILE = "trial.yaml"
VIDEO_FILE = "video_keypoints.npz"
PHONE_GYRO_FILE = "phone_gyro.csv"
PHONE_ATTITUDE_FILE = "phone_attitude.csv"
REFERENCE_FILE = "reference_angles.csv"
GROUND_TRUTH_DIR = "ground_truth"
NPZ_KEYS: tuple[str, ...] = ("time", "keypoints_3d", "keypoints_2d", "confidence", "names")
#: key -> (ndim, size of the last axis or None, shape as documented)
_NPZ_SHAPES = {"time": (1, None, "(F,)"), "keypoints_3d": (3, 3, "(F, K, 3)"),
               "keypoints_2d": (3, 2, "(F, K, 2)"), "confidence": (2, None, "(F, K)"),
               "names": (1, None, "(K,)")}

# ---- thresholds (each: unit, and where the number comes from) ----------------------------------------
#: Quaternion norms further than this from 1 are refused (TRIAL_FORMAT.md, "Units and frames").
QUAT_NORM_TOL = 1e-3
#: Default clock offset prior when trial.yaml names none: initial guess and bound, seconds.
DEFAULT_OFFSET_INITIAL_S = 0.0
DEFAULT_OFFSET_BOUND_S = 0.5
#: rad/s. A 99th-percentile |w| above this reads as deg/s: +-2000 deg/s (34.9 rad/s) is the full scale of
#: common MEMS gyros and far above human segment rates (shank ~10-15 rad/s at peak in running).
GYRO_DEG_P99_RAD_S = 35.0
#: Ratio of gyro |w| (90th percentile) to the rate implied by the same device's orientation stream that
#: reads as deg/s: 180/pi = 57.3, with a wide window for filter lag, noise and different sample rates.
GYRO_DEG_RATIO_WINDOW = (25.0, 130.0)
#: rad/s. The orientation stream must turn at least this fast (90th percentile) for the ratio test.
GYRO_RATIO_MIN_RATE_RAD_S = 0.2
#: m/s^2. Median |a| of specific force is ~9.81 (gravity included) for human motion: these windows read
#: as g, as milli-g, or as gravity removed.
ACCEL_G_WINDOW = (0.5, 2.0)
ACCEL_MG_WINDOW = (500.0, 2000.0)
ACCEL_NO_GRAVITY_BELOW = 3.0
#: metres. Median per-frame bounding-box diagonal of the 3D keypoints. A person spans ~1-2.5 m; above the
#: maximum it is not metres (MeTRAbs reports millimetres), below the minimum (with >= 10 keypoints) it is
#: not a person in metres either.
MAX_BODY_EXTENT_M = 5.0
MIN_BODY_EXTENT_M = 0.05
#: Fraction of the image diagonal: a median reprojection error of keypoints_3d (with the camera
#: intrinsics) against keypoints_2d above this means intrinsics and keypoints do not belong together.
REPROJECTION_WARN_FRACTION = 0.05
#: rad/s and rad: consecutive orientation samples further apart than both read as a jump (filter reset,
#: frame swap), not motion. Sign flips q -> -q are the same rotation and are never jumps.
ORIENTATION_JUMP_RATE_RAD_S = 35.0
ORIENTATION_JUMP_MIN_RAD = math.radians(20.0)
#: A stream covering less than this fraction of the video (at the initial clock offset) is reported.
MIN_OVERLAP_FRACTION = 0.5
#: seconds. A median sample interval at or above this suggests time in milliseconds.
MAX_MEDIAN_DT_S = 1.0
#: How many offending rows a message lists before it says "... (N in all)".
_MAX_LISTED = 6

_SCHEMA_DIR = Path(__file__).resolve().parent.parent / "data_schemas"
#: pandas >= 3 parses floats exactly by default (and deprecates float_precision); pandas 2 needs
#: "round_trip" for load(write(x)) to be exact.
_CSV_FLOAT_KW: dict[str, Any] = ({} if int(pd.__version__.split(".")[0]) >= 3
                                 else {"float_precision": "round_trip"})


# ======================================================================================================
# Problems
# ======================================================================================================


@dataclass(frozen=True)
class Problem:
    """One thing wrong (or suspicious) in a trial. ``file`` is relative to the trial directory."""

    file: str
    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.field}: {self.message}"


class TrialError(ValueError):
    """A trial was refused. ``problems`` lists every problem found; ``str()`` gives one per line."""

    def __init__(self, directory: str | os.PathLike, problems: Sequence[Problem]):
        self.directory = Path(directory)
        self.problems: list[Problem] = list(problems)
        n = len(self.problems)
        lines = [f"trial {self.directory} refused ({n} problem{'s' if n != 1 else ''}):"]
        lines += [f"  {p}" for p in self.problems]
        super().__init__("\n".join(lines))


class TrialWarning(UserWarning):
    """Legal but suspicious input (e.g. gyro values that look like deg/s)."""


# ======================================================================================================
# Typed trial
# ======================================================================================================


def _quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) w,x,y,z -> (..., 3, 3)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    R = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix()
    return R.reshape(*q.shape[:-1], 3, 3)


@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole intrinsics (pixels) with OpenCV distortion ``k1 k2 p1 p2 k3``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))  # (5,) float64

    def __post_init__(self) -> None:
        d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        if d.shape != (5,):
            raise ValueError(f"Camera.distortion must have 5 values (k1 k2 p1 p2 k3), got {d.shape}")
        object.__setattr__(self, "distortion", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, p_c: np.ndarray) -> np.ndarray:
        """Points in the camera frame (..., 3) metres -> pixels (..., 2), OpenCV model with distortion.

        Points at or behind the camera (z <= 0) project to NaN.
        """
        p = np.asarray(p_c, dtype=np.float64)
        z = np.where(p[..., 2] > 0, p[..., 2], np.nan)
        x, y = p[..., 0] / z, p[..., 1] / z
        k1, k2, p1, p2, k3 = self.distortion
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=-1)

    def to_dict(self) -> dict[str, Any]:
        """The ``camera:`` block of trial.yaml."""
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "distortion": [float(v) for v in self.distortion]}


class _TimeSpan:
    """First and last timestamp and duration of anything with a ``time`` (N,) array, seconds."""

    time: np.ndarray

    @property
    def t0(self) -> float:
        return float(self.time[0])

    @property
    def t1(self) -> float:
        return float(self.time[-1])

    @property
    def duration(self) -> float:
        return self.t1 - self.t0


@dataclass(frozen=True, eq=False)
class VideoKeypoints(_TimeSpan):
    """Per-frame keypoints from the video (phone clock).

    time: (F,) float64 seconds, phone clock, strictly increasing.
    keypoints_3d: (F, K, 3) float32 metres, camera frame {c} (OpenCV: x right, y down, z forward).
    keypoints_2d: (F, K, 2) float32 pixels (u right, v down).
    confidence: (F, K) float32 in [0, 1]; 0 = not detected (then the keypoints are NaN).
    names: K keypoint names, a subset of ``KEYPOINT_NAMES`` (bml_movi_87) in any order.
    """

    time: np.ndarray
    keypoints_3d: np.ndarray
    keypoints_2d: np.ndarray
    confidence: np.ndarray
    names: tuple[str, ...]
    path: str | None = None          # relative to the trial directory, as in trial.yaml
    clock: str = PHONE_CLOCK

    def __post_init__(self) -> None:
        object.__setattr__(self, "time", np.asarray(self.time, dtype=np.float64))
        object.__setattr__(self, "keypoints_3d", np.asarray(self.keypoints_3d, dtype=np.float32))
        object.__setattr__(self, "keypoints_2d", np.asarray(self.keypoints_2d, dtype=np.float32))
        object.__setattr__(self, "confidence", np.asarray(self.confidence, dtype=np.float32))
        object.__setattr__(self, "names", tuple(str(n) for n in self.names))
        if self.time.ndim != 1:
            raise ValueError(f"VideoKeypoints.time must be (F,), got shape {self.time.shape}")
        F, K = self.time.shape[0], len(self.names)
        for key, arr, shape in (("keypoints_3d", self.keypoints_3d, (F, K, 3)),
                                ("keypoints_2d", self.keypoints_2d, (F, K, 2)),
                                ("confidence", self.confidence, (F, K))):
            if arr.shape != shape:
                raise ValueError(f"VideoKeypoints.{key} has shape {arr.shape}, expected {shape} "
                                 f"(F={F} frames from time, K={K} names)")

    @property
    def keypoint_indices(self) -> np.ndarray:
        """(K,) int64: index of each of ``names`` in ``KEYPOINT_NAMES`` (the model's marker order)."""
        return np.array([_KEYPOINT_INDEX[n] for n in self.names], dtype=np.int64)

    @property
    def n_frames(self) -> int:
        return int(self.time.shape[0])

    @property
    def n_keypoints(self) -> int:
        return len(self.names)

    @property
    def detected(self) -> np.ndarray:
        """(F, K) bool: confidence > 0 and both 3D and 2D keypoints finite."""
        return ((self.confidence > 0) & np.isfinite(self.keypoints_3d).all(-1)
                & np.isfinite(self.keypoints_2d).all(-1))


_KEYPOINT_INDEX = {n: i for i, n in enumerate(KEYPOINT_NAMES)}


@dataclass(frozen=True, eq=False)
class Stream(_TimeSpan):
    """A CSV time series on one clock.

    time: (N,) float64 seconds on ``clock``, strictly increasing.
    values: (N, C) float64, the columns after ``time`` (NaN = missing sample).
    columns: the C column names, e.g. ("wx", "wy", "wz"); quaternion streams ("qw", "qx", "qy", "qz")
        are unit norm (renormalised by the loader).
    path: file relative to the trial directory, as in trial.yaml (None for streams built in memory).
    clock: "phone" for phone streams and the reference, the IMU's clock name for IMU streams. The writer
        does not consult it: where a stream is written decides its clock.
    """

    time: np.ndarray
    values: np.ndarray
    columns: tuple[str, ...]
    path: str | None = None
    clock: str = PHONE_CLOCK

    def __post_init__(self) -> None:
        t = np.asarray(self.time, dtype=np.float64)
        v = np.asarray(self.values, dtype=np.float64)
        cols = tuple(str(c) for c in self.columns)
        if t.ndim != 1:
            raise ValueError(f"Stream.time must be (N,), got shape {t.shape}")
        if v.ndim == 1 and len(cols) == 1:
            v = v[:, None]
        if v.shape != (t.shape[0], len(cols)):
            raise ValueError(f"Stream.values must be (N, C) = ({t.shape[0]}, {len(cols)}) for columns "
                             f"{cols}, got shape {v.shape}")
        object.__setattr__(self, "time", t)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "columns", cols)

    def __len__(self) -> int:
        return int(self.time.shape[0])

    def column(self, name: str) -> np.ndarray:
        """(N,) values of one column."""
        return self.values[:, self.columns.index(name)]

    @property
    def complete(self) -> np.ndarray:
        """(N,) bool: rows whose values are all finite."""
        return np.isfinite(self.values).all(axis=1)

    @property
    def median_dt(self) -> float:
        return float(np.median(np.diff(self.time))) if len(self) > 1 else math.nan

    @property
    def rate_hz(self) -> float:
        """Median sample rate, Hz."""
        return 1.0 / self.median_dt if len(self) > 1 else math.nan


@dataclass(frozen=True, eq=False)
class Imu:
    """One body-worn IMU. Streams are on ``clock``; ``orientation`` is R_n's (wxyz), ``gyro`` w_s (rad/s),
    ``accel`` specific force in {s} (m/s^2, gravity included)."""

    name: str
    segment: str
    clock: str = DEFAULT_IMU_CLOCK
    orientation: Stream | None = None
    gyro: Stream | None = None
    accel: Stream | None = None

    def streams(self) -> Iterator[tuple[str, Stream]]:
        """(kind, stream) for each stream present: kind in orientation, gyro, accel."""
        for kind in IMU_STREAM_KINDS:
            s = getattr(self, kind)
            if s is not None:
                yield kind, s


@dataclass(frozen=True, eq=False)
class Phone:
    """The phone's own sensors (phone clock). ``gyro``: w_d in the phone's sensor axes {d} (rad/s);
    ``attitude``: R_nd (wxyz); ``q_dc_wxyz``: R_dc, the camera axes in the sensor axes (identity: the
    sensor axes are the camera axes)."""

    gyro: Stream | None = None
    attitude: Stream | None = None
    q_dc_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_dc_wxyz", np.asarray(self.q_dc_wxyz, dtype=np.float64).reshape(4))

    @property
    def R_dc(self) -> np.ndarray:
        """(3, 3): maps camera-frame vectors to phone-sensor-frame vectors (v_d = R_dc v_c)."""
        return _quat_to_matrix(self.q_dc_wxyz)


@dataclass(frozen=True)
class TimeOffset:
    """Prior on one clock's offset delta (t_phone = t_imu + delta): initial guess and bound, seconds."""

    initial_s: float = DEFAULT_OFFSET_INITIAL_S
    bound_s: float = DEFAULT_OFFSET_BOUND_S

    def to_dict(self) -> dict[str, float]:
        return {"initial_s": float(self.initial_s), "bound_s": float(self.bound_s)}


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """The truth of a simulated trial (``ground_truth/``), for evaluation only; the fit never reads it.

    angles: Stream on the phone clock, columns = the 40 ``COORDINATE_NAMES`` (degrees for rotations,
        metres for pelvis_tx/ty/tz).
    calibration: the calibration.yaml document (data_schemas/calibration.schema.json).
    camera_orientation: optional Stream of the true R_nc, columns ("qw", "qx", "qy", "qz").
    """

    angles: Stream
    calibration: dict[str, Any]
    camera_orientation: Stream | None = None


@dataclass(frozen=True, eq=False)
class Trial:
    """A validated trial. Build one with :func:`load_trial`; write one with :meth:`write`.

    time_offsets holds one TimeOffset for every clock an IMU uses (defaults where trial.yaml gives
    none). manifest is trial.yaml as read (extension keys included). warnings lists legal but suspicious
    input found while loading.
    """

    dir: Path
    id: str
    camera: Camera
    video: VideoKeypoints
    phone: Phone = field(default_factory=Phone)
    imus: list[Imu] = field(default_factory=list)
    time_offsets: dict[str, TimeOffset] = field(default_factory=dict)
    reference: Stream | None = None
    subject: str | None = None
    population: str | None = None
    ground_truth_dir: Path | None = None
    manifest: dict[str, Any] = field(default_factory=dict)
    warnings: list[Problem] = field(default_factory=list)

    @property
    def t0(self) -> float:
        """First video frame time, phone clock, seconds."""
        return self.video.t0

    @property
    def t1(self) -> float:
        """Last video frame time, phone clock, seconds."""
        return self.video.t1

    @property
    def duration(self) -> float:
        """Video duration t1 - t0, seconds."""
        return self.video.duration

    @property
    def clocks(self) -> tuple[str, ...]:
        """Clock names used by the IMUs, in order of first use."""
        return tuple(dict.fromkeys(imu.clock for imu in self.imus))

    def imu(self, name: str) -> Imu:
        for imu in self.imus:
            if imu.name == name:
                return imu
        raise KeyError(f"trial {self.id} has no IMU {name!r}; IMUs: {[i.name for i in self.imus]}")

    def streams(self) -> Iterator[tuple[str, Stream]]:
        """(label, stream) for every CSV stream: phone.gyro, phone.attitude, imus.<name>.<kind>,
        reference."""
        if self.phone.gyro is not None:
            yield "phone.gyro", self.phone.gyro
        if self.phone.attitude is not None:
            yield "phone.attitude", self.phone.attitude
        for imu in self.imus:
            for kind, s in imu.streams():
                yield f"imus.{imu.name}.{kind}", s
        if self.reference is not None:
            yield "reference", self.reference

    def offset(self, clock: str) -> TimeOffset:
        """The offset prior of a clock (the phone clock: exactly 0)."""
        if clock == PHONE_CLOCK:
            return TimeOffset(0.0, 0.0)
        return self.time_offsets.get(clock, TimeOffset())

    def summary(self) -> TrialSummary:
        """Rates, durations, overlaps with the video (phone clock), gaps, NaN counts and warnings."""
        return _summarise(self)

    def write(self, directory: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write this trial (standard layout) with :func:`write_trial`; ground truth is not copied."""
        m = copy.deepcopy(self.manifest)
        m["id"] = self.id
        for key in ("subject", "population"):
            if getattr(self, key) is None:
                m.pop(key, None)
            else:
                m[key] = getattr(self, key)
        m["camera"] = {**(m.get("camera") or {}), **self.camera.to_dict()}
        m["phone"] = {**(m.get("phone") or {}),
                      "camera_in_device_wxyz": [float(v) for v in self.phone.q_dc_wxyz]}
        raw = {e.get("name"): e for e in (m.get("imus") or []) if isinstance(e, dict)}
        m["imus"] = [{**raw.get(i.name, {}), "name": i.name, "segment": i.segment, "clock": i.clock}
                     for i in self.imus]
        m["time_offsets"] = {c: o.to_dict() for c, o in self.time_offsets.items() if c != PHONE_CLOCK}
        return write_trial(directory, manifest=m, video=self.video, phone_gyro=self.phone.gyro,
                           phone_attitude=self.phone.attitude,
                           imus={i.name: dict(i.streams()) for i in self.imus},
                           reference=self.reference, overwrite=overwrite)


# ======================================================================================================
# Summary
# ======================================================================================================


@dataclass(frozen=True)
class StreamSummary:
    """One CSV stream. t0/t1 on the stream's own clock; overlap with the video on the phone clock at
    the clock's initial offset. longest_gap_s: longest interval between consecutive complete rows;
    dropped_estimate: samples missing from the timestamps, sum(round(dt / median dt) - 1)."""

    label: str
    file: str | None
    clock: str
    columns: tuple[str, ...]
    rows: int
    t0: float
    t1: float
    duration_s: float
    rate_hz: float
    nan_rows: int
    longest_gap_s: float
    dropped_estimate: int
    overlap_s: float
    overlap_fraction: float


@dataclass(frozen=True)
class VideoSummary:
    file: str | None
    frames: int
    keypoints: int
    t0: float
    t1: float
    duration_s: float
    rate_hz: float
    dropped_estimate: int
    longest_gap_s: float
    frames_without_detections: int
    missing_detection_fraction: float


@dataclass(frozen=True)
class TrialSummary:
    id: str
    dir: str
    subject: str | None
    population: str | None
    camera: dict[str, Any]
    video: VideoSummary
    streams: list[StreamSummary]
    time_offsets: dict[str, dict[str, Any]]
    warnings: list[str]

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable (NaN becomes None)."""
        return _json_safe(dataclasses.asdict(self))

    def format(self) -> str:
        """Human-readable text, as printed by ``python -m pblfusion.trial``."""
        v, c = self.video, self.camera
        out = [f"trial {self.id}  ({self.dir})"]
        if self.subject or self.population:
            out.append(f"  subject {self.subject or '-'}   population {self.population or '-'}")
        out.append(f"  camera {c['width']}x{c['height']} px  fx {c['fx']:g}  fy {c['fy']:g}  "
                   f"cx {c['cx']:g}  cy {c['cy']:g}  distortion {c['distortion']}")
        out.append(f"  video  {v.file}: {v.frames} frames x {v.keypoints} keypoints, phone clock "
                   f"{v.t0:.3f} .. {v.t1:.3f} s ({v.duration_s:.3f} s), {v.rate_hz:.2f} Hz, "
                   f"~{v.dropped_estimate} dropped frames, longest gap {v.longest_gap_s:.3f} s, "
                   f"{v.frames_without_detections} frames without detections, "
                   f"{100 * v.missing_detection_fraction:.1f}% detections missing")
        if self.streams:
            out.append("  streams (t0 .. t1 on the stream's clock; overlap with the video on the phone "
                       "clock at the initial offset):")
            header = ("label", "file", "clock", "rows", "rate Hz", "t0 .. t1 s", "dur s", "overlap",
                      "NaN rows", "longest gap s", "dropped")
            rows = [header] + [(s.label, s.file or "-", s.clock, str(s.rows), f"{s.rate_hz:.2f}",
                                f"{s.t0:.3f} .. {s.t1:.3f}", f"{s.duration_s:.3f}",
                                f"{s.overlap_s:.3f} s ({100 * s.overlap_fraction:.0f}%)",
                                str(s.nan_rows), f"{s.longest_gap_s:.3f}", str(s.dropped_estimate))
                               for s in self.streams]
            widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
            out += ["    " + "  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip() for r in rows]
        else:
            out.append("  streams: none (video-only trial)")
        for clock, o in self.time_offsets.items():
            out.append(f"  clock {clock}: initial_s {o['initial_s']:g}, bound_s {o['bound_s']:g} "
                       f"(IMUs {', '.join(o['imus'])})")
        out.append(f"  warnings: {len(self.warnings) or 'none'}")
        out += [f"    {w}" for w in self.warnings]
        return "\n".join(out)

    def __str__(self) -> str:
        return self.format()


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _time_stats(time: np.ndarray, complete: np.ndarray) -> tuple[float, float, int]:
    """(median dt, longest gap between complete rows, dropped-sample estimate) for (N,) times."""
    if time.shape[0] < 2:
        return math.nan, math.nan, 0
    dt = np.diff(time)
    med = float(np.median(dt))
    tc = time[complete]
    longest = float(np.max(np.diff(tc))) if tc.shape[0] >= 2 else math.nan
    dropped = int(np.sum(np.maximum(np.rint(dt / med) - 1.0, 0.0))) if med > 0 else 0
    return med, longest, dropped


def _summarise(trial: Trial) -> TrialSummary:
    v = trial.video
    det = v.detected
    med, longest, dropped = _time_stats(v.time, det.any(axis=1))
    video = VideoSummary(file=v.path, frames=v.n_frames, keypoints=v.n_keypoints, t0=v.t0, t1=v.t1,
                         duration_s=v.duration, rate_hz=1.0 / med if med > 0 else math.nan,
                         dropped_estimate=dropped, longest_gap_s=longest,
                         frames_without_detections=int((~det.any(axis=1)).sum()),
                         missing_detection_fraction=float(1.0 - det.mean()) if det.size else 1.0)
    streams = []
    for label, s in trial.streams():
        med, longest, dropped = _time_stats(s.time, s.complete)
        shift = trial.offset(s.clock).initial_s
        overlap = max(0.0, min(s.t1 + shift, v.t1) - max(s.t0 + shift, v.t0))
        streams.append(StreamSummary(
            label=label, file=s.path, clock=s.clock, columns=s.columns, rows=len(s), t0=s.t0, t1=s.t1,
            duration_s=s.duration, rate_hz=1.0 / med if med > 0 else math.nan,
            nan_rows=int((~s.complete).sum()), longest_gap_s=longest, dropped_estimate=dropped,
            overlap_s=overlap, overlap_fraction=overlap / v.duration if v.duration > 0 else 0.0))
    offsets = {c: {**o.to_dict(), "imus": [i.name for i in trial.imus if i.clock == c]}
               for c, o in trial.time_offsets.items()}
    return TrialSummary(id=trial.id, dir=str(trial.dir), subject=trial.subject,
                        population=trial.population, camera=trial.camera.to_dict(), video=video,
                        streams=streams, time_offsets=offsets, warnings=[str(w) for w in trial.warnings])


# ======================================================================================================
# Schemas
# ======================================================================================================


@lru_cache(maxsize=None)
def _schema(name: str) -> dict[str, Any]:
    path = _SCHEMA_DIR / name
    if not path.is_file():
        raise FileNotFoundError(f"schema {path} not found: pblfusion.trial reads its schemas from the "
                                f"project's data_schemas/ directory")
    with path.open() as f:
        return json.load(f)


def _json_path(parts: Sequence[Any]) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


def _suggest(value: Any, choices: Sequence[str]) -> str:
    close = difflib.get_close_matches(str(value), list(choices), n=3, cutoff=0.6)
    return f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""


#: Common names of IMU placements -> the body-model segment (for messages only).
_SEGMENT_ALIASES = {"thigh": "femur", "upper_leg": "femur", "upperleg": "femur", "shank": "tibia",
                    "shin": "tibia", "lower_leg": "tibia", "lowerleg": "tibia", "leg": "tibia",
                    "foot": "calcn", "heel": "calcn", "toe": "toes", "upper_arm": "humerus",
                    "upperarm": "humerus", "arm": "humerus", "forearm": "radius", "wrist": "hand",
                    "trunk": "torso", "chest": "torso", "sternum": "torso", "back": "torso",
                    "hip": "pelvis", "hips": "pelvis", "sacrum": "pelvis", "waist": "pelvis"}


def _segment_hint(value: Any) -> str:
    v, side = str(value).lower().replace("-", "_"), ""
    if v[-2:] in ("_r", "_l"):
        v, side = v[:-2], v[-2:]
    base = _SEGMENT_ALIASES.get(v)
    if base is None:
        return _suggest(value, SEGMENT_NAMES)
    cands = [base] if base in SEGMENT_NAMES else [base + s for s in ((side,) if side else ("_r", "_l"))]
    return f" (an IMU on the {v.replace('_', ' ')} belongs on segment {' or '.join(map(repr, cands))})"


def _schema_problems(doc: Any, schema_name: str, file: str) -> list[Problem]:
    """Validate ``doc`` against a schema in data_schemas/; one readable Problem per violation."""
    validator = jsonschema.Draft202012Validator(_schema(schema_name))
    problems = []
    for e in sorted(validator.iter_errors(doc), key=lambda e: [str(p) for p in e.absolute_path]):
        path = list(e.absolute_path)
        inst, val, kw = e.instance, e.validator_value, e.validator
        if kw == "required":
            missing = [k for k in val if not (isinstance(inst, dict) and k in inst)]
            for k in missing:
                problems.append(Problem(file, _json_path(path + [k]), "required field is missing"))
            continue
        where = _json_path(path)
        if kw == "const":
            msg = f"must be exactly {val!r}, got {inst!r}"
            if path == ["format"]:
                msg += f" (this loader reads format {FORMAT!r} only)"
        elif kw == "enum":
            if path and path[-1] == "segment":
                msg = (f"{inst!r} is not a segment of the body model{_segment_hint(inst)}; segments: "
                       f"{', '.join(val)}")
            else:
                msg = f"{inst!r} is not one of {list(val)}{_suggest(inst, [str(x) for x in val])}"
        elif kw == "pattern":
            msg = f"{inst!r} does not match {val}"
            if path and path[-1] == "name":
                msg += " (lowercase letters, digits and underscores only)"
        elif kw == "type":
            msg = f"must be of type {val}, got {type(inst).__name__} {inst!r}"
            if val == "string" and not isinstance(inst, (dict, list)):
                msg += " (quote it in YAML)"
        elif kw in ("exclusiveMinimum", "minimum"):
            op = ">" if kw == "exclusiveMinimum" else ">="
            msg = f"must be {op} {val}, got {inst!r}"
            if path and path[0] == "camera":
                msg += " (camera intrinsics are positive pixel values)"
        elif kw in ("minItems", "maxItems"):
            n = len(inst) if isinstance(inst, list) else "?"
            lo, hi = e.schema.get("minItems"), e.schema.get("maxItems")
            want = f"exactly {lo}" if lo == hi else f"{kw} {val}"
            msg = f"must have {want} items, got {n}: {inst!r}"
        elif kw == "minLength":
            msg = "must not be empty"
        else:
            msg = e.message
        problems.append(Problem(file, where, msg))
    return problems


# ======================================================================================================
# Loading
# ======================================================================================================


def _rows(idx: Sequence[int] | np.ndarray, unit: str = "line") -> str:
    """'lines 3, 4, 9' / 'frames 0, 5, ... (40 in all)'."""
    idx = [int(i) for i in idx]
    shown = ", ".join(str(i) for i in idx[:_MAX_LISTED])
    more = f", ... ({len(idx)} in all)" if len(idx) > _MAX_LISTED else ""
    return f"{unit}{'s' if len(idx) != 1 else ''} {shown}{more}"


def _fmt(x: float) -> str:
    return f"{x:.6g}"


class _Checker:
    """Collects problems and warnings while reading one trial directory."""

    def __init__(self, directory: Path):
        self.dir = directory
        self.problems: list[Problem] = []
        self.warnings: list[Problem] = []
        self.lines: dict[str, np.ndarray] = {}  # CSV file -> (N,) line number of each data row

    def error(self, file: str, field_: str, message: str) -> None:
        self.problems.append(Problem(file, field_, message))

    def warn(self, file: str, field_: str, message: str) -> None:
        self.warnings.append(Problem(file, field_, message))

    # ---- paths ---------------------------------------------------------------------------------------

    def resolve(self, rel: Any, where: str, *, required: bool) -> Path | None:
        """A manifest path -> an existing file inside the trial directory, or None (problem recorded)."""
        if not isinstance(rel, str) or not rel:
            return None  # reported by the schema
        p = Path(rel)
        if p.is_absolute() or rel.startswith("~"):
            self.error(MANIFEST_FILE, where, f"path {rel!r} is absolute; every path must be relative to "
                                             f"the trial directory and stay inside it")
            return None
        norm = os.path.normpath(rel)
        if norm == ".." or norm.startswith(".." + os.sep):
            self.error(MANIFEST_FILE, where, f"path {rel!r} leaves the trial directory; every path must "
                                             f"stay inside it")
            return None
        full = self.dir / p
        if not full.exists():
            self.error(MANIFEST_FILE, where, f"file {rel!r} does not exist in {self.dir}" + (
                " (required)" if required else
                f" (remove {where} from {MANIFEST_FILE} if this stream was not recorded)"))
            return None
        real = full.resolve()
        if not real.is_relative_to(self.dir.resolve()):
            self.error(MANIFEST_FILE, where, f"path {rel!r} resolves (through a symbolic link) to {real}, "
                                             f"outside the trial directory")
            return None
        if not full.is_file():
            self.error(MANIFEST_FILE, where, f"path {rel!r} is not a regular file")
            return None
        return full

    # ---- time ----------------------------------------------------------------------------------------

    def check_time(self, file: str, field_: str, t: np.ndarray, rows: np.ndarray, unit: str) -> bool:
        """t: (N,) float64; rows: (N,) the line/frame number of each sample (for messages)."""
        ok = True
        bad = ~np.isfinite(t)
        if bad.any():
            self.error(file, field_, f"missing or non-numeric time at {_rows(rows[bad], unit)}")
            return False
        dt = np.diff(t)
        dup = np.flatnonzero(dt == 0)
        if dup.size:
            ex = "; ".join(f"{unit} {rows[i + 1]} repeats {unit} {rows[i]} (t = {_fmt(t[i])} s)"
                           for i in dup[:3])
            self.error(file, field_, f"duplicate timestamps at {_rows(rows[dup + 1], unit)}: {ex}; "
                                     f"time must be strictly increasing")
            ok = False
        back = np.flatnonzero(dt < 0)
        if back.size:
            ex = "; ".join(f"{unit} {rows[i + 1]} has {_fmt(t[i + 1])} s after {_fmt(t[i])} s"
                           for i in back[:3])
            self.error(file, field_, f"time goes backwards at {_rows(rows[back + 1], unit)}: {ex}; "
                                     f"time must be strictly increasing")
            ok = False
        if ok and t.shape[0] >= 2 and float(np.median(dt)) >= MAX_MEDIAN_DT_S:
            self.warn(file, field_, f"median sample interval is {_fmt(float(np.median(dt)))} s "
                                    f"({_fmt(1 / float(np.median(dt)))} Hz): is time in milliseconds? "
                                    f"time must be seconds")
        return ok

    # ---- CSV -----------------------------------------------------------------------------------------

    def read_csv(self, rel: str, path: Path, columns: tuple[str, ...] | None, clock: str,
                 *, allowed: Sequence[str] | None = None) -> Stream | None:
        """Read ``time`` + ``columns`` (or, when columns is None, any non-empty subset of ``allowed``)."""
        want = f"time,{','.join(columns)}" if columns else "time,<names>"
        try:
            with path.open(newline="", encoding="utf-8-sig") as f:
                first = f.readline()
        except (OSError, UnicodeDecodeError) as exc:
            self.error(rel, "(file)", f"cannot be read as UTF-8 text: {exc}")
            return None
        if not first.strip():
            self.error(rel, "(header)", f"file is empty or starts with a blank line; expected the "
                                        f"header row {want!r}")
            return None
        header = [h.strip() for h in next(csv.reader([first]))]
        if all(_is_number(h) for h in header):
            self.error(rel, "(header)", f"no header row: line 1 is data ({first.strip()[:60]!r}); "
                                        f"expected the header row {want!r}")
            return None
        ok = True
        if header[0] != "time":
            where = (f"'time' is column {header.index('time') + 1}" if "time" in header
                     else "there is no 'time' column")
            self.error(rel, "time", f"the first column must be 'time', got {header[0]!r} ({where}); "
                                    f"header is {','.join(header)!r}, expected {want!r}")
            ok = False
        dups = sorted({h for h in header if header.count(h) > 1})
        if dups:
            self.error(rel, ",".join(dups), f"duplicate column names {dups} in header {','.join(header)!r}")
            ok = False
        data_cols = [h for h in header if h != "time"]
        if columns is not None:
            missing = [c for c in columns if c not in header]
            extra = [c for c in data_cols if c not in columns]
            if missing:
                self.error(rel, ",".join(missing),
                           f"missing column{'s' if len(missing) > 1 else ''} {missing}: header is "
                           f"{','.join(header)!r}, expected {want!r}")
                ok = False
            if extra:
                self.error(rel, ",".join(extra),
                           f"unexpected column{'s' if len(extra) > 1 else ''} {extra}: header is "
                           f"{','.join(header)!r}, expected {want!r}")
                ok = False
            use = list(columns)
        else:
            assert allowed is not None
            unknown = [c for c in data_cols if c not in allowed]
            for c in unknown:
                self.error(rel, c, f"{c!r} is not a coordinate of the body model{_suggest(c, allowed)}")
            if not data_cols:
                self.error(rel, "(header)", "no data columns after 'time'")
            ok = ok and not unknown and bool(data_cols)
            use = data_cols
        try:
            df = pd.read_csv(path, skipinitialspace=True, skip_blank_lines=False,
                             encoding="utf-8-sig", **_CSV_FLOAT_KW)
        except (pd.errors.ParserError, ValueError, UnicodeDecodeError) as exc:
            self.error(rel, "(rows)", f"cannot be parsed as CSV: {exc}")
            return None
        df.columns = [str(c).strip() for c in df.columns]
        df = df.loc[:, ~df.columns.duplicated()]
        lines = df.index.to_numpy() + 2  # header is line 1
        empty = df.isna().all(axis=1).to_numpy()  # blank lines
        df, lines = df[~empty], lines[~empty]
        self.lines[rel] = lines
        if len(df) < 2:
            self.error(rel, "(rows)", f"{len(df)} data row{'s' if len(df) != 1 else ''}; a stream needs "
                                      f"at least 2")
            return None
        numeric = {}
        for c in ["time"] + [c for c in use if c in df.columns]:
            if c not in df.columns:
                continue
            col = df[c]
            if col.dtype.kind not in "fi":
                num = pd.to_numeric(col, errors="coerce")
                bad = (num.isna() & col.notna()).to_numpy()
                if bad.any():
                    vals = ", ".join(repr(v) for v in col[bad].head(3))
                    self.error(rel, c, f"non-numeric values at {_rows(lines[bad])}: {vals}")
                    ok = False
                col = num
            numeric[c] = col.to_numpy(dtype=np.float64)
        if "time" not in numeric:
            return None
        t = numeric["time"]
        ok = self.check_time(rel, "time", t, lines, "line") and ok
        for c in use:
            if c in numeric:
                inf = np.isinf(numeric[c])
                if inf.any():
                    self.error(rel, c, f"infinite values at {_rows(lines[inf])} (write NaN or leave the "
                                       f"cell empty for a missing sample)")
                    ok = False
        if not ok:
            return None
        values = np.stack([numeric[c] for c in use], axis=1)
        if columns == QUAT_COLUMNS:
            values = self.unit_quaternions(rel, values, lines)
            if values is None:
                return None
        return Stream(time=t, values=values, columns=tuple(use), path=rel, clock=clock)

    def unit_quaternions(self, rel: str, q: np.ndarray, lines: np.ndarray) -> np.ndarray | None:
        """(N, 4) wxyz -> renormalised, or None when a norm is zero or off by more than QUAT_NORM_TOL.
        Rows with NaN stay NaN (missing samples)."""
        norm = np.linalg.norm(q, axis=1)
        finite = np.isfinite(norm)
        zero = finite & (norm == 0)
        off = finite & ~zero & (np.abs(norm - 1.0) > QUAT_NORM_TOL)
        cols = ",".join(QUAT_COLUMNS)
        if zero.any():
            self.error(rel, cols, f"quaternion of zero norm at {_rows(lines[zero])}; a missing sample must "
                                  f"be NaN, not 0,0,0,0")
        if off.any():
            ex = ", ".join(_fmt(n) for n in norm[off][:3])
            self.error(rel, cols, f"quaternion norm differs from 1 by more than {QUAT_NORM_TOL:g} at "
                                  f"{_rows(lines[off])} (norms {ex}); quaternions are w,x,y,z, unit norm")
        if zero.any() or off.any():
            return None
        return q / norm[:, None]

    # ---- video ---------------------------------------------------------------------------------------

    def read_video(self, rel: str, path: Path) -> VideoKeypoints | None:
        try:
            npz = np.load(path, allow_pickle=False)
        except Exception as exc:  # zipfile.BadZipFile, OSError, ValueError: all mean "not an npz"
            self.error(rel, "(file)", f"cannot be read as a numpy .npz archive: {exc}")
            return None
        with npz:
            present = list(npz.files)
            arrays: dict[str, np.ndarray] = {}
            for key in NPZ_KEYS:
                if key not in present:
                    self.error(rel, key, f"required key missing; the archive has keys {present}, expected "
                                         f"{list(NPZ_KEYS)}")
                    continue
                try:
                    arrays[key] = npz[key]
                except ValueError as exc:
                    hint = (" (save names as a string array: np.array(names, dtype=str))"
                            if key == "names" else "")
                    self.error(rel, key, f"cannot be loaded without pickle: {exc}{hint}")
        ok = len(arrays) == len(NPZ_KEYS)
        # ranks and dtypes, key by key
        for key, arr in list(arrays.items()):
            ndim, last, shape_txt = _NPZ_SHAPES[key]
            if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
                self.error(rel, key, f"shape {arr.shape}, expected {shape_txt}")
                del arrays[key]
                ok = False
                continue
            if key == "names":
                if arr.dtype.kind not in "US":
                    self.error(rel, key, f"dtype {arr.dtype}, expected strings (np.array(names, dtype=str))")
                    del arrays[key]
                    ok = False
            elif key == "time":
                if arr.dtype != np.float64:
                    hint = (" (integer timestamps are usually milliseconds or frame indices)"
                            if arr.dtype.kind in "iu" else "")
                    self.error(rel, key, f"dtype {arr.dtype}, expected float64 seconds{hint}")
                    del arrays[key]
                    ok = False
            elif arr.dtype.kind != "f":
                self.error(rel, key, f"dtype {arr.dtype}, expected float32")
                del arrays[key]
                ok = False
        # F and K must agree between keys
        dims = {k: tuple(d for d in ("F", "K") if d in txt) for k, (_, _, txt) in _NPZ_SHAPES.items()}
        for dim in ("F", "K"):
            sizes = {k: arrays[k].shape[dims[k].index(dim)] for k in arrays if dim in dims[k]}
            if len(set(sizes.values())) > 1:
                ref = "time" if dim == "F" and "time" in sizes else ("names" if "names" in sizes
                                                                     else next(iter(sizes)))
                for k, n in sizes.items():
                    if n != sizes[ref]:
                        what = "frames" if dim == "F" else "keypoints"
                        self.error(rel, k, f"shape {arrays[k].shape} has {dim}={n} {what}, but {ref} has "
                                           f"{dim}={sizes[ref]} (shape {arrays[ref].shape})")
                ok = False
        if "names" in arrays:
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in arrays["names"].tolist()]
            unknown = [n for n in names if n not in _KEYPOINT_INDEX]
            if unknown:
                ex = "; ".join(f"{n!r}{_suggest(n, KEYPOINT_NAMES)}" for n in unknown[:_MAX_LISTED])
                self.error(rel, "names", f"{len(unknown)} name{'s' if len(unknown) > 1 else ''} not in "
                                         f"keypoint set {KEYPOINT_SET!r}: {ex}")
                ok = False
            dups = sorted({n for n in names if names.count(n) > 1})
            if dups:
                self.error(rel, "names", f"duplicate keypoint names {dups}")
                ok = False
        if "time" in arrays:
            t = arrays["time"]
            if t.shape[0] < 2:
                self.error(rel, "time", f"{t.shape[0]} frame(s); a trial needs at least 2")
                ok = False
            else:
                ok = self.check_time(rel, "time", t, np.arange(t.shape[0]), "frame") and ok
        if "confidence" in arrays:
            c = arrays["confidence"]
            bad = ~((c >= 0) & (c <= 1))
            if bad.any():
                f_idx, k_idx = np.nonzero(bad)
                label = (lambda k: f"{k} ({names[k]})") if "names" in arrays else str
                ex = ", ".join(f"frame {f} keypoint {label(k)}: {_fmt(float(c[f, k]))}"
                               for f, k in zip(f_idx[:3], k_idx[:3]))
                self.error(rel, "confidence", f"{int(bad.sum())} values outside [0, 1] or NaN at "
                                              f"{_rows(np.unique(f_idx), 'frame')}: {ex}; use 0 for "
                                              f"'not detected'")
                ok = False
        for key in ("keypoints_3d", "keypoints_2d"):
            if key in arrays:
                ok = self.check_keypoint_values(rel, key, arrays[key]) and ok
        if not ok:
            return None
        video = VideoKeypoints(time=arrays["time"], keypoints_3d=arrays["keypoints_3d"],
                               keypoints_2d=arrays["keypoints_2d"], confidence=arrays["confidence"],
                               names=tuple(names), path=rel, clock=PHONE_CLOCK)
        self.check_missing_detections(rel, video)
        return video

    def check_keypoint_values(self, rel: str, key: str, arr: np.ndarray) -> bool:
        """Values of one well-formed keypoint array: (F, K, 3) metres or (F, K, 2) pixels."""
        ok = True
        inf = np.isinf(arr).any(-1)
        if inf.any():
            self.error(rel, key, f"infinite values at {_rows(np.unique(np.nonzero(inf)[0]), 'frame')} "
                                 f"(a missing detection is NaN with confidence 0)")
            ok = False
        if key != "keypoints_3d":
            return ok
        p = arr.astype(np.float64)
        finite = np.isfinite(p).all(-1)  # (F, K)
        enough = finite.sum(axis=1) >= 2
        if p.shape[1] >= 2 and enough.any():
            lo = np.where(finite[..., None], p, np.inf).min(axis=1)
            hi = np.where(finite[..., None], p, -np.inf).max(axis=1)
            extent = float(np.median(np.linalg.norm(hi[enough] - lo[enough], axis=-1)))
            if extent > MAX_BODY_EXTENT_M:
                if extent > 500:
                    hint = "looks like millimetres: MeTRAbs reports millimetres, divide keypoints_3d by 1000"
                elif extent > 50:
                    hint = "looks like centimetres: divide keypoints_3d by 100"
                else:
                    hint = "keypoints_3d must be metres"
                self.error(rel, key, f"implausible scale for metres: the median per-frame extent of the "
                                     f"keypoints is {_fmt(extent)} (a person spans about 1-2.5 m); {hint}")
                ok = False
            elif extent < MIN_BODY_EXTENT_M and p.shape[1] >= 10:
                self.error(rel, key, f"implausible scale for metres: the median per-frame extent of "
                                     f"{p.shape[1]} keypoints is {_fmt(extent)} m (a person spans about "
                                     f"1-2.5 m)")
                ok = False
        if finite.any():
            depth = float(np.median(p[..., 2][finite]))
            if depth <= 0:
                self.error(rel, key, f"median depth z is {_fmt(depth)} m: the keypoints are behind the "
                                     f"camera; the camera frame is OpenCV's (x right, y down, z forward)")
                ok = False
        return ok

    def check_missing_detections(self, rel: str, video: VideoKeypoints) -> None:
        """A detection with NaN keypoints but confidence > 0 is treated as missing (confidence -> 0)."""
        nan_any = ~(np.isfinite(video.keypoints_3d).all(-1) & np.isfinite(video.keypoints_2d).all(-1))
        conf_on_nan = nan_any & (video.confidence > 0)
        if conf_on_nan.any():
            frames = np.unique(np.nonzero(conf_on_nan)[0])
            self.warn(rel, "confidence", f"{int(conf_on_nan.sum())} detections have NaN keypoints but "
                                         f"confidence > 0 at {_rows(frames, 'frame')}: treated as not "
                                         f"detected (confidence set to 0)")
            video.confidence[conf_on_nan] = 0.0

    def check_reprojection(self, rel: str, video: VideoKeypoints, camera: Camera) -> None:
        det = video.detected
        if not det.any():
            return
        uv = camera.project(video.keypoints_3d[det].astype(np.float64))
        err = np.linalg.norm(uv - video.keypoints_2d[det], axis=-1)
        err = err[np.isfinite(err)]
        diag = math.hypot(camera.width, camera.height)
        if err.size and float(np.median(err)) > REPROJECTION_WARN_FRACTION * diag:
            self.warn(rel, "keypoints_2d", f"keypoints_3d projected with the camera intrinsics of "
                                           f"{MANIFEST_FILE} land a median {_fmt(float(np.median(err)))} px "
                                           f"from keypoints_2d (image diagonal {diag:.0f} px): do the "
                                           f"intrinsics belong to this video, and are keypoints_2d pixels?")

    # ---- units hints ---------------------------------------------------------------------------------

    def check_gyro_units(self, gyro: Stream, orientation: Stream | None) -> None:
        w = np.linalg.norm(gyro.values[gyro.complete], axis=1)
        if w.size == 0:
            return
        cols = ",".join(gyro.columns)
        p99 = float(np.percentile(w, 99))
        if p99 > GYRO_DEG_P99_RAD_S:
            self.warn(gyro.path or "?", cols,
                      f"values look like deg/s, rad/s is required: the 99th percentile of |w| is "
                      f"{_fmt(p99)} (= {_fmt(math.radians(p99))} rad/s if these are deg/s); above "
                      f"{GYRO_DEG_P99_RAD_S:g} rad/s is beyond human motion and common gyro ranges. "
                      f"Multiply by pi/180 if so")
            return
        if orientation is None:
            return
        rate = _orientation_rate(orientation)
        if rate.size < 2:
            return
        ref = float(np.percentile(rate, 90))
        if ref < GYRO_RATIO_MIN_RATE_RAD_S:
            return
        ratio = float(np.percentile(w, 90)) / ref
        if GYRO_DEG_RATIO_WINDOW[0] <= ratio <= GYRO_DEG_RATIO_WINDOW[1]:
            self.warn(gyro.path or "?", cols,
                      f"values look like deg/s, rad/s is required: the 90th percentile of |w| is "
                      f"{_fmt(ratio)} times the rotation rate implied by {orientation.path} "
                      f"({_fmt(ref)} rad/s); 1 is expected for rad/s, 57.3 for deg/s. Multiply by pi/180 "
                      f"if so")

    def check_accel_units(self, accel: Stream) -> None:
        a = np.linalg.norm(accel.values[accel.complete], axis=1)
        if a.size == 0:
            return
        med = float(np.median(a))
        cols = ",".join(accel.columns)
        rel = accel.path or "?"
        if ACCEL_G_WINDOW[0] <= med <= ACCEL_G_WINDOW[1]:
            self.warn(rel, cols, f"median |a| is {_fmt(med)}: looks like g, m/s^2 is required (median |a| "
                                 f"~9.81 with gravity included); multiply by 9.81 if so")
        elif ACCEL_MG_WINDOW[0] <= med <= ACCEL_MG_WINDOW[1]:
            self.warn(rel, cols, f"median |a| is {_fmt(med)}: looks like milli-g, m/s^2 is required; "
                                 f"multiply by 0.00981 if so")
        elif med < ACCEL_NO_GRAVITY_BELOW:
            self.warn(rel, cols, f"median |a| is {_fmt(med)} m/s^2: looks like gravity was removed; the "
                                 f"format requires specific force with gravity included (~9.81 at rest)")

    def check_orientation_jumps(self, q: Stream) -> None:
        keep = q.complete
        if keep.sum() < 2:
            return
        t = q.time[keep]
        angle = _consecutive_angles(q.values[keep])
        rate = angle / np.diff(t)
        jump = (rate > ORIENTATION_JUMP_RATE_RAD_S) & (angle > ORIENTATION_JUMP_MIN_RAD)
        if jump.any():
            lines = self.lines.get(q.path or "", np.arange(len(q)) + 2)[keep][1:][jump]
            ex = ", ".join(f"{_fmt(math.degrees(a))} deg" for a in angle[jump][:3])
            self.warn(q.path or "?", ",".join(q.columns),
                      f"orientation jumps between consecutive samples at {_rows(lines)} ({ex}); faster "
                      f"than {ORIENTATION_JUMP_RATE_RAD_S:g} rad/s is a filter reset or frame swap, not "
                      f"motion (sign flips q -> -q are not jumps)")


def _consecutive_angles(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions -> (N-1,) rotation angle (rad) between consecutive rows; q ~ -q."""
    R = Rotation.from_quat(q_wxyz, scalar_first=True)
    return (R[:-1].inv() * R[1:]).magnitude()


def _orientation_rate(q: Stream) -> np.ndarray:
    """Rotation rate (rad/s) implied by consecutive complete samples of a quaternion stream."""
    keep = q.complete
    if keep.sum() < 2:
        return np.zeros(0)
    return _consecutive_angles(q.values[keep]) / np.diff(q.time[keep])


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


_KNOWN_KEYS: dict[str, tuple[str, ...]] = {
    "": ("format", "id", "subject", "population", "camera", "video", "phone", "imus", "time_offsets",
         "reference"),
    "camera": ("width", "height", "fx", "fy", "cx", "cy", "distortion"),
    "video": ("keypoints", "keypoint_set"),
    "phone": ("gyro", "attitude", "camera_in_device_wxyz"),
    "imus[]": ("name", "segment", "clock", "orientation", "gyro", "accel"),
    "time_offsets.*": ("initial_s", "bound_s"),
}


def _check_unknown_keys(chk: _Checker, doc: dict[str, Any]) -> None:
    """Extension keys are allowed; a key close to a known one is probably a typo: warn."""
    def visit(d: Any, known: tuple[str, ...], where: str) -> None:
        if not isinstance(d, dict):
            return
        for k in d:
            if k not in known:
                hint = _suggest(k, known)
                if hint:
                    chk.warn(MANIFEST_FILE, f"{where}.{k}" if where else str(k),
                             f"unknown key {k!r} is ignored{hint}")
    visit(doc, _KNOWN_KEYS[""], "")
    for sec in ("camera", "video", "phone"):
        visit(doc.get(sec), _KNOWN_KEYS[sec], sec)
    if isinstance(doc.get("imus"), list):
        for i, e in enumerate(doc["imus"]):
            visit(e, _KNOWN_KEYS["imus[]"], f"imus[{i}]")
    if isinstance(doc.get("time_offsets"), dict):
        for c, e in doc["time_offsets"].items():
            visit(e, _KNOWN_KEYS["time_offsets.*"], f"time_offsets.{c}")


def _read_manifest(directory: Path) -> dict[str, Any]:
    """Parse trial.yaml; a missing or unparsable manifest stops everything (nothing else is checkable)."""
    path = directory / MANIFEST_FILE
    if not directory.is_dir():
        raise TrialError(directory, [Problem(str(directory), "(directory)",
                                             "not a directory; a trial is a directory holding trial.yaml")])
    if not path.is_file():
        present = sorted(p.name for p in directory.iterdir())[:10]
        raise TrialError(directory, [Problem(MANIFEST_FILE, "(file)",
                                             f"required manifest not found in {directory} (found: "
                                             f"{present or 'nothing'})")])
    try:
        with path.open(encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(file)"
        raise TrialError(directory, [Problem(MANIFEST_FILE, where, f"invalid YAML: "
                                             f"{getattr(exc, 'problem', None) or exc}")]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrialError(directory, [Problem(MANIFEST_FILE, "(file)", f"cannot be read: {exc}")]) from None
    if not isinstance(doc, dict):
        raise TrialError(directory, [Problem(MANIFEST_FILE, "(top level)",
                                             f"must be a mapping of keys (format, id, camera, ...), got "
                                             f"{type(doc).__name__}")])
    return doc


def _finite_numbers(chk: _Checker, where: str, values: Any) -> bool:
    vals = values if isinstance(values, list) else [values]
    bad = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)
           and not math.isfinite(v)]
    if bad:
        chk.error(MANIFEST_FILE, where, f"non-finite value(s) {bad}")
    return not bad


def _check_overlap(chk: _Checker, s: Stream, video: VideoKeypoints, off: TimeOffset) -> None:
    rel, v0, v1 = s.path or "?", video.t0, video.t1
    lo, hi = off.initial_s - off.bound_s, off.initial_s + off.bound_s
    if s.t1 + hi <= v0 or s.t0 + lo >= v1:
        if s.clock == PHONE_CLOCK:
            chk.error(rel, "time", f"time range {_fmt(s.t0)} .. {_fmt(s.t1)} s does not overlap the "
                                   f"video's {_fmt(v0)} .. {_fmt(v1)} s ({video.path}); this stream is on "
                                   f"the phone clock, like the video")
        else:
            chk.error(rel, "time", f"time range {_fmt(s.t0)} .. {_fmt(s.t1)} s (clock {s.clock!r}) does "
                                   f"not overlap the video's {_fmt(v0)} .. {_fmt(v1)} s (phone clock) for "
                                   f"any offset within time_offsets.{s.clock} = {_fmt(off.initial_s)} +- "
                                   f"{_fmt(off.bound_s)} s (t_phone = t_imu + delta); aligning the starts "
                                   f"would need delta = {_fmt(v0 - s.t0)} s: if the clocks really differ "
                                   f"by that much, set time_offsets.{s.clock}.initial_s")
        return
    overlap = min(s.t1 + off.initial_s, v1) - max(s.t0 + off.initial_s, v0)
    if video.duration > 0 and overlap < MIN_OVERLAP_FRACTION * video.duration:
        chk.warn(rel, "time", f"covers only {_fmt(max(overlap, 0.0))} s of the {_fmt(video.duration)} s "
                              f"video at the initial offset {_fmt(off.initial_s)} s (clock {s.clock!r})")


def load_trial(path: str | os.PathLike, *, warn: bool = True) -> Trial:
    """Read and validate a trial directory (or its trial.yaml).

    Raises TrialError listing every problem found (nothing is written, ever). Suspicious but legal input
    is kept in ``Trial.warnings`` and, when ``warn``, also emitted as :class:`TrialWarning`.
    """
    directory = Path(path)
    if directory.name == MANIFEST_FILE and directory.is_file():
        directory = directory.parent
    doc = _read_manifest(directory)
    chk = _Checker(directory)
    chk.problems += _schema_problems(doc, "trial.schema.json", MANIFEST_FILE)
    _check_unknown_keys(chk, doc)

    # camera
    camera = None
    cam = doc.get("camera")
    finite = isinstance(cam, dict) and all([_finite_numbers(chk, f"camera.{k}", cam.get(k, 0.0))
                                             for k in _KNOWN_KEYS["camera"]])
    if finite:
        try:
            camera = Camera(cam["width"], cam["height"], cam["fx"], cam["fy"], cam["cx"], cam["cy"],
                            np.asarray(cam.get("distortion", [0.0] * 5), dtype=np.float64))
        except (KeyError, TypeError, ValueError):
            camera = None  # reported by the schema
        if camera is not None and not all(getattr(camera, k) > 0 for k in ("fx", "fy", "cx", "cy")):
            camera = None  # reported by the schema (exclusiveMinimum)
        if camera is not None and not (0 < camera.cx < camera.width and 0 < camera.cy < camera.height):
            chk.warn(MANIFEST_FILE, "camera.cx,cy", f"principal point ({camera.cx:g}, {camera.cy:g}) lies "
                                                    f"outside the {camera.width}x{camera.height} image: "
                                                    f"are width and height swapped?")

    # video
    video = None
    vid = doc.get("video")
    if isinstance(vid, dict):
        p = chk.resolve(vid.get("keypoints"), "video.keypoints", required=True)
        if p is not None:
            video = chk.read_video(vid["keypoints"], p)
    if video is not None and camera is not None:
        chk.check_reprojection(video.path or "?", video, camera)

    used_files: dict[Path, str] = {}

    def stream(rel_field: str, rel: Any, columns: tuple[str, ...] | None, clock: str,
               **kw: Any) -> Stream | None:
        p = chk.resolve(rel, rel_field, required=False)
        if p is None:
            return None
        key = p.resolve()
        if key in used_files:
            chk.warn(MANIFEST_FILE, rel_field, f"{rel!r} is also used by {used_files[key]}: two streams "
                                               f"read the same file")
        used_files[key] = rel_field
        return chk.read_csv(rel, p, columns, clock, **kw)

    # phone
    ph = doc.get("phone") if isinstance(doc.get("phone"), dict) else {}
    q_dc = np.array([1.0, 0.0, 0.0, 0.0])
    raw_q = ph.get("camera_in_device_wxyz")
    if isinstance(raw_q, list) and len(raw_q) == 4 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in raw_q):
        if _finite_numbers(chk, "phone.camera_in_device_wxyz", raw_q):
            n = float(np.linalg.norm(raw_q))
            if abs(n - 1.0) > QUAT_NORM_TOL:
                chk.error(MANIFEST_FILE, "phone.camera_in_device_wxyz",
                          f"quaternion {raw_q} has norm {_fmt(n)}; must be unit norm within "
                          f"{QUAT_NORM_TOL:g} (w, x, y, z)")
            else:
                q_dc = np.asarray(raw_q, dtype=np.float64) / n
    phone_gyro = stream("phone.gyro", ph["gyro"], GYRO_COLUMNS, PHONE_CLOCK) if "gyro" in ph else None
    phone_att = (stream("phone.attitude", ph["attitude"], QUAT_COLUMNS, PHONE_CLOCK)
                 if "attitude" in ph else None)
    phone = Phone(gyro=phone_gyro, attitude=phone_att, q_dc_wxyz=q_dc)

    # IMUs
    imus: list[Imu] = []
    raw_imus = doc.get("imus") if isinstance(doc.get("imus"), list) else []
    seen: dict[str, int] = {}
    for i, e in enumerate(raw_imus):
        if not isinstance(e, dict):
            continue  # reported by the schema
        name = e.get("name")
        if isinstance(name, str):
            if name in seen:
                chk.error(MANIFEST_FILE, f"imus[{i}].name", f"duplicate IMU name {name!r} (also imus"
                                                            f"[{seen[name]}]); IMU names must be unique")
            else:
                seen[name] = i
        clock = e.get("clock", DEFAULT_IMU_CLOCK)
        clock = clock if isinstance(clock, str) and clock else DEFAULT_IMU_CLOCK
        streams = {kind: stream(f"imus[{i}].{kind}", e[kind], _KIND_COLUMNS[kind], clock)
                   for kind in IMU_STREAM_KINDS if kind in e}
        if isinstance(name, str) and isinstance(e.get("segment"), str):
            imus.append(Imu(name=name, segment=e["segment"], clock=clock, **streams))

    # clocks
    time_offsets: dict[str, TimeOffset] = {}
    raw_off = doc.get("time_offsets") if isinstance(doc.get("time_offsets"), dict) else {}
    used_clocks = list(dict.fromkeys(imu.clock for imu in imus))
    for c, o in raw_off.items():
        if c == PHONE_CLOCK:
            chk.error(MANIFEST_FILE, f"time_offsets.{c}", "the phone clock is the reference "
                                                          "(t_phone = t_imu + delta): its offset is 0 by "
                                                          "definition; remove this entry")
        elif c not in used_clocks:
            clocks_txt = ", ".join(repr(u) for u in used_clocks) or "none (no IMUs)"
            chk.warn(MANIFEST_FILE, f"time_offsets.{c}",
                     f"names clock {c!r} that no IMU uses (IMU clocks: {clocks_txt}); it is "
                     f"ignored{_suggest(c, used_clocks)}")
    for c in used_clocks:
        if c == PHONE_CLOCK:
            time_offsets[c] = TimeOffset(0.0, 0.0)
            continue
        o = raw_off.get(c) if isinstance(raw_off.get(c), dict) else {}
        ini, bnd = o.get("initial_s", DEFAULT_OFFSET_INITIAL_S), o.get("bound_s", DEFAULT_OFFSET_BOUND_S)
        if (isinstance(ini, (int, float)) and isinstance(bnd, (int, float)) and bnd >= 0
                and _finite_numbers(chk, f"time_offsets.{c}", [ini, bnd])):
            time_offsets[c] = TimeOffset(float(ini), float(bnd))

    # reference
    reference = None
    if "reference" in doc:
        reference = stream("reference", doc["reference"], None, PHONE_CLOCK, allowed=COORDINATE_NAMES)

    # cross-stream checks
    if video is not None:
        for s in (phone_gyro, phone_att, reference):
            if s is not None:
                _check_overlap(chk, s, video, TimeOffset(0.0, 0.0))
        for imu in imus:
            off = time_offsets.get(imu.clock)
            if off is not None:
                for _, s in imu.streams():
                    _check_overlap(chk, s, video, off)
    if phone_gyro is not None:
        chk.check_gyro_units(phone_gyro, phone_att)
    for s in (phone_att, *(imu.orientation for imu in imus)):
        if s is not None:
            chk.check_orientation_jumps(s)
    for imu in imus:
        if imu.gyro is not None:
            chk.check_gyro_units(imu.gyro, imu.orientation)
        if imu.accel is not None:
            chk.check_accel_units(imu.accel)
    _check_unreferenced(chk, used_files)

    problems = list(dict.fromkeys(chk.problems))  # dedupe, keep order
    if problems:
        raise TrialError(directory, problems)
    assert camera is not None and video is not None and isinstance(doc.get("id"), str)
    gt = directory / GROUND_TRUTH_DIR
    trial = Trial(dir=directory, id=doc["id"], camera=camera, video=video, phone=phone, imus=imus,
                  time_offsets=time_offsets, reference=reference, subject=doc.get("subject"),
                  population=doc.get("population"), ground_truth_dir=gt if gt.is_dir() else None,
                  manifest=doc, warnings=list(dict.fromkeys(chk.warnings)))
    if warn:
        for w in trial.warnings:
            warnings.warn(str(w), TrialWarning, stacklevel=2)
    return trial


def _check_unreferenced(chk: _Checker, used: dict[Path, str]) -> None:
    """Files of the standard layout that trial.yaml does not reference are ignored: say so."""
    candidates = [chk.dir / n for n in (PHONE_GYRO_FILE, PHONE_ATTITUDE_FILE, REFERENCE_FILE)]
    if (chk.dir / "imu").is_dir():
        candidates += sorted((chk.dir / "imu").glob("*.csv"))
    for p in candidates:
        if p.is_file() and p.resolve() not in used:
            chk.warn(p.relative_to(chk.dir).as_posix(), "(file)", f"present but not referenced by "
                                                                  f"{MANIFEST_FILE}; it is ignored")


# ======================================================================================================
# Ground truth and calibration
# ======================================================================================================


def validate_calibration(doc: Any, file: str = "calibration.yaml") -> list[Problem]:
    """Problems of a calibration document (schema, unit quaternions, increasing knot times)."""
    problems = _schema_problems(doc, "calibration.schema.json", file)
    if not isinstance(doc, dict) or not isinstance(doc.get("imus"), list):
        return problems
    names = [e.get("name") for e in doc["imus"] if isinstance(e, dict)]
    for n in sorted({n for n in names if isinstance(n, str) and names.count(n) > 1}):
        problems.append(Problem(file, "imus", f"duplicate IMU name {n!r}"))
    for i, e in enumerate(doc["imus"]):
        if not isinstance(e, dict):
            continue
        quats = [("R_sb_wxyz", e.get("R_sb_wxyz"))]
        if isinstance(e.get("R_nn_prime_wxyz"), list):
            quats += [(f"R_nn_prime_wxyz[{j}]", q) for j, q in enumerate(e["R_nn_prime_wxyz"])]
        for key, q in quats:
            if isinstance(q, list) and len(q) == 4 and all(isinstance(v, (int, float)) for v in q):
                n = float(np.linalg.norm(q))
                if not abs(n - 1.0) <= QUAT_NORM_TOL:
                    problems.append(Problem(file, f"imus[{i}].{key}", f"quaternion {q} has norm {_fmt(n)}; "
                                                                      f"must be unit norm (w, x, y, z)"))
        ts = e.get("R_nn_prime_times_s")
        if isinstance(ts, list) and len(ts) == 3 and all(isinstance(v, (int, float)) for v in ts):
            if not (ts[0] < ts[1] < ts[2]):
                problems.append(Problem(file, f"imus[{i}].R_nn_prime_times_s",
                                        f"knot times {ts} must be strictly increasing (start, middle, end)"))
    return problems


def load_calibration(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a calibration.yaml (ground truth or a fit's); raises TrialError."""
    path = Path(path)
    try:
        with path.open(encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except (OSError, yaml.YAMLError) as exc:
        raise TrialError(path.parent, [Problem(path.name, "(file)", f"cannot be read: {exc}")]) from None
    problems = validate_calibration(doc, path.name)
    if problems:
        raise TrialError(path.parent, problems)
    return doc


def write_calibration(path: str | os.PathLike, calibration: Mapping[str, Any]) -> Path:
    """Validate and write a calibration.yaml atomically (temp file + rename). Numpy values are fine."""
    path = Path(path)
    doc = _plain(dict(calibration))
    problems = validate_calibration(doc, path.name)
    if problems:
        raise TrialError(path.parent, problems)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_ground_truth(path: str | os.PathLike) -> GroundTruth:
    """Read ``ground_truth/`` of a simulated trial (path: the trial dir or its ground_truth dir)."""
    d = Path(path)
    if (d / GROUND_TRUTH_DIR).is_dir():
        d = d / GROUND_TRUTH_DIR
    chk = _Checker(d)
    gt_file = lambda n: f"{GROUND_TRUTH_DIR}/{n}"  # noqa: E731
    angles = camera = None
    calibration: dict[str, Any] = {}
    if not (d / "angles.csv").is_file():
        chk.error(gt_file("angles.csv"), "(file)", f"required file not found in {d}")
    else:
        angles = chk.read_csv(gt_file("angles.csv"), d / "angles.csv", None, PHONE_CLOCK,
                              allowed=COORDINATE_NAMES)
        if angles is not None:
            missing = [c for c in COORDINATE_NAMES if c not in angles.columns]
            if missing:
                chk.error(gt_file("angles.csv"), ",".join(missing),
                          f"missing {len(missing)} of the 40 model coordinates: {missing}")
    if not (d / "calibration.yaml").is_file():
        chk.error(gt_file("calibration.yaml"), "(file)", f"required file not found in {d}")
    else:
        try:
            calibration = load_calibration(d / "calibration.yaml")
        except TrialError as exc:
            chk.problems += [dataclasses.replace(p, file=gt_file(p.file)) for p in exc.problems]
    if (d / "camera_orientation.csv").is_file():
        camera = chk.read_csv(gt_file("camera_orientation.csv"), d / "camera_orientation.csv",
                              QUAT_COLUMNS, PHONE_CLOCK)
    if chk.problems:
        raise TrialError(d.parent, chk.problems)
    assert angles is not None
    return GroundTruth(angles=angles, calibration=calibration, camera_orientation=camera)


# ======================================================================================================
# Writing
# ======================================================================================================


def _plain(x: Any) -> Any:
    """Numpy scalars/arrays, tuples and dataclass values -> plain Python for YAML."""
    if isinstance(x, Camera):
        return x.to_dict()
    if isinstance(x, TimeOffset):
        return x.to_dict()
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return x


def _write_csv(path: Path, s: Stream) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(s.values, columns=list(s.columns))
    df.insert(0, "time", s.time)
    # Default float formatting is repr (shortest round-trip); the loader parses it back exactly.
    df.to_csv(path, index=False, na_rep="nan", lineterminator="\n")


def write_trial(
    directory: str | os.PathLike,
    *,
    manifest: Mapping[str, Any],
    video: VideoKeypoints,
    phone_gyro: Stream | None = None,
    phone_attitude: Stream | None = None,
    imus: Mapping[str, Mapping[str, Stream]] | None = None,
    reference: Stream | None = None,
    ground_truth: GroundTruth | Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a trial in the standard layout, atomically, and return its directory.

    The trial is written into a temporary directory beside ``directory``, validated with
    :func:`load_trial` (and :func:`load_ground_truth`), and only then renamed into place; when it is
    refused, TrialError is raised and nothing is left behind. TrialWarnings found on the way are
    emitted.

    manifest: trial.yaml without file paths: ``id`` and ``camera`` (a dict or a :class:`Camera`) are
        required; optional ``subject``, ``population``, ``video.keypoint_set`` (default bml_movi_87),
        ``phone.camera_in_device_wxyz`` (R_dc, wxyz), ``imus`` = [{name, segment, clock}],
        ``time_offsets`` = {clock: {initial_s, bound_s} or TimeOffset}, and any extension keys. ``format``
        and every path (video.keypoints, phone.gyro/attitude, imus[].orientation/gyro/accel, reference)
        are set by the writer; paths given in ``manifest`` are replaced.
    video: :class:`VideoKeypoints` on the phone clock: time (F,) s, keypoints_3d (F, K, 3) metres in
        the camera frame, keypoints_2d (F, K, 2) pixels, confidence (F, K) in [0, 1], names (K,).
    phone_gyro: Stream, columns ("wx", "wy", "wz"): w_d, rad/s, phone sensor axes, phone clock.
    phone_attitude: Stream, columns ("qw", "qx", "qy", "qz"): R_nd, phone clock.
    imus: {name: {"orientation": Stream qw..qz (R_n's), "gyro": Stream wx..wz (rad/s in {s}),
        "accel": Stream ax..az (m/s^2 in {s}, gravity included)}}, any subset of the three, on the IMU's
        own clock (t_phone = t_imu + delta). Every name must appear in ``manifest["imus"]``.
    reference: Stream on the phone clock whose columns are OpenSim coordinate names (degrees for
        rotations, metres for translations).
    ground_truth: :class:`GroundTruth` (or a mapping with its fields) for simulated trials:
        angles (all 40 coordinates, degrees/metres, phone clock), calibration (calibration.yaml
        document), optional camera_orientation (true R_nc, qw..qz).
    overwrite: replace an existing ``directory`` (otherwise FileExistsError).

    Floats are written with their shortest round-trip representation, so ``load_trial`` returns the
    same float64 values (quaternions up to renormalisation, ~1e-16) and the same float32 keypoints.
    """
    target = Path(directory)
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists; pass overwrite=True to replace it")
    m = _plain(manifest)
    for key in ("id", "camera"):
        if key not in m:
            raise ValueError(f"write_trial: manifest[{key!r}] is required")
    imus = dict(imus or {})
    raw_imus = m.get("imus") or []
    names = [e.get("name") for e in raw_imus if isinstance(e, dict)]
    missing = [n for n in imus if n not in names]
    if missing:
        raise ValueError(f"write_trial: IMUs {missing} have streams but no entry (name, segment, clock) "
                         f"in manifest['imus'] (entries: {names})")
    for n, kinds in imus.items():
        bad = [k for k in kinds if k not in IMU_STREAM_KINDS]
        if bad:
            raise ValueError(f"write_trial: imus[{n!r}] has unknown stream kinds {bad}; expected a subset "
                             f"of {list(IMU_STREAM_KINDS)}")
    if isinstance(ground_truth, Mapping):
        ground_truth = GroundTruth(**ground_truth)

    doc: dict[str, Any] = {"format": FORMAT, "id": m["id"]}
    for key in ("subject", "population"):
        if m.get(key) is not None:
            doc[key] = m[key]
    doc["camera"] = m["camera"]
    doc["video"] = {**(m.get("video") or {}), "keypoints": VIDEO_FILE,
                    "keypoint_set": (m.get("video") or {}).get("keypoint_set", KEYPOINT_SET)}
    files: dict[str, Stream] = {}
    phone = {k: v for k, v in (m.get("phone") or {}).items() if k not in ("gyro", "attitude")}
    for key, s, rel in (("gyro", phone_gyro, PHONE_GYRO_FILE), ("attitude", phone_attitude,
                                                                PHONE_ATTITUDE_FILE)):
        if s is not None:
            phone[key], files[rel] = rel, s
    if phone:
        doc["phone"] = phone
    if raw_imus:
        doc["imus"] = []
        for e in raw_imus:
            e = {k: v for k, v in e.items() if k not in IMU_STREAM_KINDS} if isinstance(e, dict) else e
            if isinstance(e, dict):
                for kind, s in imus.get(e.get("name"), {}).items():
                    if s is not None:
                        rel = f"imu/{e['name']}_{kind}.csv"
                        e[kind], files[rel] = rel, s
            doc["imus"].append(e)
    if m.get("time_offsets"):
        doc["time_offsets"] = m["time_offsets"]
    if reference is not None:
        doc["reference"], files[REFERENCE_FILE] = REFERENCE_FILE, reference
    skip = {"format", "id", "subject", "population", "camera", "video", "phone", "imus",
            "time_offsets", "reference"}
    doc.update({k: v for k, v in m.items() if k not in skip})

    parent = target.parent
    created = [p for p in [parent, *parent.parents] if not p.exists()]
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.writing-", dir=parent))
    try:
        with (tmp / MANIFEST_FILE).open("w", encoding="utf-8") as f:
            yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None, allow_unicode=True)
        np.savez(tmp / VIDEO_FILE, time=video.time, keypoints_3d=video.keypoints_3d,
                 keypoints_2d=video.keypoints_2d, confidence=video.confidence,
                 names=np.asarray(video.names, dtype=str))
        for rel, s in files.items():
            _write_csv(tmp / rel, s)
        if ground_truth is not None:
            gt = tmp / GROUND_TRUTH_DIR
            gt.mkdir()
            _write_csv(gt / "angles.csv", ground_truth.angles)
            with (gt / "calibration.yaml").open("w", encoding="utf-8") as f:
                yaml.safe_dump(_plain(ground_truth.calibration), f, sort_keys=False,
                               default_flow_style=None)
            if ground_truth.camera_orientation is not None:
                _write_csv(gt / "camera_orientation.csv", ground_truth.camera_orientation)
        problems: list[Problem] = []
        found: list[Problem] = []
        try:
            found = load_trial(tmp, warn=False).warnings
        except TrialError as exc:
            problems += exc.problems
        if ground_truth is not None:
            try:
                load_ground_truth(tmp)
            except TrialError as exc:
                problems += exc.problems
        if problems:
            raise TrialError(target, problems)
        for w in found:
            warnings.warn(str(w), TrialWarning, stacklevel=2)
        if target.exists():  # overwrite: move the old trial aside, put the new one in, drop the old one
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=parent))
            os.rename(target, old / target.name)
            try:
                os.rename(tmp, target)
            except BaseException:
                os.rename(old / target.name, target)
                old.rmdir()
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for p in created:  # innermost first: only the empty directories this call made
            try:
                p.rmdir()
            except OSError:
                break
        raise
    return target


# ======================================================================================================
# Command line
# ======================================================================================================


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pblfusion.trial PATH...``: summary of each trial, or its problems (exit status 2)."""
    parser = argparse.ArgumentParser(
        prog="python -m pblfusion.trial",
        description="Validate trial directories (format pblfusion-trial/1) and summarise them: streams, "
                    "median rates, durations, overlap with the video on the phone clock, gaps, NaN rows, "
                    "warnings. Exit status 2 if any trial is refused.")
    parser.add_argument("paths", nargs="+", metavar="PATH", help="trial directory (or its trial.yaml)")
    parser.add_argument("--json", action="store_true", help="print the summaries as JSON")
    args = parser.parse_args(argv)
    status, summaries = 0, []
    for p in args.paths:
        try:
            trial = load_trial(p, warn=False)
        except TrialError as exc:
            print(exc, file=sys.stderr)
            status = 2
            continue
        s = trial.summary()
        summaries.append(s.to_dict())
        if not args.json:
            print(s.format())
    if args.json:
        print(json.dumps(summaries if len(args.paths) > 1 else (summaries[0] if summaries else None),
                         indent=2))
    return status


if __name__ == "__main__":
    sys.exit(main())
