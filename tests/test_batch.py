"""Many trials at once (pblfusion/batch.py, fit.session=batch): one batched step gives every trial the
loss terms and gradients of its own single fit; the CLI fits two trials of different lengths into their
own run dirs with the single fit's files, and a rerun skips them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from pblfusion.batch import BatchFitter, run_batch
from pblfusion.export import coordinates_frame
from pblfusion.fit import Fitter
from pblfusion.trial import load_trial

from test_fit import make_cfg

ROOT = Path(__file__).resolve().parents[1]
FAST = ["fit.steps=40", "fit.samples_per_stream=64", "fit.warmup_steps=10", "fit.progress=false",
        "fit.checkpoint_every=1000", "fit.threads=1", "optim.calib_start=0.5"]


@pytest.fixture(scope="module")
def two_trials(tmp_path_factory, body):
    """A 2 s and a 3 s simulated walk (different lengths: different sample counts per step)."""
    from pblfusion.simulate import simulate_trial

    out = tmp_path_factory.mktemp("batch")
    a = simulate_trial(["duration_s=2"], out / "short", seed=5, body=body)
    b = simulate_trial(["duration_s=3"], out / "long", seed=6, body=body)
    return Path(a), Path(b)


def _fitter(trial_dir: Path, cfg, run_dir: Path, body, seed: int) -> Fitter:
    f = Fitter(load_trial(trial_dir), cfg, run_dir, body)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # a generic state: every parameter away from its initial value
        for _, p in sorted(f.model.named_parameters()):
            p.add_(0.02 * torch.randn(p.shape, generator=g))
    f.step = int(0.8 * f.total_steps)  # sensors join at this step (closed-form calibration), IMU terms on
    return f


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b||: relative error of a whole gradient (float32 rounding in another summation order)."""
    return float((a - b).norm()) / max(float(b.norm()), 1e-12)


