"""Gait metrics against the simulator's truth: its true events (ground_truth/gait_events.csv, written by
the simulator from the motion's phase) and its true cycle curves. The kinematics are the simulator's
true ones, so this measures the event detector and the metric arithmetic, not the fit."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from pblfusion.body.names import COORDINATE_NAMES, TRANSLATION_COORDINATES
from pblfusion.outputs.gait import write_gait
from pblfusion.simulate import simulate_trial


@pytest.fixture(scope="module", params=["typical", "stroke"])
def sim(request, tmp_path_factory, body):
    d = simulate_trial({"population": request.param, "duration_s": 5.0},
                       tmp_path_factory.mktemp(request.param) / "trial", seed=11, index=1, body=body)
    gt = d / "ground_truth"
    ang = pd.read_csv(gt / "angles.csv")
    cal = yaml.safe_load((gt / "calibration.yaml").read_text())
    q = ang[list(COORDINATE_NAMES)].to_numpy(float)
    rot = np.array([n not in TRANSLATION_COORDINATES for n in COORDINATE_NAMES])
    q[:, rot] = np.deg2rad(q[:, rot])
    with torch.no_grad():
        kp = body(torch.tensor(q), None, torch.tensor(cal["body"]["scale"]),
                  torch.tensor(cal["body"]["marker_offsets_m"])).keypoints.numpy()
    return {"dir": d, "t": ang["time"].to_numpy(), "q": q, "kp": kp, "cal": cal,
            "events": pd.read_csv(gt / "gait_events.csv")}


def test_simulator_writes_true_events(sim):
    ev = sim["events"]
    assert list(ev.columns) == ["time", "side", "event"]
    assert np.all(np.diff(ev["time"]) > 0) and set(ev["side"]) == {"r", "l"}
    g = sim["cal"]["gait"]
    T = sim["t"][-1] - sim["t"][0]
    n_hs = int((ev["event"] == "heel_strike").sum())
    assert abs(n_hs - T * g["cadence_steps_per_min"] / 60.0) <= 2
    for s in ("r", "l"):  # each leg alternates heel strike / toe off
        kinds = ev[ev["side"] == s]["event"].tolist()
        assert all(a != b for a, b in zip(kinds, kinds[1:]))


def test_gait_metrics_match_the_truth(sim, tmp_path):
    frame = float(np.median(np.diff(sim["t"])))
    s = write_gait(tmp_path, sim["t"], sim["q"], sim["kp"], "test", sim["events"], sim["q"])
    for f in ("gait.json", "gait_cycles.csv", "gait.png"):
        assert (tmp_path / f).stat().st_size > 0
    json.loads((tmp_path / "gait.json").read_text())  # strict JSON (no NaN)
    e = s["event_errors"]
    assert e["heel_strike"]["median_abs_error_s"] <= frame, e        # the target: one video frame
    assert e["heel_strike"]["missed"] <= 1
    # toe off (Zeni's toe minimum) is late: measured 1.5-2.5 frames on these walks; bound it, claim no more
    assert e["toe_off"]["median_abs_error_s"] <= 3 * frame, e
    g = sim["cal"]["gait"]
    assert s["cadence_steps_per_min"] == pytest.approx(g["cadence_steps_per_min"], rel=0.03)
    for side in ("r", "l"):
        ps = s["per_side"][side]
        assert ps["n_strides"] >= 2
        assert ps["stride_length_m"]["mean"] == pytest.approx(g["stride_length_m"], rel=0.05)
        assert ps["stride_time_s"]["mean"] == pytest.approx(120.0 / g["cadence_steps_per_min"], rel=0.05)
        assert ps["knee_angle_rom_deg"]["mean"] > 20
    # cycle curves cut at the detected events vs the true curves cut at the true events
    assert max(s["curve_rms_vs_truth_deg"].values()) < 1.0, s["curve_rms_vs_truth_deg"]
    cyc = pd.read_csv(tmp_path / "gait_cycles.csv")
    assert set(cyc["percent"]) == set(np.linspace(0, 100, 101))
