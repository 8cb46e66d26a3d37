"""The simulator's realism options (pblfusion/sim/realism.py, sim/realism=hard) do what they say.

Oracles: the model's own forward kinematics (what the truth departs from), finite differences of the true
rotations, gyro integration against the orientation stream, the projection of the clean keypoints. No
fits; short scenes (build_scene) and two 1.5 s trials.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from pblfusion.body.names import COORDINATE_NAMES, KEYPOINT_NAMES, KEYPOINT_SEGMENT, SEGMENT_NAMES
from pblfusion.sim.realism import delayed_points, detection_delay, phone_attitude_error
from pblfusion.sim.signals import expmap
from pblfusion.simulate import build_scene, load_config, simulate_trial
from pblfusion.trial import load_ground_truth, load_trial

SEG = {n: i for i, n in enumerate(SEGMENT_NAMES)}
REALISM_KEYS = ("joint_centre_sd_m", "segment_length_sd", "knee_varus_deg", "knee_tibial_rotation_deg",
                "marker_bias_m", "home_tilt_drift_deg", "phone_attitude_bias_deg", "phone_attitude_drift_deg",
                "sensor_slip_deg", "blur_exposure_s", "rolling_shutter_s")


def _scene(body, seed=3, **real):
    ov = ["duration_s=2", "noise_scale=0"] + [f"sim.realism.{k}={v}" for k, v in real.items()]
    return build_scene(load_config(ov), seed=seed, body=body)


def _angle_deg(Ra, Rb):
    return np.rad2deg(Rotation.from_matrix(np.swapaxes(Ra, -1, -2) @ Rb).magnitude())


def test_presets():
    d = load_config([]).sim
    assert all(float(d.realism[k]) == 0.0 for k in REALISM_KEYS) and d.imu.home_frame == "z_up"
    h = load_config(["sim/realism=hard"]).sim
    assert all(float(h.realism[k]) > 0.0 for k in REALISM_KEYS) and h.imu.home_frame == "tilted"
    # a command-line override still wins over the preset
    assert load_config(["sim/realism=hard", "sim.realism.knee_varus_deg=0"]).sim.realism.knee_varus_deg == 0


def test_joint_centres_and_segment_lengths_are_not_the_models(body):
    sc = _scene(body, joint_centre_sd_m=0.02, segment_length_sd=0.05)
    t = np.linspace(*sc.video_span, 40)
    true, model = sc.kin(t), sc.kin._model(t, False, 8192)
    assert np.allclose(true["R_nb"], model["R_nb"])                       # rotations untouched
    def in_parent(k, child, parent):
        R, p = k["R_nb"][:, SEG[parent]], k["p_seg"]
        return np.einsum("nji,nj->ni", R, p[:, SEG[child]] - p[:, SEG[parent]])
    for child, parent in (("femur_r", "pelvis"), ("tibia_r", "femur_r"), ("talus_r", "tibia_r")):
        moved = in_parent(true, child, parent) - in_parent(model, child, parent)   # the joint centre's shift
        assert np.ptp(moved, axis=0).max() < 1e-9                        # fixed in the parent segment
        assert np.allclose(moved[0], sc.kin.mismatch.shift_b[child]) and 0.003 < np.linalg.norm(moved[0]) < 0.12

    def length(k, a, b):
        return np.linalg.norm(k["p_seg"][:, SEG[a]] - k["p_seg"][:, SEG[b]], axis=-1)
    thigh = length(true, "tibia_r", "femur_r") / length(model, "tibia_r", "femur_r")
    shank = length(true, "talus_r", "tibia_r") / length(model, "talus_r", "tibia_r")
    assert np.ptp(thigh) < 1e-9 and np.ptp(shank) < 1e-9                 # rigid segments
    # thigh and shank change by different factors: the fit's one leg_foot/thigh scale per side plus the
    # overall scale cannot make both right and keep the other side's
    assert abs(thigh[0] - 1) > 1e-3 and abs(shank[0] - 1) > 1e-3 and abs(thigh[0] - shank[0]) > 1e-3
    # keypoints of the shank move with the knee centre
    i = KEYPOINT_NAMES.index(next(n for n in KEYPOINT_NAMES if KEYPOINT_SEGMENT[n] == "tibia_r"))
    assert np.linalg.norm(true["keypoints"][:, i] - model["keypoints"][:, i], axis=-1).mean() > 0.005


def test_knee_couples_varus_and_tibial_rotation_to_flexion(body):
    sc = _scene(body, knee_varus_deg=4.0, knee_tibial_rotation_deg=8.0)
    t = np.linspace(*sc.video_span, 60)
    true, model = sc.kin(t, velocity=True), sc.kin._model(t, True, 8192)
    for s, sign in (("r", 1.0), ("l", -1.0)):
        f, tb = SEG[f"femur_{s}"], SEG[f"tibia_{s}"]
        rel_t = np.swapaxes(true["R_nb"][:, f], -1, -2) @ true["R_nb"][:, tb]
        rel_m = np.swapaxes(model["R_nb"][:, f], -1, -2) @ model["R_nb"][:, tb]
        extra = Rotation.from_matrix(np.swapaxes(rel_m, -1, -2) @ rel_t).as_rotvec()   # in tibia axes
        theta = true["q"][:, COORDINATE_NAMES.index(f"knee_angle_{s}")]
        assert np.ptp(theta) > np.deg2rad(30)
        want = sign * np.deg2rad([4.0, 8.0, 0.0])[None] * theta[:, None]
        assert np.allclose(extra, want, atol=1e-6)
        # the knee centre stays where the model puts it; the segments above are untouched
        assert np.allclose(true["p_seg"][:, tb], model["p_seg"][:, tb])
        assert np.allclose(true["R_nb"][:, f], model["R_nb"][:, f])
    # the angular velocity of the coupled shank is the derivative of its rotation
    h = 1e-4
    Rp, Rm = sc.kin(t + h)["R_nb"], sc.kin(t - h)["R_nb"]
    tb = SEG["tibia_r"]
    dR = np.swapaxes(true["R_nb"][:, tb], -1, -2) @ (Rp[:, tb] - Rm[:, tb]) / (2 * h)
    w_fd = 0.5 * np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], -1)
    assert np.abs(true["w_b"][:, tb] - w_fd).max() < 1e-3 * max(1.0, np.abs(w_fd).max())
    assert np.abs(true["w_b"][:, tb] - model["w_b"][:, tb]).max() > 0.05       # and not the model's


def test_marker_bias_is_the_same_systematic_displacement_for_every_subject(body):
    disp = []
    for seed in (3, 4):
        sc = _scene(body, seed=seed, marker_bias_m=0.015)
        t = np.linspace(*sc.video_span, 10)
        true, model = sc.kin(t), sc.kin._model(t, False, 8192)
        seg = np.array([SEG[KEYPOINT_SEGMENT[n]] for n in KEYPOINT_NAMES])
        d_b = np.einsum("nkji,nkj->nki", true["R_nb"][:, seg], true["keypoints"] - model["keypoints"])
        assert np.ptp(d_b, axis=0).max() < 1e-9                      # fixed in the segment
        disp.append(d_b[0])
    assert np.allclose(disp[0], disp[1])                             # same for every subject
    assert 0.01 < np.sqrt(np.mean(disp[0] ** 2)) < 0.02              # ~ marker_bias_m per axis


def test_sensor_slip_turns_R_sb_and_the_gyro_follows(body):
    sc = _scene(body, sensor_slip_deg=3.0, home_tilt_drift_deg=2.0)
    v0, v1 = sc.video_span
    for imu in sc.imus.values():
        R_nb = np.repeat(np.eye(3)[None], 3, axis=0)
        R_ns, _ = imu.sensor_rotation(np.array([v0, 0.5 * (v0 + v1), v1]), R_nb)
        R_sb_eff = np.swapaxes(R_ns, -1, -2)                          # R_ns = R_nb R_sb(t)^T
        assert _angle_deg(R_sb_eff[1], imu.truth.R_sb) < 1e-9        # ground truth: R_sb at mid-video
        assert _angle_deg(R_sb_eff[0], R_sb_eff[2]) == pytest.approx(np.rad2deg(np.linalg.norm(imu.slip)), abs=1e-6)
        assert np.rad2deg(np.linalg.norm(imu.slip)) > 0.5
        # gyro (noise off) = body rate of the true sensor rotation, slip included
        t = np.linspace(v0, v1, 7)
        R_nb_t = Rotation.from_rotvec(np.c_[0.3 * t, np.sin(t), 0.1 * t ** 2]).as_matrix()
        h = 1e-5

        def R_of(tt):
            return imu.sensor_rotation(tt, Rotation.from_rotvec(np.c_[0.3 * tt, np.sin(tt), 0.1 * tt ** 2]).as_matrix())[0]
        dR = np.swapaxes(R_of(t), -1, -2) @ (R_of(t + h) - R_of(t - h)) / (2 * h)
        w_fd = 0.5 * np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], -1)
        dRb = np.swapaxes(R_nb_t, -1, -2) @ (Rotation.from_rotvec(np.c_[0.3 * (t + h), np.sin(t + h), 0.1 * (t + h) ** 2]).as_matrix()
                                            - Rotation.from_rotvec(np.c_[0.3 * (t - h), np.sin(t - h), 0.1 * (t - h) ** 2]).as_matrix()) / (2 * h)
        w_b = 0.5 * np.stack([dRb[:, 2, 1] - dRb[:, 1, 2], dRb[:, 0, 2] - dRb[:, 2, 0], dRb[:, 1, 0] - dRb[:, 0, 1]], -1)
        assert np.abs(imu.gyro(t, w_b) - w_fd).max() < 1e-6
        # the home frame turns in 3D over the video (not only about gravity)
        Rh = imu.R_nn_prime(np.array([v0, v1]))
        assert _angle_deg(Rh[0], Rh[1]) == pytest.approx(np.rad2deg(np.linalg.norm(imu.home_drift)), abs=1e-6)
        assert np.rad2deg(np.arccos(np.clip((Rh[0] @ [0, 0, 1]) @ (Rh[1] @ [0, 0, 1]), -1, 1))) > 0.1


def test_phone_attitude_bias_and_drift():
    class C:
        phone_attitude_bias_deg = 1.0
        phone_attitude_drift_deg = 2.0
    t = np.array([0.0, 1.5, 3.0])
    R, info = phone_attitude_error(np.repeat(np.eye(3)[None], 3, 0), t, (0.0, 3.0), C, np.random.default_rng(0))
    bias, drift = np.deg2rad(info["attitude_bias_deg"]), np.deg2rad(info["attitude_drift_deg"])
    assert np.allclose(R[1], expmap(bias)) and np.allclose(R[0], expmap(bias - drift / 2))
    assert np.allclose(R[2], expmap(bias + drift / 2)) and np.linalg.norm(drift) > 0


def test_blur_and_rolling_shutter_delays():
    class C:
        blur_exposure_s = 0.0
        rolling_shutter_s = 0.03
    uv = np.stack(np.meshgrid(np.linspace(0, 1080, 5), np.linspace(0, 1920, 7)), -1).reshape(1, -1, 2)
    uv = np.repeat(uv, 4, 0)
    rng = np.random.default_rng(0)
    assert np.allclose(detection_delay(uv, 1920, C, rng), 0.03 * uv[..., 1] / 1920)
    C.blur_exposure_s, C.rolling_shutter_s = 0.02, 0.0
    d = detection_delay(np.repeat(uv, 50, 0), 1920, C, rng)
    assert d.min() >= 0 and d.max() <= 0.02 and abs(d.mean() - 0.01) < 1e-3
    t = np.array([0.0, 0.033, 0.07, 0.1])
    p = np.array([1.0, -2.0, 0.5])[None, None] * t[:, None, None] + np.array([0.1, 0.2, 3.0])
    dl = np.full((4, 1), 0.012)
    assert np.allclose(delayed_points(p, t, dl), np.array([1.0, -2.0, 0.5]) * (t[:, None, None] + 0.012)
                       + np.array([0.1, 0.2, 3.0]))


def test_rolling_shutter_in_a_trial_shifts_keypoints_along_their_image_velocity(tmp_path, body):
    d = simulate_trial(["duration_s=1.5", "noise_scale=0", "sim.realism.rolling_shutter_s=0.03"], tmp_path / "rs",
                       seed=3, body=body)
    v = load_trial(d).video
    clean = np.load(d / "ground_truth" / "keypoints_3d_clean.npz")
    uv0, t = clean["keypoints_2d"], clean["time"]
    vel = np.gradient(uv0, t, axis=0)
    want = uv0 + vel * (0.03 * np.clip(uv0[..., 1] / 1920, 0, 1))[..., None]
    got = v.keypoints_2d.astype(float)
    ok = np.isfinite(got).all(-1)
    assert np.abs(got - uv0)[ok].max() > 2.0                          # it moves them (px)
    assert np.percentile(np.linalg.norm(got - want, axis=-1)[ok], 95) < 0.5


def test_hard_trial_is_self_consistent_and_setups(tmp_path, body):
    """A noise-free trial with the hard preset (home drift off): the gyro integrates to the orientation
    stream through the coupled knee and the slip; a left-leg single-IMU setup writes exactly that IMU."""
    d = simulate_trial(["sim/realism=hard", "duration_s=1.5", "noise_scale=0", "sim.realism.home_tilt_drift_deg=0",
                        "sim.imu.side=l", "sim.imu.kinds=[shank]"], tmp_path / "hard", seed=3, body=body)
    tr = load_trial(d)
    assert [(i.name, i.segment) for i in tr.imus] == [("shank_l", "tibia_l")]
    cal = load_ground_truth(d).calibration
    assert [i["name"] for i in cal["imus"]] == ["shank_l"] and cal["imus"][0]["slip_deg"] > 0.5
    assert set(cal["body"]["joint_shifts_m"]) >= {"femur_l", "tibia_l", "talus_l"}
    imu = tr.imus[0]
    to, qo, tg, wg = imu.orientation.time, imu.orientation.values, imu.gyro.time, imu.gyro.values
    t0 = to[2]
    sel = (tg >= t0) & (tg <= t0 + 1.2)
    ts = np.r_[t0, tg[sel]]
    ws = np.c_[[np.interp(ts, tg, wg[:, j]) for j in range(3)]].T
    R = [Rotation.from_quat(qo[2], scalar_first=True).as_matrix()]
    for k in range(len(ts) - 1):
        R.append(R[-1] @ expmap(0.5 * (ws[k] + ws[k + 1]) * (ts[k + 1] - ts[k])))
    m = (to >= t0) & (to <= ts[-1])
    err = (Slerp(ts, Rotation.from_matrix(np.array(R)))(to[m]).inv()
           * Rotation.from_quat(qo[m], scalar_first=True)).magnitude()
    assert np.rad2deg(err).max() < 0.5
