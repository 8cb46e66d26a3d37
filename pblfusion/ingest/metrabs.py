"""``python -m pblfusion.ingest metrabs RESULTS.npz --out TRIAL_DIR``: MeTRAbs ``detect_poses`` output
-> ``video_keypoints.npz`` (keypoint_set bml_movi_87) and the camera block.

The accepted layout (binding, issue 9 item 2) is documented in ``data_schemas/metrabs_results.md``: one
``.npz`` with ``time`` (F,) float64 s (phone clock), ``boxes`` (F, P, 5) float32 (x, y, w, h, score; px),
``poses3d`` (F, P, 87, 3) float32 mm (camera frame), ``poses2d`` (F, P, 87, 2) float32 px, optional
``poses3d_std`` (F, P, 87) float32 mm (test-time-augmentation spread), ``joint_names`` (87,) str.
Rows beyond the people detected in a frame are NaN.

The subject is followed by its 3D root (the mean of its keypoints, metres: MeTRAbs' 3D is absolute in
the camera frame), nearest to the prediction within an identity gate; frames without it are NaN with
confidence 0. Confidence is the paper's sigmoid of the TTA spread (II.D: half maximum 30 mm, width
10 mm) where ``poses3d_std`` is given, else the detection's box score for every joint.
"""
from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from pblfusion.body.names import KEYPOINT_NAMES, KEYPOINT_SET
from pblfusion.ingest.common import pixel_pair
from pblfusion.trial import TrialError, VideoKeypoints, write_trial

#: identity gate for the subject's 3D root: GATE_BASE_M + GATE_SPEED_M_S * (time since last seen),
#: capped at GATE_MAX_M (walking is <= 2 m/s; MeTRAbs' absolute depth wobbles by ~0.1-0.3 m).
GATE_BASE_M = 0.5
GATE_SPEED_M_S = 2.0
GATE_MAX_M = 2.0

REQUIRED = {"time": 1, "boxes": 3, "poses3d": 4, "poses2d": 4, "joint_names": 1}


class ResultsError(ValueError):
    pass


def load_results(path: Path) -> dict[str, np.ndarray]:
    """Read and check a results file; every problem in one ResultsError naming the key and values."""
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ResultsError(f"{path}: cannot be read as .npz (no pickles allowed): {exc}") from None
    with z:
        arrays = {k: z[k] for k in z.files}
    problems = []
    for k, nd in REQUIRED.items():
        if k not in arrays:
            problems.append(f"{k}: missing (keys present: {sorted(arrays)})")
        elif arrays[k].ndim != nd:
            problems.append(f"{k}: shape {arrays[k].shape}, expected {nd} dimensions")
    if problems:
        raise ResultsError(f"{path}:\n  " + "\n  ".join(problems))
    t, boxes, p3, p2, names = (arrays[k] for k in ("time", "boxes", "poses3d", "poses2d", "joint_names"))
    F = t.shape[0]
    if t.dtype != np.float64:
        problems.append(f"time: dtype {t.dtype}, expected float64 seconds")
    elif not (np.isfinite(t).all() and (np.diff(t) > 0).all()):
        bad = np.nonzero(~(np.diff(t) > 0))[0][:5].tolist()
        problems.append(f"time: must be finite and strictly increasing (rows {bad} ...)")
    if names.dtype.kind not in "US":
        problems.append(f"joint_names: dtype {names.dtype}, expected str")
    else:
        unknown = [str(n) for n in names if str(n) not in KEYPOINT_NAMES]
        if unknown:
            problems.append(f"joint_names: {len(unknown)} not in {KEYPOINT_SET}: {unknown[:6]}")
    J = names.shape[0]
    P = boxes.shape[1] if boxes.ndim == 3 else None
    for k, shape in (("boxes", (F, P, 5)), ("poses3d", (F, P, J, 3)), ("poses2d", (F, P, J, 2)),
                     ("poses3d_std", (F, P, J))):
        if k in arrays and arrays[k].shape != shape:
            problems.append(f"{k}: shape {arrays[k].shape}, expected {shape} (F={F} from time, P={P} from "
                            f"boxes, {J} joints from joint_names)")
        elif k in arrays and arrays[k].dtype.kind != "f":
            problems.append(f"{k}: dtype {arrays[k].dtype}, expected float32")
    if not problems:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN padding rows
            ext = np.nanmedian(np.nanmax(p3, axis=2) - np.nanmin(p3, axis=2)) if np.isfinite(p3).any() else np.nan
        if np.isfinite(ext) and ext < 50:
            problems.append(f"poses3d: median person extent {ext:.3g}; expected millimetres (~500-2000), "
                            f"as MeTRAbs reports")
    if problems:
        raise ResultsError(f"{path}:\n  " + "\n  ".join(problems))
    return arrays


