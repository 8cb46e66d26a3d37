"""``python -m pblfusion.ingest video VIDEO --out TRIAL_DIR``: a video file -> MediaPipe Pose keypoints.

Decodes with PyAV; each frame's time is its presentation timestamp (``pts * time_base``, float64
seconds: phones record variable frame rate), the display rotation (display-matrix side data, as PyAV's
``VideoFrame.rotation``) is applied before detection, so the trial's image is the upright one. One
person is followed (:class:`pblfusion.ingest.pose.PersonTracker`); frames without that person are NaN
with confidence 0. Writes ``video_keypoints.npz`` (keypoint_set ``mediapipe_33``: world landmarks in
camera axes with the origin at the hip midpoint, pixels, visibility), the ``camera`` block, ``video.file``
(the source, linked or copied into the trial directory) and ``camera.static`` with ``--static-camera``.
CPU only; the models are fetched once (``python -m pblfusion.ingest.models fetch``), never at fit time.
"""
from __future__ import annotations

import argparse
import math
import re
import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from pblfusion.ingest.common import pixel_pair
from pblfusion.trial import Camera, TrialError, VideoKeypoints, write_trial

#: Horizontal field of view assumed for a phone's main camera held in landscape (across the long image
#: side) when neither the file nor the command line gives intrinsics: main cameras are ~24-28 mm
#: equivalent, 65-74 deg across the long side of a 16:9 frame; 65 deg is the narrow end (docs/decisions.md V4).
DEFAULT_FOV_DEG = 65.0
#: diagonal of the 35 mm frame (36 x 24 mm), for "35 mm equivalent" focal lengths
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


@dataclass(frozen=True)
class Frame:
    time: float
    image: np.ndarray  # (H, W, 3) RGB uint8, display orientation


def _rotate(img: np.ndarray, degrees: float, where: str) -> np.ndarray:
    k = degrees / 90.0
    if abs(k - round(k)) > 1e-3:
        raise ValueError(f"{where}: display rotation {degrees} deg is not a multiple of 90")
    return np.ascontiguousarray(np.rot90(img, k=int(round(k)) % 4))  # counter-clockwise, as PyAV reports


def open_video(path: Path):
    import av

    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise ValueError(f"{path}: cannot be opened as a video: {exc}") from None
    if not container.streams.video:
        container.close()
        raise ValueError(f"{path}: no video stream")
    return container


def iter_frames(path: Path, start: float | None = None, end: float | None = None) -> Iterator[Frame]:
    """Frames of the first video stream with ``start <= time <= end`` (seconds of the file's timeline)."""
    import av

    container = open_video(path)
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"
    try:
        if start is not None and start > 0 and stream.time_base is not None:
            try:
                container.seek(int(start / stream.time_base), stream=stream, backward=True)
            except av.error.FFmpegError:
                container.seek(0, stream=stream)
        last = -math.inf
        dropped = 0
        for f in container.decode(stream):
            ts = f.pts if f.pts is not None else f.best_effort_timestamp
            if ts is None or f.time_base is None:
                raise ValueError(f"{path}: frame without a presentation timestamp (pts)")
            t = float(ts * f.time_base)
            if start is not None and t < start:
                continue
            if end is not None and t > end:
                break
            if t <= last:
                dropped += 1
                continue
            last = t
            img = f.to_ndarray(format="rgb24")
            rot = float(getattr(f, "rotation", 0) or 0)
            if rot:
                img = _rotate(img, rot, str(path))
            yield Frame(t, img)
        if dropped:
            warnings.warn(f"{path}: {dropped} frames with a non-increasing timestamp dropped", stacklevel=2)
    finally:
        container.close()


def video_info(path: Path) -> dict:
    """Display size, rotation, estimated frame count and metadata of the first video stream."""
    container = open_video(path)
    try:
        s = container.streams.video[0]
        meta = {**{str(k): str(v) for k, v in container.metadata.items()},
                **{str(k): str(v) for k, v in s.metadata.items()}}
        rot = 0.0
        for f in container.decode(s):
            rot = float(getattr(f, "rotation", 0) or 0)
            w, h = f.width, f.height
            break
        else:
            raise ValueError(f"{path}: the video stream has no frames")
        if round(rot / 90) % 2:
            w, h = h, w
        dur = float(s.duration * s.time_base) if s.duration and s.time_base else None
        if dur is None and container.duration:
            dur = container.duration / 1e6
        rate = float(s.average_rate) if s.average_rate else None
        return {"width": w, "height": h, "rotation": rot, "metadata": meta, "duration": dur, "rate": rate,
                "frames": int(s.frames) if s.frames else None}
    finally:
        container.close()


