"""Smooth random signals with exact derivatives, and small SO(3) helpers for the simulator (numpy).

Every time-varying quantity the simulator draws (stride-time variability, hand bob, tremor, soft-tissue
wobble, heading drift) is a :class:`Multisine`: a sum of sinusoids with seeded random frequencies in a
band and random phases. It is defined for any time, band-limited, and has exact first and second
derivatives and an exact integral, so every stream derived from it (orientation and gyro, position and
accelerometer) stays physically consistent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Multisine:
    """x(t) = offset + sum_m amp[m] * sin(2 pi freq[m] t + phase[m]) for D channels.

    freq: (M,) Hz; amp, phase: (M, D). ``value``/``d1``/``d2``/``integral`` take t: (N,) s -> (N, D).
    """

    freq: Array
    amp: Array
    phase: Array
    offset: Array

    @staticmethod
    def random(rng: np.random.Generator, rms: ArrayLike, band_hz: tuple[float, float],
               n_components: int = 12, offset: ArrayLike | None = None) -> "Multisine":
        """Band-limited random multisine with the given per-channel RMS (rms: scalar or (D,)).

        Frequencies are uniform in ``band_hz``; amplitudes Rayleigh-distributed and then normalised so that
        the RMS over a long time equals ``rms`` exactly (sum of amp^2 / 2 == rms^2).
        """
        rms = np.atleast_1d(np.asarray(rms, dtype=float))
        D = rms.shape[0]
        lo, hi = band_hz
        if not (0.0 <= lo <= hi):
            raise ValueError(f"band_hz must be 0 <= lo <= hi, got {band_hz}")
        freq = rng.uniform(lo, hi, size=n_components)
        amp = rng.rayleigh(1.0, size=(n_components, D))
        amp *= rms / np.sqrt(0.5 * (amp ** 2).sum(axis=0) + 1e-300)
        phase = rng.uniform(0.0, 2.0 * np.pi, size=(n_components, D))
        off = np.zeros(D) if offset is None else np.broadcast_to(np.asarray(offset, float), (D,)).copy()
        return Multisine(freq, amp, phase, off)

    @staticmethod
    def zero(D: int) -> "Multisine":
        return Multisine(np.zeros(1), np.zeros((1, D)), np.zeros((1, D)), np.zeros(D))

    @property
    def dim(self) -> int:
        return self.amp.shape[1]

    def _arg(self, t: ArrayLike) -> Array:
        t = np.asarray(t, dtype=float)
        return 2.0 * np.pi * t[:, None, None] * self.freq[None, :, None] + self.phase[None]

    def value(self, t: ArrayLike) -> Array:
        return self.offset + (self.amp * np.sin(self._arg(t))).sum(axis=1)

    def d1(self, t: ArrayLike) -> Array:
        w = 2.0 * np.pi * self.freq[:, None]
        return (self.amp * w * np.cos(self._arg(t))).sum(axis=1)

    def d2(self, t: ArrayLike) -> Array:
        w = 2.0 * np.pi * self.freq[:, None]
        return -(self.amp * w ** 2 * np.sin(self._arg(t))).sum(axis=1)

    def integral(self, t: ArrayLike) -> Array:
        """Antiderivative without the offset term, zero-mean: sum -amp/(2 pi f) cos(...) (f > 0 only)."""
        w = 2.0 * np.pi * np.maximum(self.freq, 1e-12)[:, None]
        return -(self.amp / w * np.cos(self._arg(t))).sum(axis=1)


def ar1_noise(rng: np.random.Generator, t: Array, tau_s: float, sigma: ArrayLike,
              shape: tuple[int, ...]) -> Array:
    """Stationary Ornstein-Uhlenbeck (continuous AR(1)) noise sampled at irregular times t: (F,).

    Correlation exp(-|dt| / tau_s); marginal std ``sigma`` (broadcast to ``shape``). Returns (F, *shape).
    """
    F = len(t)
    sigma = np.broadcast_to(np.asarray(sigma, dtype=float), shape)
    out = np.empty((F, *shape))
    eps = rng.standard_normal((F, *shape))
    out[0] = eps[0]
    if tau_s <= 0:
        return eps * sigma
    rho = np.exp(-np.diff(t) / tau_s)
    innov = np.sqrt(1.0 - rho ** 2)
    for k in range(1, F):
        out[k] = rho[k - 1] * out[k - 1] + innov[k - 1] * eps[k]
    return out * sigma


def burst_mask(rng: np.random.Generator, t: Array, fraction: float, mean_burst_s: float) -> Array:
    """Boolean keep-mask over times t: (N,) dropping ~``fraction`` of the time span in bursts.

    Bursts start as a Poisson process and last Exp(mean_burst_s); used for packet loss and missed frames.
    """
    keep = np.ones(len(t), dtype=bool)
    if fraction <= 0 or len(t) == 0:
        return keep
    span = float(t[-1] - t[0])
    n = rng.poisson(fraction * span / max(mean_burst_s, 1e-9))
    starts = rng.uniform(t[0], t[-1], size=n)
    lengths = rng.exponential(mean_burst_s, size=n)
    for s, L in zip(starts, lengths):
        keep &= ~((t >= s) & (t <= s + L))
    return keep


def jittered_times(rng: np.random.Generator, t0: float, t1: float, rate_hz: float, jitter_s: float) -> Array:
    """Sample times on [t0, t1] at a nominal rate with Gaussian jitter (clipped: strictly increasing)."""
    n = int(np.floor((t1 - t0) * rate_hz)) + 1
    t = t0 + np.arange(n) / rate_hz
    if jitter_s > 0:
        t = t + np.clip(rng.normal(0.0, jitter_s, n), -0.4 / rate_hz, 0.4 / rate_hz)
    return t


# ---------------------------------------------------------------------------------------------- SO(3)

def skew(v: Array) -> Array:
    """(..., 3) -> (..., 3, 3) with skew(a) @ b == cross(a, b)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(*v.shape[:-1], 3, 3)


