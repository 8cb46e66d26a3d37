"""python -m pblfusion.render: the MP4 decodes back (H.264, one frame per fitted frame, not blank), over a
plain canvas and over the trial's own video (video.file); --rerun writes a Rerun recording."""

from __future__ import annotations

import shutil
from fractions import Fraction

import av
import numpy as np
import pytest
import yaml

from pblfusion.export import write_json
from pblfusion.fit import SAMPLE_TRIAL
from pblfusion.outputs.render import RunData, main, render_mp4

from test_outputs_osim import run, truth  # noqa: F401  (module fixtures: a run dir from the sample truth; body: conftest)


def _decode(path):
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        name = s.codec_context.name
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(s)]
    return name, frames


@pytest.fixture(scope="module")
def run_dir(run):  # noqa: F811
    rd, _, trial = run
    write_json(rd / "summary.json", {"trial_id": trial.id, "trial_dir": str(SAMPLE_TRIAL), "status": "ok"})
    return rd


def test_render_canvas_mp4_and_rerun(run_dir, truth):  # noqa: F811
    assert main([str(run_dir), "--height", "480", "--rerun"]) == 0
    name, frames = _decode(run_dir / "render.mp4")
    assert name == "h264"
    assert len(frames) == len(truth["t"])
    f = frames[len(frames) // 2]
    assert f.shape[0] % 2 == 0 and f.shape[1] % 2 == 0 and f.shape[0] >= 480
    assert f.std() > 20                                   # skeleton, traces, progress bar: not blank
    # the progress bar grows: more of the bottom row is blue at the end than at the start
    bar = lambda fr: (fr[-6, :, 2] > 150) & (fr[-6, :, 0] < 120)  # noqa: E731
    assert bar(frames[-1]).mean() > 0.9 > 0.1 > bar(frames[0]).mean()
    rrd = run_dir / "render.rrd"
    assert rrd.stat().st_size > 10_000 and rrd.read_bytes()[:4] == b"RRF2"


def test_render_over_the_trial_video(run_dir, tmp_path):
    trial_dir = tmp_path / "trial"
    shutil.copytree(SAMPLE_TRIAL, trial_dir)
    rdata = RunData(run_dir, trial_dir)
    cam = rdata.trial.camera
    w, h = cam.width // 4 * 2, cam.height // 4 * 2                 # a half-size clip is enough here
    with av.open(str(trial_dir / "clip.mp4"), "w") as c:             # frames at the trial's own times
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.codec_context.time_base = Fraction(1, 1000)
        for t in rdata.t:
            fr = av.VideoFrame.from_ndarray(np.full((h, w, 3), 60, np.uint8), format="rgb24")
            fr.pts, fr.time_base = int(round(t * 1000)), Fraction(1, 1000)
            for p in s.encode(fr):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    m = yaml.safe_load((trial_dir / "trial.yaml").read_text())
    m["video"]["file"] = "clip.mp4"
    (trial_dir / "trial.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    rdata = RunData(run_dir, trial_dir)
    info = render_mp4(rdata, tmp_path / "over_video.mp4", height=480)
    assert info["source"] == "video" and info["frames"] >= len(rdata.t) - 2
    _, frames = _decode(tmp_path / "over_video.mp4")
    f = frames[len(frames) // 2]
    left = f[:-12, : int(round(cam.width * 480 / cam.height))]
    assert abs(np.median(left) - 60) < 6                            # the video's own grey shows through
    assert (np.abs(left.astype(int) - 60).max(-1) > 80).mean() > 0.002  # and the skeleton is drawn on it
