"""The fit: loss terms by hand, sensor predictions vs finite differences, a short real fit, resume."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scipy.spatial.transform import Rotation

from pblfusion import losses
from pblfusion.config import register
from pblfusion.fit import Fitter, FitError, run
from pblfusion.rotations import vee
from pblfusion.sensors import estimate_clock_offset, solve_sensor_rotation
from pblfusion.trial import load_trial

ROOT = Path(__file__).resolve().parents[1]


def make_cfg(*overrides: str):
    register()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        dcfg = compose("fit", overrides=list(overrides))
    return OmegaConf.to_object(dcfg)


@pytest.fixture(scope="module")
def tiny_trial(tmp_path_factory):
    """A 2.5 s simulated walk with ground truth (the simulator's own API)."""
    from pblfusion.simulate import simulate_trial

    out = tmp_path_factory.mktemp("sim")
    return Path(simulate_trial(["duration_s=2.5"], out / "tiny", seed=5))


# ---- loss terms against hand-computed values --------------------------------------------------------

def test_huber_by_hand():
    r = torch.tensor([0.0, 1.0, 3.0, 10.0])
    assert torch.allclose(losses.huber(r, 2.0), torch.tensor([0.0, 0.5, 2 * (3 - 1), 2 * (10 - 1.0)]))


def test_keypoint_residual_is_mean_centred_and_rotated():
    # two keypoints; the detection is the model shifted by 5 m and rotated by R_nc^T, except that the
    # second keypoint is 3 cm off along x: after centring each point is 1.5 cm away
    p_n = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    R = torch.tensor(Rotation.from_euler("z", 30, degrees=True).as_matrix(), dtype=torch.float32)[None]
    det_n = p_n + torch.tensor([5.0, 0, 0]) + torch.tensor([[0.0, 0, 0], [0.03, 0, 0]])
    det_c = (R.transpose(-1, -2)[:, None] @ det_n[..., None])[..., 0]
    r = losses.keypoint_residual_cm(p_n, det_c, R, torch.ones(1, 2, dtype=torch.bool))
    assert torch.allclose(r, torch.tensor([[1.5, 1.5]]), atol=1e-4)


def test_reprojection_residual_by_hand():
    cam = {"fx": 1000.0, "fy": 1000.0, "cx": 500.0, "cy": 400.0, "distortion": torch.zeros(5)}
    p_n = torch.tensor([[[0.1, 0.2, 2.0]]])   # R_nc = I: camera frame = world frame
    x = torch.tensor([[[500 + 50 + 3.0, 400 + 100 - 4.0]]])
    r = losses.reprojection_residual_px(p_n, torch.eye(3)[None], x, cam)
    assert float(r) == pytest.approx(5.0, abs=1e-4)


def test_attitude_and_vector_residuals_by_hand():
    Ra = torch.eye(3)[None]
    Rb = torch.tensor(Rotation.from_rotvec([0, 0, math.radians(7)]).as_matrix(), dtype=torch.float32)[None]
    assert float(losses.attitude_residual_deg(Ra, Rb)) == pytest.approx(7.0, abs=1e-4)
    w = losses.vector_residual_deg_s(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[math.radians(3), math.radians(4), 0]]))
    assert float(w) == pytest.approx(5.0, abs=1e-4)


# ---- closed-form calibration --------------------------------------------------------------------

def test_procrustes_recovers_sensor_rotation_and_heading_any_mount():
    rng = np.random.default_rng(0)
    R_nb = Rotation.random(200, random_state=1).as_matrix()
    R_sb = Rotation.random(random_state=2).as_matrix()  # any mount, upside down included
    psi = 0.7
    Rz = Rotation.from_euler("z", psi).as_matrix()
    R_nps = Rz.T @ R_nb @ R_sb.T   # R_nn' R_n's R_sb = R_nb
    R_est, psi_est, rms = solve_sensor_rotation(R_nb, R_nps)
    assert np.degrees((Rotation.from_matrix(R_est).inv() * Rotation.from_matrix(R_sb)).magnitude()) < 0.5
    assert abs(psi_est - psi) < math.radians(0.5) and rms < 0.5
    del rng


def test_clock_offset_from_gyro_norms():
    t_mod = np.linspace(0, 6, 1200)
    sig = lambda t: np.abs(np.sin(2 * np.pi * 0.9 * t)) + 0.3 * np.sin(2 * np.pi * 2.3 * t) ** 2  # noqa: E731
    delta = 0.137
    t_imu = np.linspace(0.5, 5.0, 2500)
    est = estimate_clock_offset([(t_imu, sig(t_imu + delta), t_mod, sig(t_mod))], 0.0, 0.5)
    assert abs(est.delta_s - delta) < 0.004 and est.trustworthy


# ---- sensor predictions vs finite differences of the predicted orientations ------------------------

def test_predicted_gyros_equal_finite_differences(tiny_trial, body):
    cfg = make_cfg("trajectory=mlp", "trajectory.width=32", "trajectory.depth=2", f"trial.dir={tiny_trial}")
    f = Fitter(load_trial(tiny_trial), cfg, "/tmp/unused", body)
    m = f.model.double()
    with torch.no_grad():
        for p in m.trajectory.parameters():
            p.add_(0.2 * torch.randn_like(p))
        m.calib.rsb.copy_(torch.tensor([[0.3, -1.0, 2.0], [2.5, 0.1, -0.4]]))
    t = torch.linspace(f.data.t0 + 0.2, f.data.t1 - 0.2, 25, dtype=torch.float64)
    h = 1e-5
    for k in range(len(f.data.imus)):
        w_s = m.imu_gyro(k, t)
        Rp, Rm, R0 = (m.segment_orientation(k, t + h), m.segment_orientation(k, t - h),
                      m.segment_orientation(k, t))
        w_b = vee(R0.transpose(-1, -2) @ (Rp - Rm) / (2 * h))
        w_fd = (m.calib.R_sb()[k] @ w_b[..., None])[..., 0]
        assert torch.allclose(w_s, w_fd, atol=1e-5)
    R, w_c = m.camera(t, rates=True)
    Rp, _ = m.camera(t + h, rates=False)
    Rm, _ = m.camera(t - h, rates=False)
    assert torch.allclose(w_c, vee(R.transpose(-1, -2) @ (Rp - Rm) / (2 * h)), atol=1e-5)


