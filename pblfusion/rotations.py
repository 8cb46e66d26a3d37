"""SO(3) helpers on torch tensors. Quaternions are **w, x, y, z** everywhere in pblfusion.

roma (Brégier 2021) stores quaternions x, y, z, w; every crossing goes through :func:`wxyz_to_xyzw`
/ :func:`xyzw_to_wxyz`. Numpy-side code uses ``scipy.spatial.transform.Rotation`` with
``scalar_first=True``. What neither library offers with safe gradients at the singular points
(geodesic angle at identity, norms at zero) lives here, with tests at exactly those points.
"""

from __future__ import annotations

import roma
import torch
from torch import Tensor


def wxyz_to_xyzw(q: Tensor) -> Tensor:
    """q: (..., 4) w,x,y,z -> (..., 4) x,y,z,w."""
    return torch.cat([q[..., 1:], q[..., :1]], dim=-1)


def xyzw_to_wxyz(q: Tensor) -> Tensor:
    """q: (..., 4) x,y,z,w -> (..., 4) w,x,y,z."""
    return torch.cat([q[..., 3:], q[..., :3]], dim=-1)


def quat_to_matrix(q_wxyz: Tensor) -> Tensor:
    """(..., 4) unit quaternion w,x,y,z -> (..., 3, 3) rotation matrix (normalises first)."""
    q = q_wxyz / q_wxyz.norm(dim=-1, keepdim=True)
    return roma.unitquat_to_rotmat(wxyz_to_xyzw(q))


def matrix_to_quat(R: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion w,x,y,z with w >= 0."""
    q = xyzw_to_wxyz(roma.rotmat_to_unitquat(R))
    return torch.where(q[..., :1] < 0, -q, q)


def rotvec_to_matrix(v: Tensor, eps: float = 1e-6) -> Tensor:
    """(..., 3) rotation vector (axis * angle, rad) -> (..., 3, 3): ``I + a K + b K^2``.

    a = sin(t)/t and b = (1 - cos t)/t^2 are evaluated as functions of t^2 = v.v with a Taylor branch
    below ``eps`` whose other branch never sees t^2 = 0, so both reverse-mode gradients and
    forward-mode (torch.func.jvp) tangents are finite at v = 0. (roma.rotvec_to_rotmat is fine in
    reverse mode but its jvp at exactly 0 is NaN: measured, tests/test_rotations.py.)
    """
    x = (v * v).sum(-1)
    small = x < eps
    xs = torch.where(small, torch.ones_like(x), x)
    t = torch.sqrt(xs)
    a = torch.where(small, 1.0 - x / 6.0 + x * x / 120.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - x / 24.0 + x * x / 720.0, (1.0 - torch.cos(t)) / xs)
    K = skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def right_jacobian(v: Tensor, eps: float = 1e-6) -> Tensor:
    """Right Jacobian of SO(3) at rotation vector v (..., 3) -> (..., 3, 3):
    vee(exp(v)^T d/dt exp(v)) = J_r(v) dv/dt, J_r = I - b K + c K^2 with b = (1 - cos t)/t^2,
    c = (t - sin t)/t^3 (Taylor branch below eps, safe in every mode of differentiation)."""
    x = (v * v).sum(-1)
    small = x < eps
    xs = torch.where(small, torch.ones_like(x), x)
    t = torch.sqrt(xs)
    b = torch.where(small, 0.5 - x / 24.0 + x * x / 720.0, (1.0 - torch.cos(t)) / xs)
    c = torch.where(small, 1.0 / 6.0 - x / 120.0 + x * x / 5040.0, (t - torch.sin(t)) / (xs * t))
    K = skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(K.shape)
    return eye - b[..., None, None] * K + c[..., None, None] * (K @ K)


def matrix_to_rotvec(R: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 3) rotation vector."""
    return roma.rotmat_to_rotvec(R)


def skew(v: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) with skew(a) @ b == cross(a, b)."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def vee(S: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 3): inverse of :func:`skew` on the antisymmetric part."""
    return 0.5 * torch.stack([S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0],
                              S[..., 1, 0] - S[..., 0, 1]], dim=-1)


def safe_norm(v: Tensor, dim: int = -1, keepdim: bool = False, eps: float = 1e-24) -> Tensor:
    """Euclidean norm whose gradient is finite (zero) at v == 0."""
    return torch.sqrt(torch.clamp((v * v).sum(dim=dim, keepdim=keepdim), min=eps))


def geodesic_angle(R_a: Tensor, R_b: Tensor) -> Tensor:
    """Angle (rad, in [0, pi]) of R_a^T R_b; (..., 3, 3) x2 -> (...).

    Uses atan2(|vee(A)|, (tr A - 1)/2) rather than acos((tr A - 1)/2): same value (paper eq. 10), but
    the gradient stays finite at identity, where acos' derivative is infinite.
    With A = R_a^T R_b, without forming A (no 3x3 product): tr A = sum(R_a * R_b) and
    2 vee(A) = sum_k R_b[k] x R_a[k] over the rows k.
    """
    s = 0.5 * safe_norm(torch.linalg.cross(R_b, R_a, dim=-1).sum(-2))
    c = 0.5 * ((R_a * R_b).sum((-1, -2)) - 1.0)
    return torch.atan2(s, c)


def rot_z(psi: Tensor) -> Tensor:
    """(...) heading angle (rad) -> (..., 3, 3) rotation about the vertical z axis."""
    c, s = torch.cos(psi), torch.sin(psi)
    o, i = torch.zeros_like(psi), torch.ones_like(psi)
    return torch.stack([c, -s, o, s, c, o, o, o, i], dim=-1).reshape(*psi.shape, 3, 3)


def quat_slerp(q0: Tensor, q1: Tensor, u: Tensor) -> Tensor:
    """Spherical linear interpolation of w,x,y,z quaternions; q0, q1: (..., 4), u: (...) in [0, 1]."""
    # q(u) = q0 * exp(u * log(q0^-1 q1)), via rotation vectors (roma handles the small-angle branch).
    R0, R1 = quat_to_matrix(q0), quat_to_matrix(q1)
    rv = matrix_to_rotvec(R0.transpose(-1, -2) @ R1)
    return matrix_to_quat(R0 @ rotvec_to_matrix(u[..., None] * rv))