def _rel_max(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest element error relative to b's largest element."""
    return float((a - b).abs().max()) / max(float(b.abs().max()), 1e-12)


def test_one_batched_step_is_each_trials_own_step(two_trials, tmp_path, body):
    cfgs = [make_cfg(*FAST), make_cfg(*FAST, "fit.samples_per_stream=48")]   # and different rows per step
    alone = [_fitter(t, c, tmp_path / f"alone{k}", body, 10 + k) for k, (t, c) in enumerate(zip(two_trials, cfgs))]
    batched = [_fitter(t, c, tmp_path / f"batch{k}", body, 10 + k) for k, (t, c) in enumerate(zip(two_trials, cfgs))]
    assert alone[0].n_samples != alone[1].n_samples
    assert alone[0].data.t1 != alone[1].data.t1
    recs_alone = [f.one_step() for f in alone]

    calls = {"forward": 0, "segment_kinematics": 0}
    bf = BatchFitter(batched)
    for f in batched:  # the closed-form calibration (its own kinematics calls), as one_step would start it
        f._maybe_start_calibration()
    orig_forward, orig_seg = body.forward, body.segment_kinematics

    def forward(*a, **k):
        calls["forward"] += 1
        return orig_forward(*a, **k)

    def seg(*a, **k):
        calls["segment_kinematics"] += 1
        return orig_seg(*a, **k)

    body.forward, body.segment_kinematics = forward, seg
    try:
        recs_batch = bf.one_step()
    finally:
        del body.forward, body.segment_kinematics
    # one body-model call per kind for both trials: video keypoints, IMU rows plain, IMU rows with rates
    assert calls == {"forward": 1, "segment_kinematics": 2}
    assert set(recs_batch) == {0, 1}
    worst = worst_max = 0.0
    for k, (fa, fb) in enumerate(zip(alone, batched)):
        ra, rb = recs_alone[k], recs_batch[k]
        assert set(ra) == set(rb) and "imu_gyro" in ra and "imu_attitude" in ra
        for term, v in ra.items():
            assert rb[term] == pytest.approx(v, rel=1e-6, abs=1e-9), (k, term)
        pa, pb = dict(fa.model.named_parameters()), dict(fb.model.named_parameters())
        assert set(pa) == set(pb)
        for n, a in pa.items():
            ga, gb = a.grad, pb[n].grad
            assert (ga is None) == (gb is None), n
            if ga is not None:
                # rows of all trials in one kinematics call: the per-trial sums over rows (scale, marker
                # offsets) are taken in another order; measured: norm 4e-7, largest element 1.2e-6 of the max
                assert _rel(gb, ga) <= 1e-6, (k, n, _rel(gb, ga))
                assert _rel_max(gb, ga) <= 5e-6, (k, n, _rel_max(gb, ga))
                worst = max(worst, _rel(gb, ga))
                worst_max = max(worst_max, _rel_max(gb, ga))
            assert _rel(pb[n].detach(), a.detach()) <= 1e-6, (k, n)   # the same Adam step
        assert fa.step == fb.step and torch.equal(fa.gen.get_state(), fb.gen.get_state())
        assert [g["lr"] for g in fa.optim.param_groups] == [g["lr"] for g in fb.optim.param_groups]
    print(f"batched vs alone gradients: largest relative error {worst:.2e} (norm), {worst_max:.2e} (element)")


def test_interrupted_batch_resumes_and_matches_separate_fits(two_trials, tmp_path, body):
    trials = [load_trial(t) for t in two_trials]
    cfg = make_cfg(*FAST)
    whole = [Fitter(t, cfg, tmp_path / "w" / t.id, body) for t in trials]
    for f in whole:   # the reference: each trial's own single fit
        f.warmup()
        while not f.done:
            f.one_step()
    dirs = [tmp_path / "b" / t.id for t in trials]
    for d in dirs:
        d.mkdir(parents=True)
    cut = BatchFitter([Fitter(t, cfg, d, body) for t, d in zip(trials, dirs)])
    for f in cut.fitters:
        f.warmup()
    while cut.fitters[0].step < cfg.fit.steps - 7:   # after the sensors joined
        cut.one_step()
    cut.save()
    results = run_batch(make_cfg(*FAST, "fit.resume=true"), trials, dirs, body=body, progress=False)
    for f, r, d in zip(whole, results, dirs):
        assert r.steps == cfg.fit.steps and r.run_dir == d
        q_batch = pd.read_csv(d / "kinematics.csv")
        q_alone = coordinates_frame(f.trial.video.time, f.model.coordinates(
            f.data.model_time(f.trial.video.time)).double().numpy())
        # 40 steps apart from float32 rounding (the csv has 6 decimals; degrees and metres); pelvis_ty in
        # kinematics.csv is the height above the floor (pblfusion/outputs/floor.py)
        cols = [c for c in q_alone.columns if c != "pelvis_ty"]
        assert np.abs(q_batch[cols].to_numpy() - q_alone[cols].to_numpy()).max() <= 1e-3


def test_cli_batch_of_two_trials_writes_single_fit_files_and_skips_on_rerun(two_trials, tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "pblfusion.fit", f"trial.dirs=[{two_trials[0]},{two_trials[1]}]",
           "fit.session=batch", f"hydra.run.dir={run}", *FAST]
    p = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    summaries = {}
    for t in two_trials:
        rd = run / load_trial(t).id
        for f in ("kinematics.csv", "kinematics.mot", "calibration.yaml", "metrics.json", "residuals.json",
                  "calibration_errors.json", "summary.json", "report.txt", "checkpoint.pt", "config_resolved.yaml"):
            assert (rd / f).is_file(), (rd, f)
        s = json.loads((rd / "summary.json").read_text())
        assert s["status"] == "ok" and s["steps"] == 40 and s["trial_id"] == load_trial(t).id
        assert "fitted in a batch of 2 trials" in (rd / "report.txt").read_text()
        summaries[rd] = (rd / "summary.json").stat().st_mtime
    p = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0 and p.stdout.count("already done") == 2, p.stdout[-2000:]
    assert all(rd.joinpath("summary.json").stat().st_mtime == m for rd, m in summaries.items())


def test_study_batch_layout_and_default():
    """``python -m pblfusion.study`` runs one job per trial and condition by default (decisions B5);
    ``--batch`` makes one batch job per condition, whose trial dirs are what the job table reads."""
    from pathlib import Path

    from pblfusion.study import fit_command, run_names

    kw = {"modes": "video,fusion", "experiments": "none,occlusion", "steps": None, "jobs": 2, "extra": []}
    per_trial = fit_command(Path("/t"), Path("/f"), ["a", "b"], **kw)
    assert "trial.name=a,b" in per_trial and "fit.session=batch" not in per_trial
    batched = fit_command(Path("/t"), Path("/f"), ["a", "b"], batch=True, **kw)
    assert "trial.dirs=[/t/a,/t/b]" in batched and "fit.session=batch" in batched
    assert "hydra.output_subdir=null" in batched
    assert run_names(["a"], "video,fusion", "none", batch=True) == ["video_none/a", "fusion_none/a"]
    assert run_names(["a"], "video,fusion", "none") == ["a/video_none", "a/fusion_none"]
