"""Tests of the simulator (pblfusion/sim, pblfusion/simulate.py): every stream derives from one motion.

Oracles: finite differences for every analytic derivative, an independent pinhole projection, the body
model's own forward kinematics, gyro integration against the orientation stream, the trial loader.
Trials are 2.5 s long so the whole file runs in well under a minute.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy.spatial.transform import Rotation, Slerp

from pblfusion.body import BodyModel
from pblfusion.body.names import COORDINATE_NAMES, KEYPOINT_NAMES, SEGMENT_NAMES, TRANSLATION_COORDINATES
from pblfusion.sim import gait as G
from pblfusion.sim.camera import HandheldCamera, Intrinsics, WalkerTrack, project
from pblfusion.sim.config import SimulateConfig
from pblfusion.sim.detector import confidence_from_std, swap_index
from pblfusion.sim.mot import MotMotion, read_mot, write_mot
from pblfusion.sim.signals import Multisine, chain_rotation, expmap, right_jacobian, vee
from pblfusion.simulate import build_scene, load_config, simulate_trial
from pblfusion.trial import Camera, load_ground_truth, load_trial

DUR = ["duration_s=2.5"]
CLEAN = DUR + ["noise_scale=0"]


def _R(q_wxyz: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q_wxyz, scalar_first=True).as_matrix()


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return BodyModel.load()


@pytest.fixture(scope="module")
def clean_trial(tmp_path_factory, body):
    cfg = load_config(CLEAN)
    d = simulate_trial(cfg, tmp_path_factory.mktemp("sim") / "clean", seed=3, body=body)
    return d, build_scene(cfg, seed=3, body=body)


@pytest.fixture(scope="module")
def noisy_trial(tmp_path_factory, body):
    return simulate_trial(load_config(DUR + ["sim/population=stroke"]),
                          tmp_path_factory.mktemp("sim") / "noisy", seed=5, body=body)


# ----------------------------------------------------------------------------------- building blocks

def test_multisine_derivatives_and_integral():
    rng = np.random.default_rng(0)
    m = Multisine.random(rng, [0.5, 2.0], (0.5, 8.0), 10)
    t = np.linspace(0, 3, 301)
    h = 1e-5
    np.testing.assert_allclose(m.d1(t), (m.value(t + h) - m.value(t - h)) / (2 * h), atol=1e-5)
    np.testing.assert_allclose(m.d2(t), (m.d1(t + h) - m.d1(t - h)) / (2 * h), atol=1e-4)
    np.testing.assert_allclose((m.integral(t + h) - m.integral(t - h)) / (2 * h), m.value(t), atol=1e-6)
    tl = np.linspace(0, 200, 200001)
    np.testing.assert_allclose(m.value(tl).std(axis=0), [0.5, 2.0], rtol=0.1)


def test_chain_rotation_and_right_jacobian_match_finite_differences():
    rng = np.random.default_rng(1)
    ms = [Multisine.random(rng, 0.7, (0.2, 3.0), 5) for _ in range(3)]
    t = np.linspace(0, 2, 50)
    h = 1e-6

    def R_of(t):
        return chain_rotation([2, np.eye(3)[[1, 2, 0]], 0, 1],
                              [ms[0].value(t)[:, 0], None, ms[1].value(t)[:, 0], ms[2].value(t)[:, 0]],
                              [ms[0].d1(t)[:, 0], None, ms[1].d1(t)[:, 0], ms[2].d1(t)[:, 0]])

    R, w = R_of(t)
    dR = (R_of(t + h)[0] - R_of(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(vee(np.swapaxes(R, -1, -2) @ dR), w, atol=1e-7)
    th = rng.normal(size=(20, 3))
    dth = rng.normal(size=(20, 3))
    dR = (expmap(th + h * dth) - expmap(th - h * dth)) / (2 * h)
    np.testing.assert_allclose(vee(np.swapaxes(expmap(th), -1, -2) @ dR),
                               np.einsum("nij,nj->ni", right_jacobian(th), dth), atol=1e-7)
    # the small-angle branch
    th = 1e-7 * rng.normal(size=(5, 3))
    dR = (expmap(th + h * dth[:5]) - expmap(th - h * dth[:5])) / (2 * h)
    np.testing.assert_allclose(vee(np.swapaxes(expmap(th), -1, -2) @ dR), dth[:5], atol=1e-6)


def test_gait_qdot_is_the_exact_derivative():
    pop = load_config(["sim/population=stroke"]).sim.population
    gp = G.draw_gait_params(pop, np.random.default_rng(2), "r")
    m = G.GaitMotion(gp, np.random.default_rng(3))
    t = np.linspace(0, 5, 400)
    h = 1e-6
    q, qd = m.evaluate(t)
    fd = (m.q(t + h) - m.q(t - h)) / (2 * h)
    np.testing.assert_allclose(qd, fd, atol=2e-6)


def test_populations_differ_as_intended():
    def ranges(name, seed):
        pop = load_config([f"sim/population={name}"]).sim.population
        gp = G.draw_gait_params(pop, np.random.default_rng(seed), "r",
                                subject_rng=np.random.default_rng(seed + 1))
        m = G.GaitMotion(gp, np.random.default_rng(seed + 2))
        q = np.rad2deg(m.q(np.linspace(0, 10, 2000)))
        col = {n: q[:, i] for i, n in enumerate(COORDINATE_NAMES)}
        return gp, col

    for seed in range(4):
        gp_t, typ = ranges("typical", seed)
        gp_s, stroke = ranges("stroke", seed)
        gp_p, pros = ranges("prosthesis", seed)
        knee = lambda c, s: np.ptp(c[f"knee_angle_{s}"])  # noqa: E731
        assert 50 < knee(typ, "r") < 80 and 50 < knee(typ, "l") < 80
        assert knee(pros, "r") < 15, "prosthetic knee must be nearly locked"
        assert pros["knee_angle_r"].min() > 0 and pros["knee_angle_r"].max() < 15
        assert knee(pros, "l") > 50
        assert knee(stroke, "r") < 0.8 * knee(stroke, "l"), "paretic knee flexes less"
        assert np.ptp(stroke["hip_flexion_r"]) < np.ptp(stroke["hip_flexion_l"])
        # circumduction: the impaired hip abducts more in swing
        assert stroke["hip_adduction_r"].min() < typ["hip_adduction_r"].min() - 2
        assert pros["hip_adduction_r"].min() < typ["hip_adduction_r"].min() - 2
        # longer stance on the sound side, slower cadence
        assert gp_s.left.stance_fraction > gp_s.right.stance_fraction + 0.02
        assert gp_p.left.stance_fraction > gp_p.right.stance_fraction + 0.02
        assert gp_s.cadence_steps_per_min < gp_t.cadence_steps_per_min + 10
    # vaulting: the sound ankle plantarflexes at the impaired leg's mid-swing
    assert load_config(["sim/population=prosthesis"]).sim.population.sound.vault_deg > 5
    imp = G.LegParams(stance_fraction=0.58)
    a = G.build_cycle_curves(G.GaitParams(right=imp, left=G.LegParams(vault_deg=12.0)))
    b = G.build_cycle_curves(G.GaitParams(right=imp, left=G.LegParams()))
    i_ms = int(0.5 * (0.58 + 1.0) * G.N_GRID)
    assert (a - b)[G.IDX["ankle_angle_l"], i_ms] == pytest.approx(-12.0, abs=0.5)
    assert np.abs(a - b)[G.IDX["ankle_angle_r"]].max() == 0


def test_model_conventions_used_by_the_gait_curves(body):
    """Signs the curves rely on, checked on the bundled model: knee flexion moves the ankle back, hip
    flexion the knee forward, mtp extension (MTP_EXTENSION_SIGN) lifts the toes, ankle dorsiflexion too."""
    q0 = body.neutral_pose(torch.float64)[None]
    k0 = body(q0).keypoints[0]

    def moved(coord, value, kp):
        q = q0.clone()
        q[0, COORDINATE_NAMES.index(coord)] = value
        return (body(q).keypoints[0] - k0)[KEYPOINT_NAMES.index(kp)].numpy()

    assert moved("knee_angle_r", 0.5, "rank")[0] < -0.1
    assert moved("hip_flexion_r", 0.5, "rkne")[0] > 0.1
    assert moved("mtp_angle_r", np.deg2rad(20) * G.MTP_EXTENSION_SIGN, "rtoe")[2] > 0.003
    assert moved("mtp_angle_l", np.deg2rad(20) * G.MTP_EXTENSION_SIGN, "ltoe")[2] > 0.003
    assert moved("ankle_angle_r", 0.3, "rtoe")[2] > 0.03
    assert moved("hip_adduction_r", 0.3, "rkne")[1] > 0.05      # right knee toward the left (+y)
    assert moved("pelvis_tx", 1.0, "head")[0] == pytest.approx(1.0)
    assert moved("pelvis_tz", 1.0, "head")[1] == pytest.approx(-1.0)


def test_camera_gyro_is_the_derivative_of_its_rotation():
    cfg = load_config([]).sim.camera
    for mode in ("follow", "pan"):
        cfg.mode = mode
        t = np.linspace(-1, 12, 200)
        xy = np.c_[1.2 * t, 0.1 * np.sin(t)]
        cam = HandheldCamera(cfg, WalkerTrack(t, xy, 2.0), np.random.default_rng(4))
        tt = np.linspace(0, 10, 777)
        R, w, p = cam.evaluate(tt)
        h = 1e-6
        dR = (cam.evaluate(tt + h)[0] - cam.evaluate(tt - h)[0]) / (2 * h)
        np.testing.assert_allclose(vee(np.swapaxes(R, -1, -2) @ dR), w, atol=1e-6)
        np.testing.assert_allclose(np.einsum("nij,njk->nik", np.swapaxes(R, -1, -2), R), np.broadcast_to(
            np.eye(3), R.shape), atol=1e-12)
        # keeps the walker in view: the optical axis points at the walker within a few degrees
        d = np.c_[cam.track(tt), np.full(len(tt), cfg.aim_height_m)] - p
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        assert np.rad2deg(np.arccos(np.clip((R[:, :, 2] * d).sum(1), -1, 1))).max() < 12
        assert np.abs(p[:, 2] - 1.5).max() < 0.3


def test_projection_matches_independent_models():
    rng = np.random.default_rng(5)
    p = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(2, 6, 200)]
    intr = Intrinsics(1080, 1920, 1400.0, 1410.0, 539.5, 959.5)
    uv = project(p, intr)
    np.testing.assert_allclose(uv[:, 0], 1400.0 * p[:, 0] / p[:, 2] + 539.5, atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], 1410.0 * p[:, 1] / p[:, 2] + 959.5, atol=1e-9)
    dist = (0.08, -0.03, 0.001, -0.002, 0.01)
    intr_d = Intrinsics(1080, 1920, 1400.0, 1410.0, 539.5, 959.5, dist)
    cam = Camera(1080, 1920, 1400.0, 1410.0, 539.5, 959.5, np.array(dist))   # the loader's own model
    np.testing.assert_allclose(project(p, intr_d), cam.project(p), atol=1e-8)


def test_detector_helpers():
    perm = swap_index()
    assert sorted(perm) == list(range(87)) and np.all(perm[perm] == np.arange(87))
    i, j = KEYPOINT_NAMES.index("lkne"), KEYPOINT_NAMES.index("rkne")
    assert perm[i] == j and perm[KEYPOINT_NAMES.index("head")] == KEYPOINT_NAMES.index("head")
    assert perm[KEYPOINT_NAMES.index("lhip")] == KEYPOINT_NAMES.index("lhip")  # pelvis keypoints stay
    assert confidence_from_std(np.array([30.0]))[0] == pytest.approx(0.5)
    assert confidence_from_std(np.array([10.0]))[0] > 0.85 > confidence_from_std(np.array([20.0]))[0]


def test_mot_reader(tmp_path):
    t = np.linspace(0, 1, 11)
    q = np.zeros((11, 40))
    q[:, COORDINATE_NAMES.index("knee_angle_r")] = np.sin(t)
    q[:, COORDINATE_NAMES.index("pelvis_ty")] = 0.9
    write_mot(tmp_path / "a.mot", t, q, in_degrees=False)
    m = MotMotion(tmp_path / "a.mot")
    qq, qd = m.evaluate(np.array([0.25, 0.5]))
    np.testing.assert_allclose(qq[:, COORDINATE_NAMES.index("knee_angle_r")], np.sin([0.25, 0.5]), atol=1e-5)
    np.testing.assert_allclose(qd[:, COORDINATE_NAMES.index("knee_angle_r")], np.cos([0.25, 0.5]), atol=1e-3)
    np.testing.assert_allclose(qq[:, COORDINATE_NAMES.index("pelvis_ty")], 0.9)
    # degrees, a subset of columns and an unknown one
    txt = ("walk\nversion=1\ninDegrees=yes\nendheader\ntime\tknee_angle_l\tpelvis_tx\tfoo\n"
           + "".join(f"{ti}\t{30 * ti}\t{ti}\t7\n" for ti in t))
    (tmp_path / "b.mot").write_text(txt)
    with pytest.warns(UserWarning, match="foo"):
        m = MotMotion(tmp_path / "b.mot")
    qq, _ = m.evaluate(np.array([0.5]))
    assert qq[0, COORDINATE_NAMES.index("knee_angle_l")] == pytest.approx(np.deg2rad(15))
    assert qq[0, COORDINATE_NAMES.index("pelvis_tx")] == pytest.approx(0.5)       # metres, not converted
    assert len(m.missing) == 38
    (tmp_path / "c.mot").write_text("no header\ntime\tx\n0\t1\n")
    with pytest.raises(ValueError, match="endheader"):
        read_mot(tmp_path / "c.mot")
    with pytest.raises(ValueError, match="outside"):
        m.evaluate(np.array([2.0]))


def test_config_schema_defaults_match_the_yaml():
    composed = OmegaConf.to_container(load_config([]), resolve=True)
    schema = OmegaConf.to_container(OmegaConf.structured(SimulateConfig), resolve=False)
    composed.pop("out")
    schema.pop("out")
    assert composed == schema, "conf/simulate.yaml and pblfusion/sim/config.py defaults disagree"
    with pytest.raises(Exception):
        load_config(["sim.imu.sidee=l"])


# --------------------------------------------------------------------------------------- whole trials

def test_written_trial_loads_cleanly(noisy_trial):
    tr = load_trial(noisy_trial)
    assert tr.warnings == []
    gt = load_ground_truth(noisy_trial)
    assert [i.name for i in tr.imus] == ["thigh_r", "shank_r"]
    assert [i.segment for i in tr.imus] == ["femur_r", "tibia_r"]
    assert tr.time_offsets["imu"].bound_s == 0.5 and tr.time_offsets["imu"].initial_s == 0.0
    assert tr.population == "stroke"
    assert not np.allclose(tr.phone.q_dc_wxyz, [1, 0, 0, 0])
    v = tr.video
    assert v.keypoints_3d.dtype == np.float32 and v.names == KEYPOINT_NAMES
    missing = v.confidence == 0
    assert np.isnan(v.keypoints_3d[missing]).all() and np.isfinite(v.keypoints_3d[~missing]).all()
    assert 0.3 < np.median(v.confidence[~missing]) < 0.95
    assert 0.1 < abs(np.median(v.keypoints_3d[..., 2][~missing])) < 10
    cal = gt.calibration
    assert abs(cal["clocks"]["imu"]["offset_s"]) <= 0.3
    assert set(gt.angles.columns) == set(COORDINATE_NAMES)
    assert set(tr.reference.columns) >= {"hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l"}
    for imu in tr.imus:
        assert 540 < imu.gyro.rate_hz < 585 and 50 < imu.orientation.rate_hz < 60
        assert np.max(np.diff(imu.gyro.time)) > 3 / 562.5      # packet loss
    # noisy detections differ from the truth by centimetres, more along depth
    clean = np.load(noisy_trial / "ground_truth" / "keypoints_3d_clean.npz")
    e = (v.keypoints_3d - clean["keypoints_3d"])[~missing]
    mc = lambda x: x - np.nanmean(x, axis=1, keepdims=True)  # noqa: E731
    rms = np.sqrt(np.nanmean(e ** 2, axis=0))
    assert 0.005 < rms[0] < 0.05 and rms[2] > 1.5 * rms[0]
    det = np.where(missing[..., None], np.nan, v.keypoints_3d)
    em = np.linalg.norm(mc(det) - mc(clean["keypoints_3d"]), axis=-1)
    assert 0.007 < np.nanmean(em) < 0.08


def test_clean_keypoints_project_onto_clean_2d(clean_trial):
    d, _ = clean_trial
    c = np.load(d / "ground_truth" / "keypoints_3d_clean.npz")
    tr = load_trial(d)
    cam = tr.camera
    p = c["keypoints_3d"]
    u = cam.fx * p[..., 0] / p[..., 2] + cam.cx
    v = cam.fy * p[..., 1] / p[..., 2] + cam.cy
    assert np.max(np.abs(c["keypoints_2d"] - np.stack([u, v], -1))) < 1e-6
    # in the picture, a person-sized figure
    assert (u > 0).all() and (u < cam.width).all() and (v > 0).all() and (v < cam.height).all()
    h = np.median(v.max(1) - v.min(1))
    assert 400 < h < 1500
    # noise-free detections are the truth
    np.testing.assert_allclose(tr.video.keypoints_3d, p, atol=1e-5)


def test_ground_truth_angles_drive_the_body_to_the_clean_keypoints(clean_trial, body):
    d, _ = clean_trial
    gt = load_ground_truth(d)
    c = np.load(d / "ground_truth" / "keypoints_3d_clean.npz")
    q = gt.angles.values[:, [gt.angles.columns.index(n) for n in COORDINATE_NAMES]].copy()
    rot = [i for i, n in enumerate(COORDINATE_NAMES) if n not in TRANSLATION_COORDINATES]
    q[:, rot] = np.deg2rad(q[:, rot])
    body_cal = gt.calibration["body"]
    k = body(torch.tensor(q), scale=torch.tensor(body_cal["scale"], dtype=torch.float64),
             marker_offsets=torch.tensor(body_cal["marker_offsets_m"], dtype=torch.float64))
    p_n = k.keypoints.numpy()
    R_nc = _R(gt.camera_orientation.values)
    pos = np.loadtxt(d / "ground_truth" / "camera_position.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(pos[:, 0], gt.angles.time)
    p_c = np.einsum("fji,fkj->fki", R_nc, p_n - pos[:, None, 1:])
    assert np.max(np.abs(p_c - c["keypoints_3d"])) < 1e-6


def test_imu_gyro_integrates_to_its_orientation_stream(clean_trial):
    d, _ = clean_trial
    tr = load_trial(d)
    for imu in tr.imus:
        to, qo = imu.orientation.time, imu.orientation.values
        tg, wg = imu.gyro.time, imu.gyro.values
        t0 = to[2]
        sel = (tg >= t0) & (tg <= t0 + 2.0)
        ts = np.r_[t0, tg[sel]]
        ws = np.c_[[np.interp(ts, tg, wg[:, j]) for j in range(3)]].T
        R = [_R(qo[2])]
        for k in range(len(ts) - 1):
            R.append(R[-1] @ expmap(0.5 * (ws[k] + ws[k + 1]) * (ts[k + 1] - ts[k])))
        slerp = Slerp(ts, Rotation.from_matrix(np.array(R)))
        m = (to >= t0) & (to <= ts[-1])
        err = (slerp(to[m]).inv() * Rotation.from_quat(qo[m], scalar_first=True)).magnitude()
        assert np.rad2deg(err).max() < 0.5, imu.name
        assert np.rad2deg(err[-1]) < 0.5


def test_imu_streams_follow_the_body_on_their_clock(clean_trial):
    """gyro(tau) = R_sb w_b(tau + delta) and orientation = R_n'n R_nb R_sb^T (noise off); the accelerometer
    averages to gravity in {n'}."""
    d, sc = clean_trial
    tr = load_trial(d)
    cal = load_ground_truth(d).calibration
    delta = cal["clocks"]["imu"]["offset_s"]
    assert delta == sc.clock_offset_s
    for imu, c in zip(tr.imus, cal["imus"]):
        seg = SEGMENT_NAMES.index(c["segment"])
        R_sb = _R(np.array(c["R_sb_wxyz"]))
        k = sc.kin(imu.gyro.time + delta, velocity=True)
        np.testing.assert_allclose(imu.gyro.values, k["w_b"][:, seg] @ R_sb.T, atol=1e-9)
        k_wrong = sc.kin(imu.gyro.time - delta, velocity=True)
        assert np.abs(imu.gyro.values - k_wrong["w_b"][:, seg] @ R_sb.T).mean() > 0.05
        # eq. 4 at the three knots' heading: R_nn' R_n's R_sb = R_nb
        ko = sc.kin(imu.orientation.time + delta)
        psi = np.deg2rad(c["heading_deg"][0])
        R_nn = Rotation.from_euler("z", psi).as_matrix()
        lhs = R_nn @ _R(imu.orientation.values) @ R_sb
        ang = Rotation.from_matrix(np.swapaxes(lhs, -1, -2) @ ko["R_nb"][:, seg]).magnitude()
        assert np.rad2deg(ang).max() < 1e-6
        assert np.allclose(_R(np.array(c["R_nn_prime_wxyz"][0])), R_nn)
        # specific force rotated into {n'}: mean ~ +g vertical (no net acceleration over a walk)
        ori = Slerp(imu.orientation.time, Rotation.from_quat(imu.orientation.values, scalar_first=True))
        inside = (imu.accel.time > imu.orientation.time[0]) & (imu.accel.time < imu.orientation.time[-1])
        f_n = ori(imu.accel.time[inside]).apply(imu.accel.values[inside])
        mean = f_n.mean(axis=0)
        assert abs(mean[2] - 9.81) < 0.6 and np.hypot(mean[0], mean[1]) < 1.0


def test_phone_gyro_is_the_derivative_of_the_true_camera_rotation(clean_trial):
    d, sc = clean_trial
    tr = load_trial(d)
    t, w_d = tr.phone.gyro.time, tr.phone.gyro.values
    R_dc = tr.phone.R_dc
    w_c = w_d @ R_dc                                     # w_c = R_dc^T w_d, row-wise
    h = 1e-6
    R = sc.camera.evaluate(t)[0]
    dR = (sc.camera.evaluate(t + h)[0] - sc.camera.evaluate(t - h)[0]) / (2 * h)
    assert np.max(np.abs(vee(np.swapaxes(R, -1, -2) @ dR) - w_c)) < 1e-3
    # attitude R_nd R_dc = R_nc, and the written camera orientation is the same R_nc at frame times
    np.testing.assert_allclose(_R(tr.phone.attitude.values) @ R_dc, R, atol=1e-9)
    gt = load_ground_truth(d)
    np.testing.assert_allclose(_R(gt.camera_orientation.values), sc.camera.evaluate(gt.angles.time)[0],
                               atol=1e-9)
    assert np.quantile(np.linalg.norm(w_c, axis=1), 0.5) > 0.02          # a hand-held phone moves


def test_mot_file_drives_the_simulator(tmp_path, body):
    gp = G.GaitParams(speed_m_s=1.2, pelvis_height_m=0.92)
    m = G.GaitMotion(gp, np.random.default_rng(7))
    t = np.arange(0.0, 3.0, 0.01)
    write_mot(tmp_path / "walk.mot", t, m.q(t))
    d = simulate_trial(load_config(["noise_scale=0", f"motion.mot_file={tmp_path / 'walk.mot'}"]),
                       tmp_path / "from_mot", seed=1, body=body)
    tr = load_trial(d)
    gt = load_ground_truth(d)
    assert tr.video.t0 >= 0.0 and tr.video.t1 <= 3.0
    q_true = m.q(gt.angles.time)
    q_gt = gt.angles.values[:, [gt.angles.columns.index(n) for n in COORDINATE_NAMES]]
    rot = [i for i, n in enumerate(COORDINATE_NAMES) if n not in TRANSLATION_COORDINATES]
    q_true[:, rot] = np.rad2deg(q_true[:, rot])
    assert np.max(np.abs(q_gt - q_true)) < 0.05           # spline through 100 Hz samples
    assert gt.calibration["motion"]["missing_coordinates"] == []


def test_seeded_and_reproducible(tmp_path, body):
    cfg = load_config(["duration_s=1.0", "sim.imu.accel=false", "sim.reference.enabled=false"])
    a = simulate_trial(cfg, tmp_path / "a", seed=11, body=body)
    b = simulate_trial(cfg, tmp_path / "b", seed=11, body=body)
    c = simulate_trial(cfg, tmp_path / "c", seed=12, body=body)
    ka, kb, kc = (np.load(x / "video_keypoints.npz")["keypoints_3d"] for x in (a, b, c))
    np.testing.assert_array_equal(ka, kb)
    assert ka.shape != kc.shape or not np.allclose(ka, kc, equal_nan=True)