def focal_35mm_from_metadata(meta: dict[str, str]) -> float | None:
    """A 35 mm-equivalent focal length (mm) from container/stream tags, if any (e.g. QuickTime's
    ``com.apple.quicktime.camera.focal_length.35mm_equivalent``)."""
    for k, v in meta.items():
        kl = k.lower()
        if "focal" in kl and "35" in kl:
            m = re.search(r"[-+]?\d+(\.\d+)?", v)
            if m and float(m.group()) > 0:
                return float(m.group())
    return None


def camera_intrinsics(width: int, height: int, meta: dict[str, str], *, fx: float | None = None,
                      fov_deg: float | None = None, where: str = "video") -> tuple[Camera, str]:
    """Camera from --fx, else --fov-deg, else the file's metadata, else the default FOV (with a warning).

    FOVs are across the long image side (the camera held in landscape). Returns (camera, source)."""
    long_side = max(width, height)
    if fx is not None:
        f, src = float(fx), "--fx"
    elif fov_deg is not None:
        f, src = long_side / 2 / math.tan(math.radians(fov_deg) / 2), f"--fov-deg {fov_deg:g}"
    else:
        f35 = focal_35mm_from_metadata(meta)
        if f35 is not None:
            f, src = f35 / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height), f"metadata ({f35:g} mm equiv.)"
        else:
            f = long_side / 2 / math.tan(math.radians(DEFAULT_FOV_DEG) / 2)
            src = f"default {DEFAULT_FOV_DEG:g} deg FOV"
            warnings.warn(f"{where}: no intrinsics in the file's metadata and no --fx/--fov-deg: assuming a "
                          f"phone main camera with a {DEFAULT_FOV_DEG:g} deg horizontal field of view "
                          f"(across the long side), fx = fy = {f:.1f} px; pass --fov-deg or --fx if known",
                          stacklevel=2)
    if not (f > 0 and math.isfinite(f)):
        raise ValueError(f"{where}: focal length {f} px from {src} is not positive")
    return Camera(width, height, f, f, (width - 1) / 2, (height - 1) / 2), src


def track_video(path: Path, camera: Camera, *, start: float | None = None, end: float | None = None,
                person: tuple[float, float] | None = None, progress: bool = True,
                model_dir: Path | None = None) -> VideoKeypoints:
    """Follow one person through the video; mediapipe_33 keypoints per frame (NaN where not seen)."""
    from tqdm import tqdm

    from pblfusion.ingest.pose import MEDIAPIPE_33, MEDIAPIPE_SET, MediaPipePose, PersonTracker, ray_rotation

    info = video_info(path)
    total = None
    if info["duration"] and info["rate"]:
        t0 = start or 0.0
        t1 = min(end, info["duration"]) if end is not None else info["duration"]
        total = max(int(round((t1 - t0) * info["rate"])), 0) or None
    tracker = PersonTracker(MediaPipePose(model_dir), start=person)
    K = camera.K
    times, k3, k2, conf = [], [], [], []
    nan3, nan2 = np.full((33, 3), np.nan), np.full((33, 2), np.nan)
    for fr in tqdm(iter_frames(path, start, end), total=total, unit="frame", disable=not progress,
                   desc="pose", file=sys.stderr):
        if fr.image.shape[:2] != (camera.height, camera.width):
            raise ValueError(f"{path}: frame at {fr.time:.3f} s is {fr.image.shape[1]}x{fr.image.shape[0]}, "
                             f"expected {camera.width}x{camera.height}")
        r = tracker.step(fr.image, fr.time)
        times.append(fr.time)
        if r is None:
            k3.append(nan3), k2.append(nan2), conf.append(np.zeros(33))
            continue
        R = ray_rotation(K, r.hip_centre)
        k3.append(r.world @ R.T)
        k2.append(r.landmarks_2d)
        conf.append(np.clip(r.visibility, 0.0, 1.0))
    if len(times) < 2:
        raise ValueError(f"{path}: {len(times)} frame(s) between --start {start} and --end {end}; "
                         f"a trial needs at least 2")
    return VideoKeypoints(time=np.asarray(times, np.float64), keypoints_3d=np.asarray(k3, np.float32),
                          keypoints_2d=np.asarray(k2, np.float32), confidence=np.asarray(conf, np.float32),
                          names=MEDIAPIPE_33, keypoint_set=MEDIAPIPE_SET)


