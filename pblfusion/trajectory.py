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

import abc
import math

import torch
from torch import Tensor, nn

from .body.names import COORDINATE_NAMES, TRANSLATION_COORDINATES
from .rotations import right_jacobian, rotvec_to_matrix, skew

N_COORD = len(COORDINATE_NAMES)
FREE_ROTATIONS = ("pelvis_rotation",)
N_RAW = N_COORD + 3  # 40 pose values + camera rotation vector


class PoseHead(nn.Module):
    """Maps raw outputs ``u`` (..., 43) to coordinates and camera rotation.

    rotational coordinate i: ``c_i + h_i tanh(u_i + b_i)`` — bounded to the joint range [c-h, c+h],
        with ``b_i`` chosen so ``u = 0`` gives the initial pose;
    translations and the heading ``pelvis_rotation``: ``q0 + u`` (free);
    camera: ``R_nc = R_nc0 exp([u_cam]x)``, a rotation vector about an initial orientation (the paper
        found a rotation vector more stable than a quaternion).
    ``static_camera`` (a trial with ``camera.static: true``): one constant rotation vector (a parameter
        of the head) replaces the time-varying camera outputs, so R_nc is the same at every time and its
        rate is zero.
    """

    def __init__(self, ranges: Tensor, q_init: Tensor, R_nc0: Tensor, range_margin: float = 0.2,
                 static_camera: bool = False):
        super().__init__()
        self.static_camera = bool(static_camera)
        self.camera_rotvec = nn.Parameter(torch.zeros(3)) if self.static_camera else None
        lo, hi = ranges[:, 0].float(), ranges[:, 1].float()
        # free (unbounded) outputs: the translations and the heading (a walker may face any direction
        # of the arbitrary global frame; OpenSim's +-90 deg pelvis_rotation range is a model artefact)
        is_t = torch.tensor([n in TRANSLATION_COORDINATES + FREE_ROTATIONS for n in COORDINATE_NAMES])
        c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
        # start well inside the range: tanh^-1 of a bound is infinite, and near it tanh saturates (at
        # 2 % from the bound the knee started at tanh' = 0.04 and could not leave 0 deg; decisions.md)
        frac = ((q_init.float() - c) / h).clamp(-1 + range_margin, 1 - range_margin)
        self.register_buffer("is_translation", is_t)
        self.register_buffer("centre", torch.where(is_t, q_init.float(), c))
        self.register_buffer("half_range", torch.where(is_t, torch.ones_like(h), h))
        self.register_buffer("bias", torch.where(is_t, torch.zeros_like(h), torch.atanh(frac)))
        self.register_buffer("R_nc0", R_nc0.float())

    def forward(self, u: Tensor) -> tuple[Tensor, Tensor]:
        """u: (..., 43) -> q (..., 40) radians/metres, R_nc (..., 3, 3)."""
        return self.coordinates(u), self.camera(u)

    def coordinates(self, u: Tensor) -> Tensor:
        """u: (..., 43) (or its first 40 columns) -> q (..., 40)."""
        uq = u[..., :N_COORD]
        return torch.where(self.is_translation, self.centre + uq,
                           self.centre + self.half_range * torch.tanh(uq + self.bias))

    def camera(self, u: Tensor) -> Tensor:
        """u: (..., 43) -> R_nc (..., 3, 3)."""
        return self.R_nc0 @ rotvec_to_matrix(self._camera_u(u))

    def coordinates_with_rate(self, u: Tensor, du: Tensor) -> tuple[Tensor, Tensor]:
        """q and qdot (..., 40) from u and du/dt (the first half of :meth:`with_rate`)."""
        uq, duq = u[..., :N_COORD], du[..., :N_COORD]
        th = torch.tanh(uq + self.bias)
        q = torch.where(self.is_translation, self.centre + uq, self.centre + self.half_range * th)
        qd = torch.where(self.is_translation, duq, self.half_range * (1 - th * th) * duq)
        return q, qd

    def camera_with_rate(self, u: Tensor, du: Tensor) -> tuple[Tensor, Tensor]:
        """R_nc (..., 3, 3) and the camera's angular velocity in camera axes w_c = J_r(u_cam) du_cam
        (..., 3) (the second half of :meth:`with_rate`; w_c is what the phone gyro measures)."""
        return self.R_nc0 @ rotvec_to_matrix(self._camera_u(u)), self.camera_rate(u, du)

    def camera_rate(self, u: Tensor, du: Tensor) -> Tensor:
        """The camera's angular velocity in camera axes w_c = J_r(u_cam) du_cam (..., 3) alone."""
        v, dv = self._camera_u(u), du[..., N_COORD:]
        if self.camera_rotvec is not None:
            dv = torch.zeros_like(v)
        return (right_jacobian(v) @ dv[..., None])[..., 0]

    def _camera_u(self, u: Tensor) -> Tensor:
        if self.camera_rotvec is None:
            return u[..., N_COORD:]
        return self.camera_rotvec.expand(*u.shape[:-1], 3)

    def with_rate(self, u: Tensor, du: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The head and its time derivative by the chain rule, given u and du/dt (..., 43).

        qdot = du (free) or h (1 - tanh^2) du; the camera's angular velocity in camera axes is
        w_c = J_r(u_cam) du_cam with the right Jacobian of SO(3), and dR_nc/dt = R_nc [w_c]x.
        Equal to torch.func.jvp through :meth:`forward` (tests/test_trajectory.py), at a fraction of the
        cost: forward-mode AD over these ~40 elementwise ops costs more than the network itself.
        """
        q, qd = self.coordinates_with_rate(u, du)
        R_nc, w_c = self.camera_with_rate(u, du)
        return q, qd, R_nc, R_nc @ skew(w_c)


class Trajectory(nn.Module, abc.ABC):
    """Base: subclasses implement :meth:`raw` (t (N,) seconds, phone clock -> (N, 43))."""

    def __init__(self, t0: float, t1: float, head: PoseHead):
        super().__init__()
        self.t0, self.t1 = float(t0), float(t1)
        self.head = head

    @abc.abstractmethod
    def raw(self, t: Tensor) -> Tensor:
        """Raw outputs u (N, 43) at phone times t (N,)."""

    def forward(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """t: (N,) -> q (N, 40), R_nc (N, 3, 3)."""
        return self.head(self.raw(t))

    def raw_with_rate(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """u(t) and du/dt by forward-mode AD in time (torch.func.jvp)."""
        return torch.func.jvp(self.raw, (t,), (torch.ones_like(t),))

    def with_rates(self, t: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """q, qdot (N, 40) and R_nc, dR_nc/dt (N, 3, 3): the network's time derivative by
        ``torch.func.jvp``, then the chain rule through the output head."""
        u, du = self.raw_with_rate(t)
        return self.head.with_rate(u, du)


    def evaluate(self, t_camera: Tensor, t_both: Tensor, t_coords: Tensor, rates: bool = False,
                 camera_rotation: bool = True) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None]:
        """One evaluation of the raw outputs at three sets of times, then each part of the head only
        where it is needed: the camera at ``t_camera`` and ``t_both``, the coordinates at ``t_both``
        and ``t_coords`` (the IMU streams need no camera, the phone streams no coordinates).

        Returns q (nb + nq, 40) and, with ``rates``, qdot; R_nc (nc + nb, 3, 3) and, with ``rates``, the
        camera's angular velocity w_c (nc + nb, 3) in camera axes (not dR_nc/dt). Rows: q over
        [t_both, t_coords], the camera over [t_camera, t_both]. Same numbers per row as
        :meth:`forward` / :meth:`with_rates`. ``camera_rotation=False`` (with ``rates``): R_nc is not
        computed (None), only w_c (the phone gyro needs no rotation).
        """
        nc, nb = len(t_camera), len(t_both)
        t = torch.cat([t_camera, t_both, t_coords])
        if not rates:
            u = self.raw(t)
            return self.head.coordinates(u[nc:]), None, self.head.camera(u[:nc + nb]), None
        u, du = self.raw_with_rate(t)
        q, qd = self.head.coordinates_with_rate(u[nc:], du[nc:])
        if not camera_rotation:
            return q, qd, None, self.head.camera_rate(u[:nc + nb], du[:nc + nb])
        R, w_c = self.head.camera_with_rate(u[:nc + nb], du[:nc + nb])
        return q, qd, R, w_c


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
    """Uniform cubic B-spline of the 43 raw outputs with knots every ``knot_dt_s`` seconds, plus one
    constant ``offset`` per output.

    The offset is redundant (B-spline bases sum to one, so adding ``b`` to every control point is the
    same curve) but not for Adam: a constant shift of a coordinate over the whole trial (e.g. pelvis tilt
    traded against hip flexion, a valley the keypoints barely see) moves every control point by the same
    amount, which Adam's per-parameter steps make slow; the offset moves it in one parameter at the full
    step size. Measured (docs/decisions.md S1): on a noise-free 3 s trial the constant pelvis-tilt /
    hip-flexion error that a 600-step fit froze into the thigh's R_sb is gone. Like the MLP's output
    bias (nn.Linear), which the paper's trajectory has.
    """

    def __init__(self, t0: float, t1: float, head: PoseHead, knot_dt_s: float = 0.05):
        super().__init__(t0, t1, head)
        T = max(t1 - t0, 1e-3)
        self.n_seg = max(int(math.ceil(T / knot_dt_s)), 1)
        self.dt = T / self.n_seg
        self.ctrl = nn.Parameter(torch.zeros(self.n_seg + 3, N_RAW))
        self.offset = nn.Parameter(torch.zeros(N_RAW))

    def raw(self, t: Tensor) -> Tensor:
        x = ((t - self.t0) / self.dt).clamp(0.0, self.n_seg - 1e-6)
        i = torch.floor(x.detach()).long().clamp(0, self.n_seg - 1)
        s = (x - i)[..., None]
        s2, s3 = s * s, s * s * s
        w0 = (1 - s) ** 3 / 6
        w1 = (3 * s3 - 6 * s2 + 4) / 6
        w2 = (-3 * s3 + 3 * s2 + 3 * s + 1) / 6
        w3 = s3 / 6
        return self._blend(i, (w0, w1, w2, w3))

    def _points(self, i: Tensor) -> Tensor:
        """The 4 control points of every sample, point-major (4, N, 43): one gather (index_select: fast
        backward)."""
        return torch.index_select(self.ctrl, 0, (i[None, :] + torch.arange(4)[:, None]).reshape(-1)).view(4, -1, N_RAW)

    def _blend(self, i: Tensor, w: tuple[Tensor, ...]) -> Tensor:
        # point-major multiply and sum over the 4 points: ~2x faster forward + backward than the
        # (N, 1, 4) @ (N, 4, 43) bmm on a CPU (decisions.md, speed 2026-12-23)
        return (torch.stack(w) * self._points(i)).sum(0) + self.offset   # (4, N, 1) * (4, N, 43)

    def raw_with_rate(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """u and du/dt in closed form (the B-spline's derivative basis): equal to torch.func.jvp of
        :meth:`raw` (tests/test_trajectory.py), without forward-mode AD's overhead."""
        x = ((t - self.t0) / self.dt).clamp(0.0, self.n_seg - 1e-6)
        i = torch.floor(x.detach()).long().clamp(0, self.n_seg - 1)
        s = (x - i)[..., None]
        s2, s3 = s * s, s * s * s
        w = ((1 - s) ** 3 / 6, (3 * s3 - 6 * s2 + 4) / 6, (-3 * s3 + 3 * s2 + 3 * s + 1) / 6, s3 / 6)
        dw = (-(1 - s) ** 2 / 2, (3 * s2 - 4 * s) / 2, (-3 * s2 + 2 * s + 1) / 2, s2 / 2)
        P = self._points(i)                                                   # (4, N, 43)
        # both bases at once, point-major: (2, 4, N, 1) * (1, 4, N, 43) summed over the 4 points
        W = torch.stack([torch.stack(w), torch.stack(dw) / self.dt])
        u, du = (W * P[None]).sum(1).unbind(0)
        return u + self.offset, du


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
