"""The loss terms of paper §II.I, each split into residual -> robust loss -> weighting.

Every ``*_residual`` function returns the raw residual in reporting units (cm, px, deg, deg/s) so the
same numbers feed the loss and Table I; :func:`huber` is a robust loss (the per-term choice is in
:mod:`pblfusion.objective`);
:func:`weighted_mean` applies confidence weights. The schedule weight is applied by the fit.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .rotations import geodesic_angle, safe_norm

RAD2DEG = 180.0 / math.pi


# ---- robust losses ----------------------------------------------------------------------------------

def huber(r: Tensor, delta: float) -> Tensor:
    """Huber of a non-negative residual r: r^2/2 inside delta, delta (r - delta/2) outside."""
    return torch.where(r <= delta, 0.5 * r * r, delta * (r - 0.5 * delta))


def weighted_mean(x: Tensor, w: Tensor) -> Tensor:
    """sum(w x) / sum(w), 0 where all weights are 0. x, w: same shape."""
    return (w * x).sum() / w.sum().clamp_min(1e-12)


# ---- residuals --------------------------------------------------------------------------------------

def centre(p: Tensor, w: Tensor) -> Tensor:
    """Subtract the per-frame weighted mean over keypoints. p: (N, K, 3), w: (N, K) 0/1 validity."""
    m = (w[..., None] * p).sum(-2, keepdim=True) / w.sum(-1, keepdim=True).clamp_min(1)[..., None]
    return p - m


def keypoint_residual_cm(p_model_n: Tensor, p_det_c: Tensor, R_nc: Tensor, valid: Tensor) -> Tensor:
    """||(p_model - mean) - R_nc (p_det - mean)|| in cm, both sets mean-centred per frame over the
    detected keypoints (paper eq. 8). p_model_n, p_det_c: (N, K, 3) m; R_nc: (N, 3, 3); valid: (N, K)
    bool (NaN detections must already be replaced by finite values). Returns (N, K)."""
    w = valid.to(p_model_n.dtype)
    # rotating commutes with centring: centre the detections in the camera frame, then rotate every
    # frame's (K, 3) block with one (K, 3) @ (3, 3) product (not K broadcast 3x3 products)
    det_n = centre(p_det_c, w) @ R_nc.transpose(-1, -2)
    d = centre(p_model_n, w) - det_n
    return 100.0 * safe_norm(d)


def video_residuals(p_model_n: Tensor, R_nc: Tensor, p_det_c: Tensor, x_det: Tensor, valid: Tensor,
                    camera: dict) -> tuple[Tensor, Tensor]:
    """Both video residuals from one rotation of the model keypoints into the camera frame: the
    keypoint residual (cm, :func:`keypoint_residual_cm`) is rotation invariant, so it is taken in camera
    axes, ||centre(R_nc^T p_model) - centre(p_det)|| (centring commutes with rotation), and the
    reprojection (px, :func:`reprojection_residual_px`) projects the same R_nc^T p_model. Same numbers
    as the two functions. Returns (r3, r2), (N, K) (transposed views).

    Computed batch-last, (K, 3, N): the rotation is three broadcast multiplies over contiguous rows of
    N numbers instead of N (K, 3) @ (3, 3) products, and every coordinate is a contiguous row (the
    kernel's keypoints are a (N, K, 3) view of a (K, 3, N) buffer, so the permute below is free)."""
    w = valid.to(p_model_n.dtype).T                                       # (K, N)
    cnt = w.sum(0).clamp_min(1)                                           # (N,)
    P, Rb = p_model_n.permute(1, 2, 0), R_nc.permute(1, 2, 0).contiguous()  # (K, 3, N) [k, i, n], (3, 3, N) [i, j, n]
    # sum_i p_i R_ij = R^T p, unrolled over i (each term (K, 1, N) * (3, N)): fw + bw 1.4x faster than
    # one (K, 3, 3, N) broadcast product and sum
    p_c = P[:, 0, None] * Rb[0] + P[:, 1, None] * Rb[1] + P[:, 2, None] * Rb[2]   # (K, 3, N)

    def centred(X: Tensor) -> Tensor:                                     # (K, 3, N), weighted mean over K
        return X - (w[:, None] * X).sum(0) / cnt

    r3 = 100.0 * safe_norm(centred(p_c) - centred(p_det_c.permute(1, 2, 0)), dim=1)
    uv = _project_rows(p_c[:, 0], p_c[:, 1], p_c[:, 2], **camera)
    xd = x_det.permute(2, 1, 0)                                           # (2, K, N)
    du, dv = uv[0] - xd[0], uv[1] - xd[1]
    r2 = torch.sqrt(torch.clamp(du * du + dv * dv, min=1e-24))            # safe_norm of (du, dv)
    return r3.T, r2.T


def project(p_c: Tensor, fx: float, fy: float, cx: float, cy: float,
            distortion: Tensor | None = None, min_depth: float = 0.05) -> Tensor:
    """Pinhole projection with OpenCV distortion k1 k2 p1 p2 k3: (..., 3) camera frame -> (..., 2) px.
    Depth is clamped at ``min_depth`` so points behind the camera give large, finite residuals."""
    u, v = _project_rows(p_c[..., 0], p_c[..., 1], p_c[..., 2], fx, fy, cx, cy, distortion, min_depth)
    return torch.stack([u, v], dim=-1)


def _project_rows(X: Tensor, Y: Tensor, Z: Tensor, fx: float, fy: float, cx: float, cy: float,
                  distortion: Tensor | None = None, min_depth: float = 0.05) -> tuple[Tensor, Tensor]:
    """:func:`project` of camera-frame coordinates given as separate tensors (any one shape): (u, v) px."""
    z = Z.clamp_min(min_depth)
    x, y = X / z, Y / z
    if distortion is not None and bool((distortion != 0).any()):
        k1, k2, p1, p2, k3 = distortion.unbind(-1)
        r2 = x * x + y * y
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x, y = (x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    return fx * x + cx, fy * y + cy


def reprojection_residual_px(p_model_n: Tensor, R_nc: Tensor, x_det: Tensor, camera: dict) -> Tensor:
    """||Pi(R_nc^T p_model) - x|| in pixels (paper eq. 9). Returns (N, K)."""
    p_c = p_model_n @ R_nc  # row vectors: (R_nc^T p)^T = p^T R_nc, one (K, 3) @ (3, 3) product per frame
    return safe_norm(project(p_c, **camera) - x_det)


def attitude_residual_deg(R_nb_model: Tensor, R_nb_meas: Tensor) -> Tensor:
    """Geodesic angle between model and sensor-derived segment orientation, degrees (paper eq. 10)."""
    return RAD2DEG * geodesic_angle(R_nb_model, R_nb_meas)


def vector_residual_deg_s(w_model: Tensor, w_meas: Tensor) -> Tensor:
    """||w_model - w_meas|| in deg/s (paper eq. 11-12)."""
    return RAD2DEG * safe_norm(w_model - w_meas)
