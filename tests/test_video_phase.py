"""A fusion fit started from a video fit's first phase (fit.save_video_phase / fit.start_from) is the fusion
fit run from the beginning, bit for bit; a phase of another trial or configuration is refused with its
reason and the fit runs from the beginning."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from pblfusion.fit import VIDEO_PHASE, resumed_fitter, run
from pblfusion.trial import load_trial

from test_fit import make_cfg

FAST = ["fit.steps=40", "fit.samples_per_stream=64", "fit.warmup_steps=10", "fit.progress=false",
        "fit.checkpoint_every=1000", "fit.threads=1", "optim.calib_start=0.5"]


@pytest.fixture(scope="module")
def walk(tmp_path_factory, body):
    from pblfusion.simulate import simulate_trial

    out = tmp_path_factory.mktemp("phase")
    return Path(simulate_trial(["duration_s=2"], out / "walk", seed=8, body=body))


def _state(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)


def test_fusion_from_the_video_phase_equals_the_fusion_fit(walk, tmp_path, body):
    video = tmp_path / "video"
    run(make_cfg(*FAST, f"trial.dir={walk}", "fit.mode=video", "fit.save_video_phase=true"), video, body=body)
    phase = video / VIDEO_PHASE
    assert phase.is_file() and torch.load(phase, weights_only=True)["step"] == 20  # 0.5 x 40 steps
    run(make_cfg(*FAST, f"trial.dir={walk}", "fit.mode=fusion"), tmp_path / "scratch", body=body)
    run(make_cfg(*FAST, f"trial.dir={walk}", "fit.mode=fusion", f"fit.start_from={phase}"),
        tmp_path / "branched", body=body)
    a, b = _state(tmp_path / "scratch"), _state(tmp_path / "branched")
    assert a["step"] == b["step"] == 40
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert a["history"] == b["history"]
    assert any("taken from the video fit" in n for n in b["notes"])
    sa = json.loads((tmp_path / "scratch" / "metrics.json").read_text())
    sb = json.loads((tmp_path / "branched" / "metrics.json").read_text())
    assert sa == sb


@pytest.mark.parametrize("override, reason", [("loss.keypoint.weight=2.0", "loss.keypoint.weight"),
                                              ("optim.calib_start=0.25", "sensors join at step 10")])
def test_a_phase_of_another_configuration_is_refused(walk, tmp_path, body, override, reason):
    video = tmp_path / "video"
    run(make_cfg(*FAST, f"trial.dir={walk}", "fit.mode=video", "fit.save_video_phase=true"), video, body=body)
    cfg = make_cfg(*FAST, f"trial.dir={walk}", "fit.mode=fusion", override, f"fit.start_from={video / VIDEO_PHASE}")
    f = resumed_fitter(load_trial(walk), cfg, tmp_path / "fusion", body)
    assert f.step == 0
    note = next(n for n in f.notes if "fit.start_from not used" in n)
    assert reason in note


def test_a_missing_phase_is_a_note_not_an_error(walk, tmp_path, body):
    cfg = make_cfg(*FAST, f"trial.dir={walk}", "fit.mode=fusion", f"fit.start_from={tmp_path / 'none.pt'}")
    f = resumed_fitter(load_trial(walk), cfg, tmp_path / "fusion", body)
    assert f.step == 0 and any("does not exist" in n for n in f.notes)