def write_video_trial(out: Path, video: VideoKeypoints, camera: Camera, source: Path, *,
                      static: bool = False, trial_id: str | None = None):
    """Add the keypoints, camera and source video to the trial at ``out`` (created if needed)."""
    from pblfusion.ingest.common import place_file, update_trial
    from pblfusion.ingest.pose import MEDIAPIPE_SET
    from pblfusion.trial.constants import VIDEO_FILE

    video_rel = "video" + "".join(source.suffixes[-1:]).lower()
    cam = camera.to_dict()
    if static:
        cam["static"] = True
    tid = trial_id or re.sub(r"[^A-Za-z0-9_.-]+", "_", source.stem)

    def write(staged: Path) -> None:
        # the npz through the public writer (a video-only trial, validated on its own), then moved over
        with tempfile.TemporaryDirectory(dir=staged.parent) as scratch:
            t = write_trial(Path(scratch) / "t", manifest={"id": tid, "camera": cam,
                                                           "video": {"keypoint_set": MEDIAPIPE_SET}},
                            video=video)
            (t / VIDEO_FILE).replace(staged / VIDEO_FILE)
        dst = staged / video_rel
        if dst.exists():
            dst.unlink()
        place_file(source, dst)

    manifest: dict = {}
    if not (out / "trial.yaml").is_file() or trial_id:
        manifest["id"] = tid
    manifest.update({"camera": cam, "video": {"keypoints": VIDEO_FILE, "keypoint_set": MEDIAPIPE_SET,
                                              "file": video_rel}})
    if not static:
        manifest["camera"] = {**cam, "static": None}
    return update_trial(out, manifest, write)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pblfusion.ingest video",
                                description="Video file -> video_keypoints.npz (MediaPipe Pose, "
                                            "mediapipe_33) + camera block in TRIAL_DIR.")
    p.add_argument("video", type=Path, help="video file (MP4/MOV/AVI/...)")
    p.add_argument("--out", type=Path, required=True, help="trial directory (created or updated)")
    p.add_argument("--start", type=float, default=None, help="first second to keep (file timeline)")
    p.add_argument("--end", type=float, default=None, help="last second to keep (file timeline)")
    p.add_argument("--person", type=pixel_pair, default=None, metavar="X,Y",
                   help="follow the person nearest this pixel (upright image) at --start; "
                        "default: the most prominent person")
    p.add_argument("--static-camera", action="store_true", help="the camera did not rotate (camera.static)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--fov-deg", type=float, default=None,
                   help="horizontal field of view across the long image side, degrees")
    g.add_argument("--fx", type=float, default=None, help="focal length in pixels (fx = fy)")
    p.add_argument("--id", default=None, help="trial id (default: the video file's name)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if not a.video.is_file():
        print(f"pblfusion.ingest video: {a.video}: no such file", file=sys.stderr)
        return 2
    if a.start is not None and a.end is not None and a.end <= a.start:
        print(f"pblfusion.ingest video: --end {a.end} must be after --start {a.start}", file=sys.stderr)
        return 2
    try:
        info = video_info(a.video)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            camera, src = camera_intrinsics(info["width"], info["height"], info["metadata"], fx=a.fx,
                                            fov_deg=a.fov_deg, where=str(a.video))
        for w in caught:
            print(f"pblfusion.ingest video: warning: {w.message}", file=sys.stderr)
        print(f"{a.video}: {info['width']}x{info['height']} (rotation {info['rotation']:g} deg), "
              f"fx {camera.fx:.1f} px from {src}", file=sys.stderr)
        video = track_video(a.video, camera, start=a.start, end=a.end, person=a.person,
                            progress=not a.no_progress)
        seen = int(np.isfinite(video.keypoints_2d[:, 23, 0]).sum())
        trial = write_video_trial(a.out, video, camera, a.video, static=a.static_camera, trial_id=a.id)
    except (ValueError, TrialError) as exc:
        print(f"pblfusion.ingest video: {exc}", file=sys.stderr)
        return 2
    print(f"{trial.dir}: {video.n_frames} frames {video.t0:.3f}-{video.t1:.3f} s, person seen in "
          f"{seen} ({100 * seen / video.n_frames:.0f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