# ---- a short real fit ---------------------------------------------------------------------------

FAST = ["fit.steps=120", "fit.samples_per_stream=128", "fit.warmup_steps=40", "fit.progress=false",
        "fit.checkpoint_every=40"]


def test_short_fit_decreases_every_loss_and_writes_every_output(tiny_trial, body, tmp_path):
    cfg = make_cfg(*FAST, f"trial.dir={tiny_trial}")
    res = run(cfg, tmp_path / "run", body=body)
    h = res.history
    for term in ("keypoint", "reprojection", "phone_gyro", "phone_attitude"):
        first = np.mean([x[term] for x in h[:2]])
        last = np.mean([x[term] for x in h[-2:]])
        assert last < first, (term, first, last)
    sensor = [x for x in h if "imu_attitude" in x]
    assert len(sensor) >= 4
    for term in ("imu_attitude", "imu_gyro"):
        assert sensor[-1][term] < sensor[0][term], term
    rd = tmp_path / "run"
    for f in ("kinematics.csv", "kinematics.mot", "calibration.yaml", "residuals.json", "metrics.json",
              "angles_at_reference.csv", "summary.json", "traces.png", "losses.png", "checkpoint.pt"):
        assert (rd / f).exists(), f
    kin = np.genfromtxt(rd / "kinematics.csv", delimiter=",", names=True)
    assert kin.dtype.names[0] == "time" and len(kin.dtype.names) == 41
    resid = json.loads((rd / "residuals.json").read_text())
    assert all(resid[k] is not None for k in ("keypoint_cm", "reprojection_px", "phone_gyro_deg_s",
                                               "imu_gyro_deg_s", "attitude_deg"))
    cal = yaml.safe_load((rd / "calibration.yaml").read_text())
    assert {i["name"] for i in cal["imus"]} == {"thigh_r", "shank_r"} and "imu" in cal["clocks"]
    assert json.loads((rd / "summary.json").read_text())["status"] == "ok"
    # the run records evaluate reads (pblfusion.runs) parse what the fit wrote
    from pblfusion.runs import Metrics, Residuals, Summary
    summary = Summary.read(rd / "summary.json")
    assert summary.ok and summary.mode == "fusion" and summary.steps == 120
    assert Residuals.read(rd / "residuals.json").to_json() == resid
    assert Metrics.read(rd / "metrics.json", experiment=summary.experiment).sensor_side == "r"
    # idempotent: a finished run dir is skipped
    assert run(cfg, rd, body=body) is None


def test_resume_equals_uninterrupted(tiny_trial, body, tmp_path):
    cfg = make_cfg(*FAST, "fit.steps=60", "optim.calib_start=0.5", f"trial.dir={tiny_trial}")
    full = Fitter(load_trial(tiny_trial), cfg, tmp_path / "a", body)
    full.run(progress=False)
    part = Fitter(load_trial(tiny_trial), cfg, tmp_path / "b", body)
    part.cfg.fit.steps = 60
    part.warmup()
    for _ in range(25):  # "interrupted" after 25 steps, checkpoint written
        part.one_step()
    part.save()
    resumed = Fitter(load_trial(tiny_trial), cfg, tmp_path / "b", body)
    resumed.load(tmp_path / "b" / "checkpoint.pt")
    assert resumed.step == 25
    resumed.run(progress=False)
    for (n, a), (_, b) in zip(full.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-6), n


def test_fusion_fit_without_imus_says_so(tmp_path, body):
    sys.path.insert(0, str(Path(__file__).parent))
    from trial_factory import make_trial

    tdir = make_trial(tmp_path, imus=False)
    cfg = make_cfg(*FAST, f"trial.dir={tdir}")
    with pytest.raises(FitError, match="no IMUs.*fit.mode=video"):
        run(cfg, tmp_path / "run", body=body)
    assert not (tmp_path / "run").exists()


def test_cli_refuses_bad_trial_and_leaves_no_run_dir(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "trial.yaml").write_text("format: pblfusion-trial/1\nid: x\n")
    rd = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "pblfusion.fit", f"trial.dir={bad}", f"hydra.run.dir={rd}"],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2
    assert "trial.yaml" in p.stderr and "camera" in p.stderr
    assert not rd.exists()


def test_non_finite_loss_stops_with_term_and_step_and_keeps_checkpoint(tiny_trial, body, tmp_path):
    cfg = make_cfg(*FAST, "fit.steps=30", "fit.checkpoint_every=10", f"trial.dir={tiny_trial}")
    f = Fitter(load_trial(tiny_trial), cfg, tmp_path, body)
    f.warmup()
    for _ in range(10):
        f.one_step()
    f.save()
    good = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["step"]
    f.data.kp3d[:, 5, 0] = float("inf")  # a corrupt detection reaching the loss
    with pytest.raises(FitError, match=r"non-finite loss term 'keypoint'.*step 10"):
        f.one_step()
    with torch.no_grad():
        f.model.marker_offsets[3, 0] = float("nan")  # a corrupt parameter
    with pytest.raises(FitError, match=r"non-finite model state at step 10.*marker_offsets"):
        f.one_step()
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=False)["step"] == good == 10
