"""Body model and kinematics kernel against oracles: MuJoCo, pytorch-kinematics, finite differences."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from pblfusion.body import BodyModel
from pblfusion.body.build_mjcf import MJCF_PATH, build_xml
from pblfusion.body.names import COORDINATE_NAMES, KEYPOINT_NAMES, SEGMENT_NAMES

C = {n: i for i, n in enumerate(COORDINATE_NAMES)}
KP = {n: i for i, n in enumerate(KEYPOINT_NAMES)}


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return BodyModel.load()


@pytest.fixture(scope="module")
def mj():
    m = mujoco.MjModel.from_xml_path(str(MJCF_PATH))
    return m, mujoco.MjData(m)


def random_poses(body, n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    r = body.coordinate_ranges.to(dtype)
    return r[:, 0] + (r[:, 1] - r[:, 0]) * torch.rand(n, 40, generator=g, dtype=dtype)


def mj_state(m, d, q, qdot=None):
    d.qpos[:] = q
    d.qvel[:] = 0 if qdot is None else qdot
    mujoco.mj_forward(m, d)
    sid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, k) for k in KEYPOINT_NAMES]
    bid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, s) for s in SEGMENT_NAMES]
    w = np.zeros((len(bid), 3))
    res = np.zeros(6)
    for i, b in enumerate(bid):
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, res, 1)  # local (body) frame
        w[i] = res[:3]
    return d.site_xpos[sid].copy(), d.xmat[bid].reshape(-1, 3, 3).copy(), d.xpos[bid].copy(), w


def test_names_and_shapes(body):
    assert body.coordinate_names == COORDINATE_NAMES and len(body.coordinate_names) == 40
    assert len(body.segment_names) == 21 and len(body.keypoint_names) == 87
    assert body.mjcf_path.exists()
    m = mujoco.MjModel.from_xml_path(str(body.mjcf_path))
    assert tuple(m.joint(i).name for i in range(m.njnt)) == COORDINATE_NAMES  # q order == qpos order
    assert m.nsite == 87 and all(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, s) >= 0 for s in SEGMENT_NAMES)


def test_bundled_xml_matches_generator():
    assert MJCF_PATH.read_text() == build_xml(), "run python -m pblfusion.body.build_mjcf"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_mujoco_kinematics(body, mj, seed):
    m, d = mj
    q = random_poses(body, 8, seed)
    kin = body(q)
    for b in range(q.shape[0]):
        kp, R, p, _ = mj_state(m, d, q[b].numpy())
        assert np.abs(kin.keypoints[b].numpy() - kp).max() <= 1e-9
        assert np.abs(kin.segment_rotations[b].numpy() - R).max() <= 1e-9
        assert np.abs(kin.segment_positions[b].numpy() - p).max() <= 1e-9


def test_angular_velocity_matches_mujoco_and_finite_differences(body, mj):
    m, d = mj
    q = random_poses(body, 6, 10)
    qdot = torch.randn(6, 40, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    kin = body(q, qdot)
    for b in range(q.shape[0]):
        *_, w = mj_state(m, d, q[b].numpy(), qdot[b].numpy())
        assert np.abs(kin.segment_angular_velocity[b].numpy() - w).max() <= 1e-9
    h = 1e-6
    Rp = body(q + h * qdot).segment_rotations
    Rm = body(q - h * qdot).segment_rotations
    dR = (Rp - Rm) / (2 * h)
    S = kin.segment_rotations.transpose(-1, -2) @ dR  # = [w_b]x
    w_fd = torch.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], dim=-1)
    assert torch.allclose(w_fd, kin.segment_angular_velocity, atol=1e-7)


def test_matches_pytorch_kinematics(body):
    chain = body.pk_chain
    q = random_poses(body, 5, 4)
    names = chain.get_joint_parameter_names()
    th = q[:, [C[n] for n in names]]
    fk = chain.forward_kinematics(th)
    kin = body(q)
    for i, s in enumerate(SEGMENT_NAMES):
        if s == "head":  # pytorch-kinematics keys frames by name: the 'head' site shadows the 'head' body
            continue
        M = fk[s].get_matrix()
        # pytorch-kinematics parses offsets in float32, so agreement is at float32 precision
        assert torch.allclose(M[:, :3, :3], kin.segment_rotations[:, i], atol=2e-6)
        assert torch.allclose(M[:, :3, 3], kin.segment_positions[:, i], atol=2e-6)
    for k in ("rank", "lwri", "head", "rtoe"):
        assert torch.allclose(fk[k].get_matrix()[:, :3, 3], kin.keypoints[:, KP[k]], atol=2e-6)


@pytest.mark.parametrize("at_zero", [False, True])
def test_gradcheck(body, at_zero):
    q = (torch.zeros(2, 40, dtype=torch.float64) if at_zero else random_poses(body, 2, 7)).requires_grad_()
    qdot = torch.randn(2, 40, dtype=torch.float64).requires_grad_()
    scale = (torch.ones(8, dtype=torch.float64) + 0.05 * torch.randn(8, dtype=torch.float64)).requires_grad_()
    off = (0.01 * torch.randn(87, 3, dtype=torch.float64)).requires_grad_()

    def f(q, qdot, scale, off):
        k = body(q, qdot, scale, off)
        return k.keypoints, k.segment_rotations, k.segment_angular_velocity

    assert torch.autograd.gradcheck(f, (q, qdot, scale, off), eps=1e-6, atol=1e-6)


def test_gradients_finite_at_zero_pose_float32(body):
    q = torch.zeros(3, 40, requires_grad=True)
    qdot = torch.zeros(3, 40, requires_grad=True)
    k = body(q, qdot, torch.ones(8, requires_grad=True))
    (k.keypoints.sum() + k.segment_angular_velocity.sum() + k.segment_rotations.sum()).backward()
    assert torch.isfinite(q.grad).all() and torch.isfinite(qdot.grad).all()


def test_uniform_scale_multiplies_distances(body):
    q = random_poses(body, 3, 11)
    s = 1.13
    scale = torch.ones(8, dtype=torch.float64)
    scale[0] = s
    a, b = body(q).keypoints, body(q, scale=scale).keypoints
    Da = (a[:, :, None] - a[:, None]).norm(dim=-1)
    Db = (b[:, :, None] - b[:, None]).norm(dim=-1)
    assert torch.allclose(Db, s * Da, atol=1e-12, rtol=0)


def test_group_scale_matches_scaled_mujoco_model(body):
    scale = torch.tensor([1.05, 0.97, 1.08, 0.93, 1.02, 1.1, 0.9, 1.04], dtype=torch.float64)
    seg = body.segment_scales(scale)
    xml = build_xml({s: float(seg[i]) for i, s in enumerate(SEGMENT_NAMES)})
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    q = random_poses(body, 3, 12)
    kin = body(q, scale=scale)
    for b in range(3):
        kp, R, p, _ = mj_state(m, d, q[b].numpy())
        assert np.abs(kin.keypoints[b].numpy() - kp).max() <= 1e-9
    # the thigh scale changes the femur length only
    seg_names = list(SEGMENT_NAMES)
    assert float(seg[seg_names.index("femur_l")]) == pytest.approx(1.05 * 1.08)
    assert float(seg[seg_names.index("torso")]) == pytest.approx(1.05)


def test_marker_offsets_are_in_segment_axes(body):
    q = random_poses(body, 2, 13)
    off = torch.zeros(87, 3, dtype=torch.float64)
    off[KP["rank"]] = torch.tensor([0.01, 0.02, -0.03], dtype=torch.float64)
    kin0, kin1 = body(q), body(q, marker_offsets=off)
    R = kin0.segment_rotations[:, SEGMENT_NAMES.index("talus_r")]
    assert torch.allclose(kin1.keypoints[:, KP["rank"]] - kin0.keypoints[:, KP["rank"]], R @ off[KP["rank"]])
    others = [i for i in range(87) if i != KP["rank"]]
    assert torch.allclose(kin1.keypoints[:, others], kin0.keypoints[:, others])


@pytest.mark.parametrize("side", ["r", "l"])
def test_sign_conventions(body, side):
    q0 = body.neutral_pose(torch.float64)
    base = body(q0).keypoints
    q = q0.clone()
    q[C[f"knee_angle_{side}"]] = 0.8
    kin = body(q).keypoints
    assert kin[KP[f"{side}ank"], 0] < base[KP[f"{side}ank"], 0] - 0.2  # ankle moves backward (-x)
    q = q0.clone()
    q[C[f"hip_flexion_{side}"]] = 0.6
    kin = body(q).keypoints
    assert kin[KP[f"{side}kne"], 0] > base[KP[f"{side}kne"], 0] + 0.15  # knee moves forward (+x)
    q = q0.clone()
    q[C[f"ankle_angle_{side}"]] = 0.3  # dorsiflexion lifts the toes
    assert body(q).keypoints[KP[f"{side}toe"], 2] > base[KP[f"{side}toe"], 2]
    # abduction (negative adduction) moves the knee away from the midline on both sides
    q = q0.clone()
    q[C[f"hip_adduction_{side}"]] = -0.4
    lateral = 1.0 if side == "l" else -1.0  # world y: left is +y (OpenSim z-right -> world -y)
    assert lateral * (body(q).keypoints[KP[f"{side}kne"], 1] - base[KP[f"{side}kne"], 1]) > 0.1


def test_standing_neutral_pose_height(body):
    kin = body(body.neutral_pose(torch.float64))
    z = kin.keypoints[:, 2]
    feet = [KP[k] for k in KEYPOINT_NAMES if KEYPOINT_NAMES and k[1:] in
            ("hee", "toe", "fourthtoe", "fifthmetatarsal", "firstmetatarsal", "ankm")]
    head_height = float(z[KP["head"]] - z[feet].min())
    assert 1.5 <= head_height <= 1.9
    assert float(z.min()) == pytest.approx(0.0, abs=1e-9)
    # left/right symmetric at zero pose (mirror of world y)
    assert float(kin.keypoints[KP["lank"], 1]) == pytest.approx(-float(kin.keypoints[KP["rank"], 1]))


def test_leading_batch_shapes_and_dtypes(body):
    q = random_poses(body, 6, 14).reshape(2, 3, 40)
    k64 = body(q, torch.ones_like(q))
    assert k64.keypoints.shape == (2, 3, 87, 3) and k64.segment_angular_velocity.shape == (2, 3, 21, 3)
    k32 = body(q.float(), torch.ones_like(q).float())
    assert k32.keypoints.dtype == torch.float32
    assert torch.allclose(k32.keypoints.double(), k64.keypoints, atol=1e-5)
    assert body(q[0, 0]).keypoints.shape == (87, 3)
    # per-sample scale broadcasts over the batch
    s = torch.ones(2, 3, 8, dtype=torch.float64)
    assert torch.allclose(body(q, scale=s).keypoints, k64.keypoints)


def test_bad_input(body):
    with pytest.raises(ValueError, match=r"\(\.\.\., 40\).*\(2, 39\)"):
        body(torch.zeros(2, 39))
    q = torch.zeros(2, 40)
    q[1, 5] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        body(q)
    with pytest.raises(ValueError, match=r"scale.*\(\.\.\., 8\).*\(7,\)"):
        body(torch.zeros(2, 40), scale=torch.ones(7))
    with pytest.raises(ValueError, match=r"marker_offsets.*\(\.\.\., 87, 3\)"):
        body(torch.zeros(2, 40), marker_offsets=torch.zeros(86, 3))
    with pytest.raises(ValueError, match="qdot"):
        body(torch.zeros(2, 40), qdot=torch.zeros(3, 40))


def test_segment_kinematics_subtree_equals_full_model(body):
    q = random_poses(body, 4, 15)
    qdot = torch.randn(4, 40, dtype=torch.float64)
    scale = torch.tensor([1.05, 0.97, 1.08, 0.93, 1.02, 1.1, 0.9, 1.04], dtype=torch.float64)
    full = body(q, qdot, scale)
    segs = ("tibia_r", "femur_r", "talus_l")
    R, w = body.segment_kinematics(q, segs, qdot, scale)
    idx = [SEGMENT_NAMES.index(s) for s in segs]
    assert torch.allclose(R, full.segment_rotations[:, idx], atol=1e-12)
    assert torch.allclose(w, full.segment_angular_velocity[:, idx], atol=1e-12)
    assert len(body.subtree(segs, torch.float64, "cpu").segment_index) < 21
