"""Preemption without SLURM: a warning signal mid-fit -> checkpoint -> the previous handler (submitit's
requeue, stood in for here) -> the resumed fit ends with the same kinematics as an uninterrupted one;
periodic wall-time checkpoints; unreadable or foreign checkpoints are moved aside, never executed."""

from __future__ import annotations

import logging
import os
import signal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pblfusion import preempt
from pblfusion.config import register
from pblfusion.fit import Fitter, run
from pblfusion.trial import load_trial

ROOT = Path(__file__).resolve().parents[1]
FAST = ["fit.steps=40", "fit.samples_per_stream=64", "fit.warmup_steps=10", "fit.progress=false",
        "fit.checkpoint_every=1000", "fit.checkpoint_every_s=0", "fit.threads=1", "optim.calib_start=0.5"]


def make_cfg(*overrides: str):
    register()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return OmegaConf.to_object(compose("fit", overrides=list(overrides)))


@pytest.fixture(scope="module")
def trial_dir(tmp_path_factory):
    from pblfusion.simulate import simulate_trial

    return Path(simulate_trial(["duration_s=2.0"], tmp_path_factory.mktemp("sim") / "t", seed=3))


@pytest.fixture(scope="module")
def reference(trial_dir, body, tmp_path_factory):
    """kinematics.csv of an uninterrupted fit."""
    rd = tmp_path_factory.mktemp("ref") / "run"
    run(make_cfg(*FAST, f"trial.dir={trial_dir}"), rd, body=body)
    return pd.read_csv(rd / "kinematics.csv")


class Requeued(Exception):
    """What submitit's handler does after requeueing: end the process (sys.exit); an exception here."""


def max_diff(a: pd.DataFrame, b: pd.DataFrame) -> float:
    assert list(a.columns) == list(b.columns) and len(a) == len(b)
    return float(np.max(np.abs(a.to_numpy() - b.to_numpy())))


@pytest.mark.parametrize("signum", [signal.SIGUSR2, signal.SIGTERM])
def test_signal_mid_fit_checkpoints_hands_on_and_resume_matches(signum, trial_dir, body, reference, tmp_path,
                                                               monkeypatch):
    calls = []

    def submitit_like(s, frame):  # stands in for submitit's checkpoint_and_try_requeue
        calls.append((s, json_step(tmp_path / "run")))
        raise Requeued

    old = signal.signal(signum, submitit_like)
    cfg = make_cfg(*FAST, f"trial.dir={trial_dir}")
    real_step = Fitter.one_step

    def one_step(self):
        rec = real_step(self)
        if self.step == 17 and not calls:
            os.kill(os.getpid(), signum)  # arrives mid-run, is acted on between steps
        return rec

    monkeypatch.setattr(Fitter, "one_step", one_step)
    try:
        with pytest.raises(Requeued):
            run(cfg, tmp_path / "run", body=body)
    finally:
        signal.signal(signum, old)
    # the checkpoint was on disk, at the step the signal arrived, before the previous handler ran
    assert calls == [(signum, 17)]
    assert not (tmp_path / "run" / "summary.json").exists()
    assert signal.getsignal(signum) is old  # the guard restored the handlers it replaced
    monkeypatch.setattr(Fitter, "one_step", real_step)
    res = run(cfg, tmp_path / "run", body=body)  # the requeued job: same command, resumes
    assert res.steps == 40
    assert max_diff(pd.read_csv(tmp_path / "run" / "kinematics.csv"), reference) <= 1e-6


def test_sigterm_after_a_handler_that_returns_ends_the_fit_after_its_checkpoint(trial_dir, body, tmp_path,
                                                                                monkeypatch):
    """submitit only logs SIGTERM ('Bypassing signal SIGTERM'); SLURM's SIGKILL follows: checkpoint, exit 143."""
    seen = []
    old = signal.signal(signal.SIGTERM, lambda s, f: seen.append(s))
    real_step = Fitter.one_step

    def one_step(self):
        rec = real_step(self)
        if self.step == 9:
            os.kill(os.getpid(), signal.SIGTERM)
        return rec

    monkeypatch.setattr(Fitter, "one_step", one_step)
    try:
        with pytest.raises(SystemExit) as e:
            run(make_cfg(*FAST, f"trial.dir={trial_dir}"), tmp_path / "run", body=body)
    finally:
        signal.signal(signal.SIGTERM, old)
    assert e.value.code == 143 and seen == [signal.SIGTERM]
    assert json_step(tmp_path / "run") == 9


