"""fit.steps=auto: the fit stops by its stated plateau rule (recomputed here from the step records), a
resumed fit stops where an uninterrupted one does, and bad settings are refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pblfusion.fit import Fitter, FitError
from pblfusion.trial import load_trial

from test_fit import make_cfg

AUTO = ["fit.steps=auto", "fit.auto.length=60", "fit.max_steps=400", "fit.auto.tol=0.05",
        "fit.auto.window=20", "fit.auto.check_every=10", "fit.auto.ema_steps=10", "fit.auto.patience=2",
        "fit.samples_per_stream=128", "fit.warmup_steps=40", "fit.progress=false", "fit.checkpoint_every=1000"]


@pytest.fixture(scope="module")
def tiny_trial(tmp_path_factory):
    from pblfusion.simulate import simulate_trial

    return Path(simulate_trial(["duration_s=2.5"], tmp_path_factory.mktemp("sim") / "tiny", seed=5))


def rule_stop(recs: list[dict], start: int, a) -> int | None:
    """The rule as docs/decisions.md states it, written independently of the fit's code."""
    data = ("keypoint", "reprojection", "phone_gyro", "phone_attitude", "imu_attitude", "imu_gyro")
    ema, snaps, streak = {}, {}, 0
    for r in recs:
        if r["step"] < start:
            continue
        for k in data:
            if k in r:
                ema[k] = r[k] if k not in ema else ema[k] + (r[k] - ema[k]) / a.ema_steps
        n = r["step"] + 1
        if (n - start) % a.check_every:
            continue
        snaps[n] = dict(ema)
        if n - a.window not in snaps:
            continue
        old = snaps[n - a.window]
        worst = max(abs(ema[k] - old[k]) / abs(old[k]) for k in ema if k in old)
        streak = streak + 1 if worst < a.tol else 0
        if streak >= a.patience:
            return n
    return None


def test_auto_stops_by_the_plateau_rule(tiny_trial, body, tmp_path):
    cfg = make_cfg(*AUTO, f"trial.dir={tiny_trial}")
    f = Fitter(load_trial(tiny_trial), cfg, tmp_path / "a", body)
    assert f.auto and f.total_steps == 60 and f.max_steps == 400
    assert f.calib_start_step == 18 and f.plateau_start_step == 27   # fit.auto fractions of fit.auto.length
    assert f.cfg.optim.calib_start == 0.3 and (f.cfg.anneal.start, f.cfg.anneal.end) == (0.3, 0.45)
    f.warmup()
    recs = []
    while not f.done:
        recs.append(f.one_step())
    assert f.step < f.max_steps, "did not stop by the rule"
    assert f.plateau["stopped_at"] == f.step
    assert rule_stop(recs, f.plateau_start_step, cfg.fit.auto) == f.step
    assert "imu_attitude" in recs[-1] and f.calib_initialised
    assert any("fit.steps=auto: stopped at step" in n for n in f.notes)


def test_auto_resume_stops_where_the_uninterrupted_fit_does(tiny_trial, body, tmp_path):
    cfg = make_cfg(*AUTO, f"trial.dir={tiny_trial}")
    full = Fitter(load_trial(tiny_trial), cfg, tmp_path / "a", body)
    full.run(progress=False)
    part = Fitter(load_trial(tiny_trial), cfg, tmp_path / "b", body)
    part.warmup()
    for _ in range(full.plateau_start_step + 15):  # interrupted while the rule is watching
        part.one_step()
    part.save()
    resumed = Fitter(load_trial(tiny_trial), cfg, tmp_path / "b", body)
    resumed.load(tmp_path / "b" / "checkpoint.pt")
    resumed.run(progress=False)
    assert resumed.step == full.step < full.max_steps
    for (n, a), (_, b) in zip(full.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-6), n


def test_a_fixed_number_of_steps_still_works_and_bad_values_are_refused(tiny_trial, body, tmp_path):
    cfg = make_cfg("fit.steps=25", "fit.samples_per_stream=64", "fit.warmup_steps=5", "fit.progress=false",
                   f"trial.dir={tiny_trial}")
    f = Fitter(load_trial(tiny_trial), cfg, tmp_path / "a", body)
    assert not f.auto and f.total_steps == f.max_steps == 25 and f.calib_start_step == 12
    f.run(progress=False)
    assert f.step == 25 and f.plateau == {}
    for bad in (["fit.steps=0"], ["fit.steps=often"], ["fit.steps=auto", "fit.auto.window=30"]):
        with pytest.raises(FitError, match="fit.steps"):
            Fitter(load_trial(tiny_trial), make_cfg(*bad, f"trial.dir={tiny_trial}"), tmp_path / "c", body)
