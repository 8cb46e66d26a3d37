"""One calibration per session (pblfusion/session.py): the simulator's sessions, which trials are tied,
shared parameters are one tensor, a tiny joint fit writes every trial's outputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from pblfusion.config import SessionFit
from pblfusion.rotations import rotvec_to_matrix
from pblfusion.session import JointFitter, group_trials, run_trials, sensor_sets, solve_shared_rotation
from pblfusion.trial import load_ground_truth, load_trial

from test_fit import make_cfg

FAST = ["fit.steps=30", "fit.samples_per_stream=64", "fit.warmup_steps=10", "fit.progress=false",
        "fit.checkpoint_every=30", "fit.threads=1", "optim.calib_start=0.5"]


@pytest.fixture(scope="module")
def session(tmp_path_factory, body):
    """Two 1.5 s walks of one session (same strapped sensors) and one lone walk (no session)."""
    from pblfusion.simulate import load_config, simulate_trial

    out = tmp_path_factory.mktemp("session")
    cfg = load_config(["duration_s=1.5", "trials_per_subject=2", "session=true", "seed=7"])
    a = simulate_trial(cfg, out / "a", index=0, body=body)
    b = simulate_trial(cfg, out / "b", index=1, body=body)
    c = simulate_trial(["duration_s=1.5"], out / "c", seed=8, body=body)
    return a, b, c


def _edit(src: Path, dst: Path, edit) -> Path:
    shutil.copytree(src, dst)
    m = yaml.safe_load((dst / "trial.yaml").read_text())
    m["id"] = dst.name
    edit(m)
    (dst / "trial.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    return dst


def test_simulated_session_shares_body_and_straps_not_walks(session):
    a, b, c = (load_trial(p) for p in session)
    assert a.session == b.session and a.subject == b.subject and c.session is None
    assert [i.sensor_set for i in a.imus] == [i.sensor_set for i in b.imus] == ["thigh_r_set", "shank_r_set"]
    ga, gb = (load_ground_truth(t.dir).calibration for t in (a, b))
    for ia, ib in zip(ga["imus"], gb["imus"]):
        assert ia["R_sb_wxyz"] == ib["R_sb_wxyz"]
        assert ia["R_nn_prime_wxyz"] != ib["R_nn_prime_wxyz"]        # heading drift per trial
    assert ga["body"]["scale"] == gb["body"]["scale"]
    assert ga["clocks"] != gb["clocks"]                                 # clock offset per trial
    assert not np.allclose(a.video.keypoints_3d[:10], b.video.keypoints_3d[:10])


def test_only_a_subjects_session_is_grouped(session, tmp_path):
    a, b, c = session
    other = _edit(b, tmp_path / "other_session", lambda m: m.update(session="another"))
    trials = [load_trial(p) for p in (a, c, b, other)]
    assert group_trials(trials) == [[0, 2], [1], [3]]
    resets = _edit(b, tmp_path / "restrapped", lambda m: m["imus"][0].update(sensor_set="thigh_new"))
    sets = sensor_sets([load_trial(a), load_trial(resets)])
    assert sets["shank_r_set"] == [(0, 1), (1, 1)]
    assert sets["thigh_r_set"] == [(0, 0)] and sets["thigh_new"] == [(1, 0)]


def test_shared_parameters_are_one_tensor_and_other_sets_are_not_tied(session, tmp_path, body):
    a, b, _ = session
    resets = _edit(b, tmp_path / "restrapped", lambda m: m["imus"][0].update(sensor_set="thigh_new"))
    cfg = make_cfg(*FAST)
    jf = JointFitter([load_trial(a), load_trial(resets)], cfg, [tmp_path / "ra", tmp_path / "rb"], body)
    m0, m1 = (f.model for f in jf.fitters)
    assert m0.log_scale is m1.log_scale and m0.marker_offsets is m1.marker_offsets
    ids = [id(p) for g in jf.optim.param_groups for p in g["params"]]
    assert len(ids) == len(set(ids))                                    # each shared tensor once
    with torch.no_grad():
        jf.shared.rsb.copy_(torch.randn_like(jf.shared.rsb))
        m1.calib.rsb.copy_(torch.randn_like(m1.calib.rsb))
    R0, R1 = m0.calib.R_sb(), m1.calib.R_sb()
    assert torch.allclose(R0[1], R1[1])                                 # shank: one sensor set
    assert not torch.allclose(R0[0], R1[0])                             # thigh re-strapped: its own
    assert torch.allclose(R1[0], m1.calib.R_sb0[0] @ rotvec_to_matrix(m1.calib.rsb[0]))  # the trial's own


def test_shared_rotation_from_two_trials_with_own_headings():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    R_sb = Rotation.random(random_state=1).as_matrix()
    pairs, inits = [], []
    for k, psi in enumerate((0.4, -1.1)):
        R_nb = Rotation.random(50, random_state=10 + k).as_matrix()
        c, s = np.cos(psi), np.sin(psi)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        R_nps = Rz.T @ R_nb @ R_sb.T                                  # R_nb = Rz R_n's R_sb
        pairs.append((R_nb, R_nps))
        inits.append(Rotation.from_rotvec(0.05 * rng.standard_normal(3)).as_matrix() @ R_sb)
    R, psis, rms = solve_shared_rotation(pairs, inits)
    assert np.allclose(R, R_sb, atol=1e-6) and np.allclose(psis, (0.4, -1.1), atol=1e-6) and rms < 1e-3


def test_joint_fit_of_a_tiny_session_writes_each_trials_outputs(session, tmp_path, body):
    a, b, _ = session
    cfg = make_cfg(*FAST, f"trial.dirs=[{a},{b}]")
    assert cfg.fit.session is SessionFit.joint
    results = run_trials(cfg, cfg.trial.dirs, tmp_path / "run", body=body, progress=False)
    cal = {}
    for t, r in zip((a, b), results):
        rd = tmp_path / "run" / load_trial(t).id
        assert r.run_dir == rd and r.steps == 30
        for f in ("kinematics.csv", "calibration.yaml", "metrics.json", "calibration_errors.json", "summary.json",
                  "report.txt", "checkpoint.pt"):
            assert (rd / f).is_file(), f
        assert json.loads((rd / "summary.json").read_text())["status"] == "ok"
        cal[t] = yaml.safe_load((rd / "calibration.yaml").read_text())
        assert "joint fit of session" in (rd / "report.txt").read_text()
    ca, cb = cal[a], cal[b]
    assert ca["body"]["scale"] == cb["body"]["scale"]
    for ia, ib in zip(ca["imus"], cb["imus"]):
        assert np.allclose(ia["R_sb_wxyz"], ib["R_sb_wxyz"], atol=1e-6)
        assert ia["R_nn_prime_wxyz"] != ib["R_nn_prime_wxyz"]
    assert ca["clocks"] != cb["clocks"]


def test_interrupted_joint_fit_resumes_to_the_uninterrupted_result(session, tmp_path, body):
    a, b, _ = session
    cfg = make_cfg(*FAST, f"trial.dirs=[{a},{b}]", "fit.checkpoint_every=1000")
    trials = [load_trial(a), load_trial(b)]

    def coords(jf):
        with torch.no_grad():
            return [f.model.coordinates(f.data.t_video).numpy() for f in jf.fitters]

    whole = JointFitter(trials, cfg, [tmp_path / "w" / "a", tmp_path / "w" / "b"], body)
    whole.run()
    cut_dirs = [tmp_path / "c" / "a", tmp_path / "c" / "b"]
    for d in cut_dirs:
        d.mkdir(parents=True)
    cut = JointFitter(trials, cfg, cut_dirs, body)
    for f in cut.fitters:
        f.warmup()
    stop = cut.steps - 7                      # after the sensors joined (calibration start at half)
    while cut.step < stop:
        cut.one_step()
    cut.save()                                # as a kill after the last checkpoint leaves it
    again = JointFitter(trials, cfg, cut_dirs, body)
    again.run(resume=True)
    assert again.step == whole.step and again.calib_initialised
    for x, y in zip(coords(whole), coords(again)):
        assert np.abs(x - y).max() <= 1e-6
    assert torch.equal(again.fitters[0].model.log_scale, again.fitters[1].model.log_scale)