def pick_subject(arrays: dict[str, np.ndarray], person: tuple[float, float] | None = None) -> np.ndarray:
    """(F,) index of the subject in each frame, -1 where it is not seen."""
    t, boxes, p3 = arrays["time"], arrays["boxes"].astype(np.float64), arrays["poses3d"].astype(np.float64)
    F, P = boxes.shape[:2]
    valid = np.isfinite(boxes[..., :4]).all(-1) & np.isfinite(p3).any(-1).any(-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN padding rows
        root = np.nanmean(p3, axis=2) / 1000.0  # (F, P, 3) m
    centre = boxes[..., :2] + boxes[..., 2:4] / 2
    idx = np.full(F, -1)
    last = None  # (root, time, velocity)
    for f in range(F):
        cand = np.nonzero(valid[f])[0]
        if cand.size == 0:
            continue
        if last is None:
            if person is not None:
                i = cand[np.argmin(np.linalg.norm(centre[f, cand] - np.asarray(person), axis=1))]
            else:
                area = boxes[f, cand, 2] * boxes[f, cand, 3]
                i = cand[np.argmax(area)]
            idx[f] = i
            last = (root[f, i], t[f], np.zeros(3))
            continue
        r0, t0, v0 = last
        dt = t[f] - t0
        pred = r0 + v0 * min(dt, 1.0)
        d = np.linalg.norm(root[f, cand] - pred, axis=1)
        j = int(np.argmin(d))
        if d[j] <= min(GATE_BASE_M + GATE_SPEED_M_S * dt, GATE_MAX_M):
            i = cand[j]
            idx[f] = i
            v = (root[f, i] - r0) / dt
            last = (root[f, i], t[f], 0.5 * v + 0.5 * v0)
    return idx


def to_video_keypoints(arrays: dict[str, np.ndarray], idx: np.ndarray) -> VideoKeypoints:
    F = idx.shape[0]
    names = tuple(str(n) for n in arrays["joint_names"])
    J = len(names)
    k3 = np.full((F, J, 3), np.nan)
    k2 = np.full((F, J, 2), np.nan)
    conf = np.zeros((F, J))
    seen = idx >= 0
    f = np.nonzero(seen)[0]
    k3[f] = arrays["poses3d"][f, idx[f]] / 1000.0
    k2[f] = arrays["poses2d"][f, idx[f]]
    if "poses3d_std" in arrays:
        from pblfusion.sim.detector import confidence_from_std

        conf[f] = confidence_from_std(arrays["poses3d_std"][f, idx[f]].astype(np.float64))
    else:
        conf[f] = np.clip(arrays["boxes"][f, idx[f], 4], 0, 1)[:, None]
    miss = ~(np.isfinite(k3).all(-1) & np.isfinite(k2).all(-1)) | ~np.isfinite(conf)
    k3[miss], k2[miss], conf[miss] = np.nan, np.nan, 0.0
    return VideoKeypoints(time=arrays["time"], keypoints_3d=k3, keypoints_2d=k2, confidence=conf, names=names)


def main(argv: Sequence[str] | None = None) -> int:
    import yaml

    from pblfusion.ingest.common import update_trial
    from pblfusion.ingest.video import camera_intrinsics
    from pblfusion.trial.constants import VIDEO_FILE

    p = argparse.ArgumentParser(prog="python -m pblfusion.ingest metrabs",
                                description="MeTRAbs detect_poses results (.npz, data_schemas/metrabs_results.md)"
                                            " -> video_keypoints.npz (bml_movi_87) + camera in TRIAL_DIR.")
    p.add_argument("results", type=Path)
    p.add_argument("--out", type=Path, required=True, help="trial directory (created or updated)")
    p.add_argument("--person", type=pixel_pair, default=None, metavar="X,Y",
                   help="the subject: the box nearest this pixel in its first frame (default: largest box)")
    p.add_argument("--width", type=int, default=None, help="image width, px (default: TRIAL_DIR's camera)")
    p.add_argument("--height", type=int, default=None, help="image height, px")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--fx", type=float, default=None, help="focal length, px (the intrinsics MeTRAbs was given)")
    g.add_argument("--fov-deg", type=float, default=None, help="horizontal FOV across the long side, deg")
    p.add_argument("--static-camera", action="store_true", help="the camera did not rotate (camera.static)")
    p.add_argument("--id", default=None, help="trial id (default: the results file's name)")
    a = p.parse_args(argv)
    prog = "pblfusion.ingest metrabs"
    try:
        arrays = load_results(a.results)
        doc = {}
        if (a.out / "trial.yaml").is_file():
            with (a.out / "trial.yaml").open(encoding="utf-8") as f:
                doc = yaml.safe_load(f) or {}
        cam_doc = doc.get("camera") if isinstance(doc.get("camera"), dict) else None
        if a.width is not None and a.height is not None:
            camera, _ = camera_intrinsics(a.width, a.height, {}, fx=a.fx, fov_deg=a.fov_deg,
                                          where=str(a.results))
            cam = camera.to_dict()
        elif cam_doc is not None and a.fx is None and a.fov_deg is None:
            cam = {k: v for k, v in cam_doc.items()}
        else:
            print(f"{prog}: --width and --height are required (the results carry no image size) unless "
                  f"{a.out}/trial.yaml already has a camera block", file=sys.stderr)
            return 2
        if a.static_camera:
            cam["static"] = True
        idx = pick_subject(arrays, a.person)
        video = to_video_keypoints(arrays, idx)
        tid = a.id or doc.get("id") or a.results.stem

        def write(staged: Path) -> None:
            import tempfile

            with tempfile.TemporaryDirectory(dir=staged.parent) as scratch:
                t = write_trial(Path(scratch) / "t", manifest={"id": tid, "camera": cam}, video=video)
                (t / VIDEO_FILE).replace(staged / VIDEO_FILE)

        trial = update_trial(a.out, {"id": tid, "camera": cam,
                                     "video": {"keypoints": VIDEO_FILE, "keypoint_set": KEYPOINT_SET}}, write)
    except (ValueError, TrialError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    seen = int((idx >= 0).sum())
    print(f"{trial.dir}: {video.n_frames} frames, subject seen in {seen}; persons per frame up to "
          f"{arrays['boxes'].shape[1]}; confidence from "
          f"{'the TTA spread' if 'poses3d_std' in arrays else 'box scores'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
