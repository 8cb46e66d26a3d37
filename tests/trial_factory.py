"""Small, valid, physically plausible trials for tests, with hooks to break them.

``make_parts()`` builds the in-memory pieces (the keyword arguments of ``write_trial``); ``make_trial()``
writes them with ``write_trial`` and then, optionally, damages the files on disk (the writer refuses
invalid trials, so breakage happens after writing):

    d = make_trial(tmp_path)                                         # valid
    d = make_trial(tmp_path, manifest={"camera": {"fx": -1}})         # deep-merged into trial.yaml
    d = make_trial(tmp_path, manifest=lambda m: m["imus"].pop())      # or edited in place
    d = make_trial(tmp_path, csv={"phone_gyro.csv": lambda df: df.iloc[::-1]})
    d = make_trial(tmp_path, npz=lambda a: {**a, "time": a["time"].astype(np.float32)})
    d = make_trial(tmp_path, files={"phone_gyro.csv": "0,1,2,3\\n"}, remove=["imu/shank_r_gyro.csv"])

The default trial: 2 s of 30 fps video on the phone clock starting at t = 12.5 s, all 87 keypoints of a
standing-and-swinging person ~3 m in front of the camera (metres, camera frame), phone gyro at 100 Hz and
attitude at 50 Hz rotating at a constant 0.37 rad/s, two IMUs (thigh_r on femur_r, shank_r on tibia_r)
on clock "imu" running 0.1 s behind the phone (t_phone = t_imu + 0.1), each with orientation at 55 Hz,
gyro and accelerometer at 562.5 Hz consistent with each other, and a reference_angles.csv.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from scipy.spatial.transform import Rotation

from pblfusion.body.names import COORDINATE_NAMES, KEYPOINT_NAMES, KEYPOINT_SEGMENT, SCALE_NAMES
from pblfusion.trial import (ACCEL_COLUMNS, GYRO_COLUMNS, QUAT_COLUMNS, Camera, GroundTruth, Stream,
                             VideoKeypoints, write_trial)

#: Deep-merge value that deletes a key from trial.yaml.
DELETE = object()

T0 = 12.5            # s, phone clock: first video frame
IMU_DELAY = 0.1      # s: t_phone = t_imu + IMU_DELAY
CAMERA = Camera(width=1080, height=1920, fx=1433.3, fy=1433.3, cx=539.5, cy=959.5)
PHONE_W_D = np.array([0.3, -0.2, 0.1])   # rad/s, constant phone rotation in its sensor axes

# Segment anchor positions in the camera frame relative to the pelvis (x right, y down, z forward), m.
_ANCHOR = {
    "pelvis": (0.0, 0.0, 0.0), "torso": (0.0, -0.3, 0.0), "head": (0.0, -0.72, 0.0),
    **{f"{b}_{s}": (sx * x, y, z) for s, sx in (("r", -1.0), ("l", 1.0)) for b, (x, y, z) in {
        "femur": (0.1, 0.22, 0.0), "tibia": (0.1, 0.62, 0.0), "talus": (0.1, 0.9, 0.0),
        "calcn": (0.1, 0.94, -0.05), "toes": (0.1, 0.94, 0.14), "humerus": (0.2, -0.35, 0.0),
        "ulna": (0.22, -0.1, 0.0), "radius": (0.22, -0.05, 0.0), "hand": (0.22, 0.12, 0.0)}.items()},
}


def _times(t0: float, t1: float, hz: float) -> np.ndarray:
    return t0 + np.arange(int(math.floor((t1 - t0) * hz)) + 1) / hz


def make_video(*, duration: float = 2.0, fps: float = 30.0, t0: float = T0, seed: int = 0,
               camera: Camera = CAMERA) -> VideoKeypoints:
    """(F, 87) keypoints of a person ~3 m in front of the camera whose legs and arms swing at 1 Hz."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(int(round(duration * fps))) / fps                       # (F,)
    base = np.array([_ANCHOR[KEYPOINT_SEGMENT[n]] for n in KEYPOINT_NAMES])    # (K, 3)
    base = base + rng.uniform(-0.05, 0.05, size=base.shape)
    segments = [KEYPOINT_SEGMENT[n] for n in KEYPOINT_NAMES]
    side = np.array([1.0 if s.endswith("_r") else -1.0 if s.endswith("_l") else 0.0 for s in segments])
    lever = np.clip(base[:, 1], 0.0, None) + np.clip(-base[:, 1] - 0.3, 0.0, None)  # legs and arms
    phase = 2 * np.pi * 1.0 * (t - t0)                                         # (F,)
    p = np.broadcast_to(base, (t.size, *base.shape)).copy()                    # (F, K, 3)
    p[..., 2] += 0.25 * np.sin(phase)[:, None] * side[None] * lever[None]
    p += np.array([0.05, 0.0, 3.0]) + 0.02 * np.sin(0.5 * phase)[:, None, None]
    kp3 = p.astype(np.float32)
    kp2 = camera.project(kp3.astype(np.float64)).astype(np.float32)
    conf = rng.uniform(0.6, 1.0, size=(t.size, len(KEYPOINT_NAMES))).astype(np.float32)
    return VideoKeypoints(time=t, keypoints_3d=kp3, keypoints_2d=kp2, confidence=conf,
                          names=KEYPOINT_NAMES)


