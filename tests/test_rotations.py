"""Rotation helpers against scipy, with gradients and jvp tangents at the singular points."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pblfusion import rotations as rt


def test_quaternion_conversions_match_scipy():
    q = torch.randn(50, 4, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    R = rt.quat_to_matrix(q)
    R_sp = Rotation.from_quat(q.numpy(), scalar_first=True).as_matrix()
    assert np.allclose(R.numpy(), R_sp, atol=1e-12)
    q2 = rt.matrix_to_quat(R)
    assert torch.allclose(rt.quat_to_matrix(q2), R, atol=1e-12) and bool((q2[:, 0] >= 0).all())


def test_rotvec_matches_scipy_including_small_angles():
    v = torch.cat([torch.randn(20, 3, dtype=torch.float64), 1e-5 * torch.randn(5, 3, dtype=torch.float64),
                   torch.zeros(1, 3, dtype=torch.float64)])
    R = rt.rotvec_to_matrix(v)
    assert np.allclose(R.numpy(), Rotation.from_rotvec(v.numpy()).as_matrix(), atol=1e-12)


def test_rotvec_gradient_and_jvp_finite_at_zero():
    v = torch.zeros(3, 3, dtype=torch.float64, requires_grad=True)
    rt.rotvec_to_matrix(v).sum().backward()
    assert torch.isfinite(v.grad).all()

    def f(t):
        return rt.rotvec_to_matrix(t[:, None] * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))

    t = torch.zeros(4, dtype=torch.float64, requires_grad=True)
    R, dR = torch.func.jvp(f, (t,), (torch.ones_like(t),))
    assert torch.isfinite(dR).all()
    assert torch.allclose(dR[0], rt.skew(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)))
    dR.sum().backward()  # reverse over forward: the case the phone gyro loss needs
    assert torch.isfinite(t.grad).all()


def test_geodesic_angle_and_safe_gradient_at_identity():
    a = Rotation.random(10, random_state=0)
    b = Rotation.random(10, random_state=1)
    ang = rt.geodesic_angle(torch.tensor(a.as_matrix()), torch.tensor(b.as_matrix()))
    assert np.allclose(ang.numpy(), (a.inv() * b).magnitude(), atol=1e-10)
    R = torch.eye(3, dtype=torch.float64).requires_grad_()
    rt.geodesic_angle(R, torch.eye(3, dtype=torch.float64)).backward()
    assert torch.isfinite(R.grad).all()


@pytest.mark.parametrize("u", [0.0, 0.3, 1.0])
def test_slerp_matches_scipy(u):
    r = Rotation.random(2, random_state=3)
    q = torch.tensor(r.as_quat(scalar_first=True))
    out = rt.quat_slerp(q[0], q[1], torch.tensor(u, dtype=torch.float64))
    from scipy.spatial.transform import Slerp

    ref = Slerp([0, 1], r)([u]).as_matrix()[0]
    assert np.allclose(rt.quat_to_matrix(out).numpy(), ref, atol=1e-10)


def test_rot_z_and_vee_skew():
    psi = torch.tensor([0.3, -1.2], dtype=torch.float64)
    assert np.allclose(rt.rot_z(psi).numpy(), Rotation.from_euler("z", psi.numpy()[:, None]).as_matrix())
    v = torch.randn(5, 3, dtype=torch.float64)
    w = torch.randn(5, 3, dtype=torch.float64)
    assert torch.allclose(rt.skew(v) @ w[..., None], torch.cross(v, w, dim=-1)[..., None])
    assert torch.allclose(rt.vee(rt.skew(v)), v)