def vee(S: Array) -> Array:
    """(..., 3, 3) -> (..., 3), inverse of :func:`skew` on the antisymmetric part."""
    return 0.5 * np.stack([S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0],
                           S[..., 1, 0] - S[..., 0, 1]], axis=-1)


def expmap(v: Array) -> Array:
    """(..., 3) rotation vector -> (..., 3, 3) (Rodrigues, Taylor branch near zero)."""
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    K = skew(v)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * K + b * (K @ K)


def right_jacobian(v: Array) -> Array:
    """(..., 3) -> (..., 3, 3) J_r with body angular velocity of exp(v) equal to J_r(v) @ dv/dt."""
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    K = skew(v)
    small = th < 1e-5
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0, (ths - np.sin(ths)) / ths ** 3)
    return np.eye(3) - a * K + b * (K @ K)


def rot_axis(axis: int, angle: Array) -> Array:
    """Elementary rotation about x (0), y (1) or z (2) by angle (...) -> (..., 3, 3)."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((*angle.shape, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def chain_rotation(axes: list, angles: list[Array], rates: list[Array]) -> tuple[Array, Array]:
    """R = A_1(a_1) A_2(a_2) ... A_k(a_k) and its body angular velocity w (vee(R^T dR/dt)), exactly.

    axes: entries are 0/1/2 (elementary rotation about that local axis, angle a_i with rate da_i/dt) or a
    fixed (3, 3) matrix (angle and rate ignored; pass None). angles/rates: (N,) arrays (or None for
    fixed entries). Returns R: (N, 3, 3), w: (N, 3) in the final frame.
    """
    N = next(len(a) for a in angles if a is not None)
    w = np.zeros((N, 3))
    # w_body = sum_i (A_{i+1} ... A_k)^T e_i da_i : accumulate from the right.
    tail = np.broadcast_to(np.eye(3), (N, 3, 3)).copy()
    for ax, a, da in reversed(list(zip(axes, angles, rates))):
        if isinstance(ax, (int, np.integer)):
            e = np.zeros(3)
            e[ax] = 1.0
            w = w + np.einsum("nji,j->ni", tail, e) * da[:, None]
            A = rot_axis(int(ax), a)
        else:
            A = np.broadcast_to(np.asarray(ax, float), (N, 3, 3))
        tail = A @ tail
    return tail, w
