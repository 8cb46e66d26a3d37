"""Implicit trajectories: time -> 40 coordinates and the camera rotation R_nc (paper eq. 3).

Two representations share one output head (:class:`PoseHead`):

* :class:`FourierMLP` — the paper's implicit function: sinusoidal time encoding, an MLP with smooth
  activations (SiLU: the time derivative must be smooth; no batch statistics, so samples are independent).
* :class:`SplineTrajectory` — a uniform cubic B-spline of the same 43 raw outputs: exact, cheap time
  derivatives; offered as the fast alternative (compared in benchmarks/bench_fit.py).

Time derivatives of everything come from forward-mode AD (``torch.func.jvp``) with respect to time,
never from finite differences.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .body.names import COORDINATE_NAMES, TRANSLATION_COORDINATES
from .rotations import rotvec_to_matrix

N_COORD = len(COORDINATE_NAMES)
N_RAW = N_COORD + 3  # 40 pose values + camera rotation vector


class PoseHead(nn.Module):
    """Maps raw outputs ``u`` (..., 43) to coordinates and camera rotation.

    rotational coordinate i: ``c_i + h_i tanh(u_i + b_i)`` — bounded to the joint range [c-h, c+h],
        with ``b_i`` chosen so ``u = 0`` gives the initial pose;
    translations: ``p0 + u`` metres (free);
    camera: ``R_nc = R_nc0 exp([u_cam]x)``, a rotation vector about an initial orientation (the paper
        found a rotation vector more stable than a quaternion).
    """

    def __init__(self, ranges: Tensor, q_init: Tensor, R_nc0: Tensor, range_margin: float = 0.02):
        super().__init__()
        lo, hi = ranges[:, 0].float(), ranges[:, 1].float()
        is_t = torch.tensor([n in TRANSLATION_COORDINATES for n in COORDINATE_NAMES])
        c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
        # start strictly inside the range: tanh^-1 of a bound is infinite
        frac = ((q_init.float() - c) / h).clamp(-1 + range_margin, 1 - range_margin)
        self.register_buffer("is_translation", is_t)
        self.register_buffer("centre", torch.where(is_t, q_init.float(), c))
        self.register_buffer("half_range", torch.where(is_t, torch.ones_like(h), h))
        self.register_buffer("bias", torch.where(is_t, torch.zeros_like(h), torch.atanh(frac)))
        self.register_buffer("R_nc0", R_nc0.float())

    def forward(self, u: Tensor) -> tuple[Tensor, Tensor]:
        """u: (..., 43) -> q (..., 40) radians/metres, R_nc (..., 3, 3)."""
        uq = u[..., :N_COORD]
        q = torch.where(self.is_translation, self.centre + uq,
                        self.centre + self.half_range * torch.tanh(uq + self.bias))
        R_nc = self.R_nc0 @ rotvec_to_matrix(u[..., N_COORD:])
        return q, R_nc


class Trajectory(nn.Module):
    """Base: subclasses implement :meth:`raw` (t (N,) seconds, phone clock -> (N, 43))."""

    def __init__(self, t0: float, t1: float, head: PoseHead):
        super().__init__()
        self.t0, self.t1 = float(t0), float(t1)
        self.head = head

    def raw(self, t: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """t: (N,) -> q (N, 40), R_nc (N, 3, 3)."""
        return self.head(self.raw(t))

    def with_rates(self, t: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """q, qdot (N, 40) and R_nc, dR_nc/dt (N, 3, 3) by forward-mode AD in time (torch.func.jvp)."""
        (q, R), (qd, Rd) = torch.func.jvp(self.forward, (t,), (torch.ones_like(t),))
        return q, qd, R, Rd


class FourierMLP(Trajectory):
    """The paper's implicit function f_phi(t).

    Encoding: ``[tau, sin(2 pi f_k (t - t0)), cos(...)]`` with ``tau`` in [-1, 1] and ``n_freq``
    frequencies log-spaced from ``1 / (2 T)`` to ``max_freq_hz``. Frequencies are in Hz rather than
    multiples of the trial length (the lab code's ``2^k pi t / T``) so that short and long trials get
    the same temporal resolution from the same defaults.
    """

    def __init__(self, t0: float, t1: float, head: PoseHead, width: int = 128, depth: int = 3,
                 n_freq: int = 12, max_freq_hz: float = 8.0, out_init_scale: float = 1e-2):
        super().__init__(t0, t1, head)
        T = max(t1 - t0, 1e-3)
        f = torch.logspace(math.log10(0.5 / T), math.log10(max(max_freq_hz, 1.0 / T)), n_freq)
        self.register_buffer("omega", 2 * math.pi * f)
        layers: list[nn.Module] = []
        d_in = 1 + 2 * n_freq
        for _ in range(depth):
            layers += [nn.Linear(d_in, width), nn.SiLU()]
            d_in = width
        self.mlp = nn.Sequential(*layers)
        self.out = nn.Linear(d_in, N_RAW)
        with torch.no_grad():  # start at the initial pose: small output weights, zero bias
            self.out.weight.mul_(out_init_scale)
            self.out.bias.zero_()

    def raw(self, t: Tensor) -> Tensor:
        tt = (t - self.t0)[..., None]
        tau = 2.0 * tt / max(self.t1 - self.t0, 1e-3) - 1.0
        ph = tt * self.omega
        return self.out(self.mlp(torch.cat([tau, torch.sin(ph), torch.cos(ph)], dim=-1)))


class SplineTrajectory(Trajectory):
    """Uniform cubic B-spline of the 43 raw outputs with knots every ``knot_dt_s`` seconds."""

    def __init__(self, t0: float, t1: float, head: PoseHead, knot_dt_s: float = 0.05):
        super().__init__(t0, t1, head)
        T = max(t1 - t0, 1e-3)
        self.n_seg = max(int(math.ceil(T / knot_dt_s)), 1)
        self.dt = T / self.n_seg
        self.ctrl = nn.Parameter(torch.zeros(self.n_seg + 3, N_RAW))

    def raw(self, t: Tensor) -> Tensor:
        x = ((t - self.t0) / self.dt).clamp(0.0, self.n_seg - 1e-6)
        i = torch.floor(x.detach()).long().clamp(0, self.n_seg - 1)
        s = (x - i)[..., None]
        s2, s3 = s * s, s * s * s
        w0 = (1 - s) ** 3 / 6
        w1 = (3 * s3 - 6 * s2 + 4) / 6
        w2 = (-3 * s3 + 3 * s2 + 3 * s + 1) / 6
        w3 = s3 / 6
        P = self.ctrl
        return w0 * P[i] + w1 * P[i + 1] + w2 * P[i + 2] + w3 * P[i + 3]


def build_trajectory(kind: str, t0: float, t1: float, head: PoseHead, **kw) -> Trajectory:
    """Build a trajectory; ``kw`` may hold every field of the config schema, each kind takes its own."""
    keys = {"mlp": ("width", "depth", "n_freq", "max_freq_hz"), "spline": ("knot_dt_s",)}
    if kind in keys:
        kw = {k: v for k, v in kw.items() if k in keys[kind]}
    if kind == "mlp":
        return FourierMLP(t0, t1, head, **kw)
    if kind == "spline":
        return SplineTrajectory(t0, t1, head, **kw)
    raise ValueError(f"trajectory.kind must be 'mlp' or 'spline', got {kind!r}")