def _swing(t: np.ndarray, R_mount: Rotation, axis: np.ndarray, amp: float, hz: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """R_n's(t) = R_mount exp(theta(t) axis), theta = amp sin(2 pi hz t): (N, 4) wxyz and (N, 3) w_s."""
    theta = amp * np.sin(2 * np.pi * hz * t)
    q = (R_mount * Rotation.from_rotvec(theta[:, None] * axis)).as_quat(scalar_first=True)
    w_s = (amp * 2 * np.pi * hz * np.cos(2 * np.pi * hz * t))[:, None] * axis
    return q, w_s


def make_imu(name: str, *, t0: float, t1: float, amp: float, seed: int, accel: bool = True
             ) -> dict[str, Stream]:
    """Orientation (55 Hz), gyro and accel (562.5 Hz) of one IMU swinging about its y axis at 1 Hz."""
    rng = np.random.default_rng(seed)
    R_mount = Rotation.from_rotvec(rng.normal(size=3))
    axis = np.array([0.0, 1.0, 0.0])
    t_q = _times(t0, t1, 55.0)
    q, _ = _swing(t_q, R_mount, axis, amp, 1.0)
    t_w = _times(t0, t1, 562.5)
    q_w, w = _swing(t_w, R_mount, axis, amp, 1.0)
    out = {"orientation": Stream(t_q, q, QUAT_COLUMNS),
           "gyro": Stream(t_w, w + rng.normal(scale=0.01, size=w.shape), GYRO_COLUMNS)}
    if accel:
        g_s = Rotation.from_quat(q_w, scalar_first=True).inv().apply([0.0, 0.0, 9.81])
        out["accel"] = Stream(t_w, g_s + rng.normal(scale=0.05, size=g_s.shape), ACCEL_COLUMNS)
    return out


def make_calibration(imus: Sequence[tuple[str, str]], t0: float, t1: float) -> dict[str, Any]:
    return {
        "imus": [{"name": n, "segment": s, "R_sb_wxyz": [1.0, 0.0, 0.0, 0.0],
                  "R_nn_prime_wxyz": [[1.0, 0.0, 0.0, 0.0]] * 3,
                  "R_nn_prime_times_s": [t0, 0.5 * (t0 + t1), t1]} for n, s in imus],
        "clocks": {"imu": {"offset_s": IMU_DELAY}},
        "body": {"scale": [1.0] * 8, "scale_names": list(SCALE_NAMES)},
        "noise": {"gyro_rad_s": 0.01},  # an extension key, as a simulator may record
    }


def make_parts(*, duration: float = 2.0, fps: float = 30.0, t0: float = T0, imus: bool = True,
               phone: bool = True, reference: bool = True, accel: bool = True,
               ground_truth: bool = False, seed: int = 0) -> dict[str, Any]:
    """Keyword arguments of ``write_trial`` for a valid trial (see the module docstring)."""
    video = make_video(duration=duration, fps=fps, t0=t0, seed=seed)
    lo, hi = video.t0 - 0.1, video.t1 + 0.1
    manifest: dict[str, Any] = {"id": "T01_walk", "subject": "T01", "population": "control",
                                "camera": CAMERA.to_dict(), "video": {"keypoint_set": "bml_movi_87"},
                                "phone": {"camera_in_device_wxyz": [1.0, 0.0, 0.0, 0.0]}}
    parts: dict[str, Any] = {"manifest": manifest, "video": video}
    if phone:
        t_g = _times(lo, hi, 100.0)
        rng = np.random.default_rng(seed + 1)
        parts["phone_gyro"] = Stream(t_g, PHONE_W_D + rng.normal(scale=0.005, size=(t_g.size, 3)),
                                     GYRO_COLUMNS)
        t_a = _times(lo, hi, 50.0)
        R_nd = Rotation.from_euler("x", 90, degrees=True) * Rotation.from_rotvec(
            (t_a - lo)[:, None] * PHONE_W_D)
        parts["phone_attitude"] = Stream(t_a, R_nd.as_quat(scalar_first=True), QUAT_COLUMNS)
    placed = [("thigh_r", "femur_r"), ("shank_r", "tibia_r")]
    if imus:
        manifest["imus"] = [{"name": n, "segment": s, "clock": "imu"} for n, s in placed]
        manifest["time_offsets"] = {"imu": {"initial_s": 0.0, "bound_s": 0.5}}
        parts["imus"] = {n: make_imu(n, t0=lo - IMU_DELAY, t1=hi - IMU_DELAY, amp=a, seed=seed + 2 + i,
                                     accel=accel)
                         for i, ((n, _), a) in enumerate(zip(placed, (0.5, 0.8)))}
    if reference:
        ph = 2 * np.pi * (video.time - t0)
        parts["reference"] = Stream(video.time, np.stack([30 + 30 * np.sin(ph), 10 * np.cos(ph)], 1),
                                    ("knee_angle_r", "hip_flexion_r"))
    if ground_truth:
        ang = np.zeros((video.n_frames, len(COORDINATE_NAMES)))
        ang[:, COORDINATE_NAMES.index("pelvis_tz")] = 3.0
        parts["ground_truth"] = GroundTruth(
            angles=Stream(video.time, ang, COORDINATE_NAMES),
            calibration=make_calibration(placed if imus else [], video.t0, video.t1),
            camera_orientation=Stream(video.time, np.tile([1.0, 0.0, 0.0, 0.0], (video.n_frames, 1)),
                                      QUAT_COLUMNS))
    return parts


def _merge(doc: dict[str, Any], over: Mapping[str, Any]) -> None:
    for k, v in over.items():
        if v is DELETE:
            doc.pop(k, None)
        elif isinstance(v, Mapping) and isinstance(doc.get(k), dict):
            _merge(doc[k], v)
        else:
            doc[k] = v


def make_trial(
    tmp_path: Path,
    name: str = "trial",
    *,
    parts: Callable[[dict[str, Any]], Any] | None = None,
    manifest: Mapping[str, Any] | Callable[[dict[str, Any]], Any] | None = None,
    csv: Mapping[str, Callable[[pd.DataFrame], pd.DataFrame]] | None = None,
    npz: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None,
    files: Mapping[str, str] | None = None,
    remove: Sequence[str] = (),
    **options: Any,
) -> Path:
    """Write a valid trial under ``tmp_path / name`` with ``write_trial``, then apply the damage hooks.

    options: keyword arguments of :func:`make_parts` (duration, fps, imus, phone, reference, accel,
        ground_truth, seed).
    parts: edits the write_trial kwargs in place before writing (must keep the trial writable).
    manifest: mapping deep-merged into trial.yaml (``DELETE`` removes a key) or a function editing it.
    csv: {relative path: function DataFrame -> DataFrame}; the file is rewritten from its result.
    npz: function {key: array} -> {key: array}; video_keypoints.npz is rewritten from its result.
    files: {relative path: text} written verbatim. remove: relative paths deleted.
    """
    kw = make_parts(**options)
    if parts is not None:
        parts(kw)
    d = write_trial(Path(tmp_path) / name, **kw)
    if manifest is not None:
        doc = yaml.safe_load((d / "trial.yaml").read_text())
        if callable(manifest):
            manifest(doc)
        else:
            _merge(doc, manifest)
        (d / "trial.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    for rel, edit in (csv or {}).items():
        df = edit(pd.read_csv(d / rel))
        df.to_csv(d / rel, index=False)
    if npz is not None:
        with np.load(d / "video_keypoints.npz") as f:
            arrays = {k: f[k] for k in f.files}
        np.savez(d / "video_keypoints.npz", **npz(arrays))
    for rel, text in (files or {}).items():
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_text(text)
    for rel in remove:
        (d / rel).unlink()
    return d
