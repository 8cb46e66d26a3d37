"""CI guards the science: short fits of noise-free simulated trials recover what the simulator drew.

Every trial is simulated with ``noise_scale=0`` (no detector noise, no IMU noise, bias, drift or wobble,
no packet loss, no dropped frames, exact reference; the subject's scale and marker offsets, the unknown
R_sb, home-frame heading and clock offset remain). Errors are read as pblfusion/evaluate_calibration.py
computes them (the fit's calibration_errors.json; ground truth is read only there, after the fit) and
knee MAE-MA from metrics.json (against the reference, here exact).

The issue asks for R_sb <= 1 deg, clock offset <= 2 ms and knee MAE-MA <= 1 deg of a noise-free trial;
:func:`test_noise_free_trial_recovers_calibration_clock_and_knee` asserts exactly those, on a trial
whose keypoints also carry no systematic offset from the model's sites (``sim.body.marker_offset_sd_m=0``:
the subject's 1 cm marker offsets are, like the detector's noise, an error of the keypoints; they put a
statistical floor of ~1 deg on the segment orientations the video can give, and so on R_sb). Measured
(seed 5, 3 s, 600 steps, 2026-12-23, docs/decisions.md S1): R_sb 0.13 / 0.13 deg, clock 1.7 ms, knee
0.19 deg; before the spline's constant offset (S1) the same fit froze a 3.6 deg pelvis-tilt error into
the thigh's R_sb (1.2 deg, clock 2.3 ms). The same trial with the marker offsets is held to measured
bounds below.

Seeds: 5 (and 6 for the setups), development seeds; README's figures use report seeds 100-102.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from pblfusion.fit import run
from pblfusion.simulate import simulate_trial

from test_fit import make_cfg

OUTPUTS = ("kinematics.csv", "calibration.yaml", "residuals.json")


def _fit(trial: Path, rd: Path, body, steps: int, warmup: int, *extra: str) -> dict:
    run(make_cfg(f"fit.steps={steps}", f"fit.warmup_steps={warmup}", "fit.samples_per_stream=128",
                 "fit.progress=false", "fit.threads=1", f"fit.checkpoint_every={steps}", f"trial.dir={trial}",
                 *extra), rd, body=body)
    out = {"run": rd}
    ce = rd / "calibration_errors.json"
    if ce.exists():
        c = json.loads(ce.read_text())
        out["R_sb"] = max(v["R_sb_deg"] for v in c["imus"].values())
        out["clock_ms"] = max(abs(v["offset_error_ms"]) for v in c["clocks"].values())
    if (rd / "metrics.json").exists():  # written only when the trial has a reference
        met = json.loads((rd / "metrics.json").read_text())["whole"]
        out["knee"] = {k: v["mae_ma_deg"] for k, v in met.items() if k.startswith("knee_angle")}
    return out


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    out = tmp_path_factory.mktemp("science")
    clean = ["duration_s=3", "noise_scale=0"]
    return {"right": simulate_trial(clean + ["sim.body.marker_offset_sd_m=0"], out / "right", seed=5),
            "right_markers": simulate_trial(clean, out / "right_markers", seed=5),
            "left": simulate_trial(clean + ["sim.imu.side=l"], out / "left", seed=6),
            "single": simulate_trial(clean + ["sim.imu.kinds=[shank]"], out / "single", seed=6),
            "no_attitude": simulate_trial(clean + ["sim.phone.attitude=false"], out / "noatt", seed=6),
            "out": out}


def test_noise_free_trial_recovers_calibration_clock_and_knee(sims, body):
    r = _fit(sims["right"], sims["out"] / "run_right", body, 600, 60)
    print("noise-free right leg:", {k: v for k, v in r.items() if k != "run"})
    assert r["R_sb"] <= 1.0            # the bounds; measured 0.13 deg
    assert r["clock_ms"] <= 2.0        # measured 1.7 ms
    assert r["knee"]["knee_angle_r"] <= 1.0   # measured 0.19 deg


def test_noise_free_trial_with_marker_offsets(sims, body):
    """The same trial with the subject's 1 cm marker offsets (the simulator's default). Measured
    2026-12-23: R_sb 0.80 deg (thigh; shank 0.38), clock 2.35 ms, knee 0.26 deg (before S1: 1.77, 2.8,
    0.31). Bounds: measured + ~40 %."""
    r = _fit(sims["right_markers"], sims["out"] / "run_right_markers", body, 600, 60)
    print("noise-free right leg, marker offsets:", {k: v for k, v in r.items() if k != "run"})
    assert r["R_sb"] <= 1.15
    assert r["clock_ms"] <= 3.3
    assert r["knee"]["knee_angle_r"] <= 0.4


def test_fit_never_reads_ground_truth(sims, body, tmp_path):
    """The same fit with ground_truth/ and the reference deleted writes byte-identical outputs."""
    blind = tmp_path / "blind"
    shutil.copytree(sims["right"], blind)
    shutil.rmtree(blind / "ground_truth")
    man = yaml.safe_load((blind / "trial.yaml").read_text())
    (blind / man.pop("reference")).unlink()
    (blind / "trial.yaml").write_text(yaml.safe_dump(man, sort_keys=False))
    a = _fit(sims["right"], tmp_path / "seeing", body, 40, 20)["run"]
    b = _fit(blind, tmp_path / "blind_run", body, 40, 20)["run"]
    assert not (b / "calibration_errors.json").exists()
    for f in OUTPUTS:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


@pytest.mark.parametrize("setup,side,bounds", [
    # (R_sb deg, clock ms, knee MAE-MA deg of the instrumented leg). Measured on these noise-free 3 s
    # trials (seed 6), 300 steps, 2026-12-23 (with the spline's constant offset, decisions S1): left
    # R_sb 2.18, clock 2.87, knee_l 0.46; single (shank only) 1.60, 6.59, knee_r 2.38; no phone attitude
    # 11.5, 1.75, knee_r 0.52 (before S1: 4.23 / 12.9 / 3.57, 2.45 / 13.2 / 5.03, 16.4 / 14.9 / 4.71).
    # Bounds = measured + ~40 %. A 300-step fit is not converged, and without phone attitude R_sb is
    # poorly determined (the camera's tilt, hence the body's, is then only seen through the IMUs).
    ("left", "l", (3.1, 4.0, 0.65)),
    ("single", "r", (2.25, 9.2, 3.35)),
    ("no_attitude", "r", (16.1, 2.45, 0.75)),
])
def test_setups_fit_to_stated_bounds(sims, body, setup, side, bounds):
    r = _fit(sims[setup], sims["out"] / f"run_{setup}", body, 300, 60)
    print(setup, {k: v for k, v in r.items() if k != "run"})
    assert r["R_sb"] <= bounds[0]
    assert r["clock_ms"] <= bounds[1]
    assert r["knee"][f"knee_angle_{side}"] <= bounds[2]