def json_step(run_dir: Path) -> int:
    return int(torch.load(run_dir / "checkpoint.pt", weights_only=True)["step"])


def test_periodic_wall_time_checkpoints():
    t = [0.0]
    saves = []
    g = preempt.StopGuard(lambda: saves.append(t[0]), every_s=10.0, clock=lambda: t[0])
    with g:
        for _ in range(25):
            t[0] += 1.5
            g.between_steps()
    assert saves == [10.5, 21.0, 31.5]
    g0 = preempt.StopGuard(lambda: saves.append("x"), every_s=0.0, clock=lambda: t[0])
    t[0] += 1e6
    g0.between_steps()
    assert saves[-1] != "x"  # 0 switches them off


def test_killed_fit_resumes_from_periodic_checkpoint(trial_dir, body, reference, tmp_path, monkeypatch):
    """SIGKILL cannot be caught: the fit resumes from the last periodic checkpoint (here: every step by
    wall time, the "kill" an exception that bypasses every handler) and ends with the same result."""
    cfg = make_cfg(*FAST, f"trial.dir={trial_dir}", "fit.checkpoint_every_s=1e-9")
    real_step = Fitter.one_step

    class Killed(BaseException):
        pass

    def one_step(self):
        if self.step == 23:
            raise Killed
        return real_step(self)

    monkeypatch.setattr(Fitter, "one_step", one_step)
    with pytest.raises(Killed):
        run(cfg, tmp_path / "run", body=body)
    assert json_step(tmp_path / "run") == 23
    monkeypatch.setattr(Fitter, "one_step", real_step)
    run(cfg, tmp_path / "run", body=body)
    assert max_diff(pd.read_csv(tmp_path / "run" / "kinematics.csv"), reference) <= 1e-6


@pytest.mark.parametrize("damage", ["truncated", "foreign_object", "missing_fields", "older_model"])
def test_bad_checkpoint_is_moved_aside_with_a_message(damage, trial_dir, body, reference, tmp_path, caplog):
    rd = tmp_path / "run"
    rd.mkdir()
    ck = rd / "checkpoint.pt"
    if damage == "truncated":
        torch.save({"step": 3, "model": {"w": torch.zeros(1000)}}, ck)
        ck.write_bytes(ck.read_bytes()[:200])
    elif damage == "foreign_object":  # an arbitrary class: the weights-only unpickler refuses it
        torch.save({"step": 3, "payload": Path("/tmp")}, ck)
    elif damage == "older_model":  # a sound checkpoint of this trial from before trajectory.offset (S1)
        st = Fitter(load_trial(trial_dir), make_cfg(*FAST, f"trial.dir={trial_dir}"), rd, body).state()
        del st["model"]["trajectory.offset"]
        torch.save(st, ck)
    else:
        torch.save({"step": 3}, ck)
    with caplog.at_level(logging.WARNING, logger="pblfusion.preempt"):
        res = run(make_cfg(*FAST, f"trial.dir={trial_dir}"), rd, body=body)
    assert (rd / "checkpoint.pt.corrupt").exists()
    msg = caplog.text
    assert str(ck) in msg and "moved aside to checkpoint.pt.corrupt" in msg
    assert {"truncated": "unreadable", "foreign_object": "unreadable",
            "missing_fields": "missing", "older_model": "does not match this fit's model"}[damage] in msg
    assert any("moved aside" in n for n in res.notes)
    assert max_diff(pd.read_csv(rd / "kinematics.csv"), reference) <= 1e-6  # fitted from the beginning


def test_read_checkpoint_uses_weights_only(tmp_path, monkeypatch):
    seen = {}
    real = torch.load

    def spy(*a, **k):
        seen.update(k)
        return real(*a, **k)

    monkeypatch.setattr(torch, "load", spy)
    torch.save({k: 0 for k in preempt.REQUIRED_KEYS}, tmp_path / "c.pt")
    preempt.read_checkpoint(tmp_path / "c.pt")
    assert seen["weights_only"] is True
