"""IMU and phone measurement models, their learnable calibration, and its closed-form initialisation.

Conventions (TRIAL_FORMAT.md, paper eq. 4-7):

* attitude:  R_nn'(t) R_n's(t) R_sb  ~  R_nb(t)                 (eq. 4-5; v_s = R_sb v_b)
* IMU gyro:  w_s = R_sb w_b, w_b the segment angular velocity in segment axes (eq. 6)
* phone gyro: w_c = vee(R_nc^T dR_nc/dt) (eq. 7); the phone reports w_d = R_dc w_c
* clocks:    t_phone = t_imu + delta, one learned delta per clock, bounded by the manifest's bound_s

R_nn'(t) is kept a rotation about the vertical (the home frame is gravity-aligned; DESIGN §6: a full
3-D R_nn' absorbs video error into its tilt and triples the R_sb error). Its three SLERP knots at
t0, T/2, T are therefore three headings, interpolated linearly — which *is* SLERP between rotations
about a common axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from .home_model import knot_interval
from .rotations import matrix_to_quat, rot_z, rotvec_to_matrix, vee


#: seconds. A clock-offset bound wider than this is searched in closed form (estimate_clock_offset,
#: search_offset_by_orientation), then refined by the fit within +-REFINE_OFFSET_BOUND_S of the result.
WIDE_OFFSET_BOUND_S = 5.0
REFINE_OFFSET_BOUND_S = 0.5


class ImuCalibration(nn.Module):
    """Learnable calibration of M IMUs on C clocks.

    R_sb = R_sb0 exp([r]x)     (R_sb0 a buffer: identity or the closed-form solution; any rotation)
    R_nn'(t) = Rz(psi(t)), psi piecewise linear through the K knots at ``knot_times`` (3 up to 12.5 s:
    start, middle, end, the paper's; more for longer videos, data.heading_knot_times)
    delta_c = initial_c + bound_c tanh(z_c)
    """

    def __init__(self, names: list[str], segments: list[str], clocks: list[str],
                 clock_names: list[str], offset_initial: list[float], offset_bound: list[float],
                 knot_times: tuple[float, ...]):
        super().__init__()
        M = len(names)
        self.names, self.segments, self.clocks = list(names), list(segments), list(clocks)
        self.clock_names = list(clock_names)
        self.register_buffer("R_sb0", torch.eye(3).repeat(M, 1, 1))
        self.rsb = nn.Parameter(torch.zeros(M, 3))
        self.heading = nn.Parameter(torch.zeros(M, len(knot_times)))
        self.offset_z = nn.Parameter(torch.zeros(len(clock_names)))
        self.register_buffer("offset_initial", torch.tensor(offset_initial, dtype=torch.float32))
        self.register_buffer("offset_bound", torch.tensor(offset_bound, dtype=torch.float32))
        self.register_buffer("knot_times", torch.tensor(knot_times, dtype=torch.float32))
        self.clock_of = [self.clock_names.index(c) for c in clocks]

    def param_groups(self, o) -> list[dict]:
        """Adam groups of the calibration (R_sb + heading knots) and the clock offsets; their learning
        rates stay 0 until the sensors join the fit. ``o``: the optimiser config (offset_beta1)."""
        home = [self.tilt] if getattr(self, "tilt", None) is not None else []  # fit.home_model=full
        return [{"params": [self.rsb, self.heading, *home], "lr": 0.0, "betas": (0.9, 0.999), "weight_decay": 0.0,
                 "name": "calibration"},
                {"params": [self.offset_z], "lr": 0.0, "betas": (o.offset_beta1, 0.999), "weight_decay": 0.0,
                 "name": "time_offsets"}]

    def R_sb(self) -> Tensor:
        """(M, 3, 3) segment frame in sensor frame."""
        own = self.R_sb0 @ rotvec_to_matrix(self.rsb)
        tie = getattr(self, "tied_R_sb", None)  # pblfusion.session: R_sb shared by a session's trials
        return own if tie is None else tie(own)

    def delta(self) -> Tensor:
        """(C,) clock offsets, seconds (t_phone = t_imu + delta)."""
        return self.offset_initial + self.offset_bound * torch.tanh(self.offset_z)

    def psi(self, m: int | Tensor, t: Tensor) -> Tensor:
        """Heading of IMU m's home frame at phone times t (N,), radians (linear between knots).
        m: one IMU index, or (N,) long, one per time."""
        k = self.knot_times
        h = self.heading[m]
        if len(k) == 3:  # the paper's three knots (kept as written: identical arithmetic to earlier fits)
            h0, h1, h2 = h[..., 0], h[..., 1], h[..., 2]
            u1 = ((t - k[0]) / (k[1] - k[0])).clamp(0, 1)
            u2 = ((t - k[1]) / (k[2] - k[1])).clamp(0, 1)
            return torch.where(t < k[1], h0 + u1 * (h1 - h0), h1 + u2 * (h2 - h1))
        j, u = knot_interval(k, t)
        if h.dim() == 1:
            a, b = h[j], h[j + 1]
        else:
            a, b = h.gather(-1, j[:, None])[:, 0], h.gather(-1, (j + 1)[:, None])[:, 0]
        return a + u * (b - a)

    def _R_nn_prime_double(self, m: int, t: Tensor) -> Tensor:
        """R_nn' of IMU m at relative times t, in float64 (for calibration.yaml)."""
        k = self.knot_times.double()
        j, u = knot_interval(k, t.double())
        if getattr(self, "tilt", None) is not None:
            from .home_model import _slerp, knot_rotations
            K = knot_rotations(self.heading[m].double(), self.tilt[m].double())
            return _slerp(K[j], K[j + 1], u)
        h = self.heading[m].double()
        return rot_z(h[j] + u * (h[j + 1] - h[j]))

    def R_nn_prime(self, m: int | Tensor, t: Tensor) -> Tensor:
        if getattr(self, "tilt", None) is not None:     # fit.home_model=full (pblfusion.home_model)
            from .home_model import full_R_nn_prime
            return full_R_nn_prime(self.heading, self.tilt, self.knot_times, m, t)
        return rot_z(self.psi(m, t))

    @torch.no_grad()
    def set_initial(self, R_sb: Tensor | None = None, heading: Tensor | None = None,
                    delta: Tensor | None = None) -> None:
        """Re-centre the parametrisation on a closed-form solution (residual parameters reset)."""
        if R_sb is not None:
            self.R_sb0.copy_(R_sb)
            self.rsb.zero_()
        if heading is not None:
            self.heading.copy_(heading)
        if delta is not None:
            # a wide manifest bound (an hour between device clocks) is searched in closed form; the
            # gradient fit then refines within +-REFINE_OFFSET_BOUND_S of that result (inside the
            # manifest's interval): delta = initial + bound tanh(z) would otherwise move by seconds
            # per unit step of z
            wide = self.offset_bound > WIDE_OFFSET_BOUND_S
            if bool(wide.any()):
                lo, hi = self.offset_initial - self.offset_bound, self.offset_initial + self.offset_bound
                b = torch.where(wide, torch.full_like(self.offset_bound, REFINE_OFFSET_BOUND_S),
                                self.offset_bound)
                centre = torch.minimum(torch.maximum(delta.to(lo.dtype), lo + b), hi - b)
                self.offset_initial.copy_(torch.where(wide, centre, self.offset_initial))
                self.offset_bound.copy_(b)
            z = ((delta - self.offset_initial) / self.offset_bound).clamp(-0.999, 0.999)
            self.offset_z.copy_(torch.atanh(z))

    @torch.no_grad()
    def to_yaml_dict(self, R_nn_times: tuple[float, ...], clock_shift: dict | None = None) -> dict:
        """calibration.yaml's imus and clocks. R_nn_times: the knot times on the phone clock (absolute);
        clock_shift: per clock, the initial offset the fit folded into the IMU times (added back).
        ``R_nn_prime_wxyz`` is at start, middle and end (the format's three times); with more knots than
        three, every knot is added as ``R_nn_prime_knots_wxyz`` / ``R_nn_prime_knot_times_s``."""
        shift = clock_shift or {}
        R = self.R_sb().double()
        imus = []
        nk = len(self.knot_times)
        for m, (n, seg) in enumerate(zip(self.names, self.segments)):
            K = rot_z(self.heading[m].double())
            if getattr(self, "tilt", None) is not None:   # fit.home_model=full: the full knot rotations
                from .home_model import knot_rotations
                K = knot_rotations(self.heading[m].double(), self.tilt[m].double())
            L = getattr(self, "home_level", {}).get(n)     # a levelled home frame: back to the trial's own
            if L is not None:
                K = K @ torch.as_tensor(L, dtype=K.dtype)
            if nk == 3:
                qs, times = [matrix_to_quat(K[j]).tolist() for j in range(3)], [float(x) for x in R_nn_times]
            else:  # the format's start, middle, end from the fitted drift
                k = self.knot_times.double()
                t3 = torch.stack([k[0], 0.5 * (k[0] + k[-1]), k[-1]])
                K3 = self._R_nn_prime_double(m, t3)
                if L is not None:
                    K3 = K3 @ torch.as_tensor(L, dtype=K3.dtype)
                shift_t = float(R_nn_times[0]) - float(k[0])
                qs, times = [matrix_to_quat(K3[j]).tolist() for j in range(3)], [float(x) + shift_t for x in t3]
            entry = {"name": n, "segment": seg, "R_sb_wxyz": matrix_to_quat(R[m]).tolist(),
                     "R_nn_prime_wxyz": qs, "R_nn_prime_times_s": times}
            if nk != 3:
                entry["R_nn_prime_knots_wxyz"] = [matrix_to_quat(K[j]).tolist() for j in range(nk)]
                entry["R_nn_prime_knot_times_s"] = [float(x) for x in R_nn_times]
            imus.append(entry)
        d = self.delta().double().tolist()
        return {"imus": imus, "clocks": {c: {"offset_s": float(d[i]) + float(shift.get(c, 0.0))}
                                         for i, c in enumerate(self.clock_names)}}


def predict_imu_gyro(w_b: Tensor, R_sb: Tensor) -> Tensor:
    """w_s = R_sb w_b (paper eq. 6): (..., 3) segment angular velocity -> sensor axes."""
    return (R_sb @ w_b[..., None])[..., 0]


def predict_phone_gyro(R_nc: Tensor, dR_nc: Tensor) -> Tensor:
    """w_c = vee(R_nc^T dR_nc/dt) (paper eq. 7): camera angular velocity in camera axes, rad/s."""
    return vee(R_nc.transpose(-1, -2) @ dR_nc)


# ---------------------------------------------------------------------------------------------------
# Closed-form initialisation (DESIGN §6), numpy: cheap, run once when the calibration starts.
# ---------------------------------------------------------------------------------------------------

@dataclass
class OffsetEstimate:
    delta_s: float
    peak_correlation: float
    at_bound: bool

    @property
    def trustworthy(self) -> bool:
        return self.peak_correlation >= 0.7 and not self.at_bound


#: Most lags one offset search evaluates at its finest step; beyond, it searches coarse to fine (a clock
#: bound of 3700 s at 2 ms would be 3.7 million lags). Only lags at which the streams can overlap at all
#: are searched.
MAX_OFFSET_LAGS = 4001


def _lag_grid(initial_s: float, bound_s: float, step_s: float, lo: float, hi: float) -> np.ndarray:
    """initial - bound + k step (the search grid) restricted to [lo, hi], where the streams overlap."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
        return np.zeros(0)
    start = initial_s - bound_s
    n = int(math.floor(2 * bound_s / step_s + 0.5)) + 1
    k0 = max(int(math.ceil((lo - start) / step_s - 1e-9)), 0)
    k1 = min(int(math.floor((hi - start) / step_s + 1e-9)), n - 1)
    return start + np.arange(k0, k1 + 1) * step_s if k1 >= k0 else np.zeros(0)


def _min_inside(t_imu: np.ndarray, t_mod: np.ndarray, floor: int) -> int:
    """Samples of a stream that must fall inside the model's span for a lag to be scored: ``floor``, and
    half of what the best overlap could hold (a lag where the streams barely touch correlates
    spuriously well on a sliver)."""
    span_imu = float(t_imu[-1] - t_imu[0]) if len(t_imu) > 1 else 0.0
    frac = min(1.0, float(t_mod[-1] - t_mod[0]) / span_imu) if span_imu > 0 else 1.0
    return max(floor, int(0.5 * frac * len(t_imu)))


def _search(lags: np.ndarray, score, best) -> tuple[np.ndarray, np.ndarray]:
    """Scores of ``lags`` (ascending, uniform): all of them when few, else every stride-th lag and then
    every lag within two strides of the best coarse one. best: np.nanargmax or np.nanargmin."""
    if len(lags) <= MAX_OFFSET_LAGS:
        return lags, np.array([score(d) for d in lags])
    stride = int(math.ceil(len(lags) / (MAX_OFFSET_LAGS - 1)))
    coarse = np.arange(0, len(lags), stride)
    sc = np.array([score(d) for d in lags[coarse]])
    if np.all(np.isnan(sc)):
        return lags[coarse], sc
    b = coarse[int(best(sc))]
    fine = np.arange(max(b - 2 * stride, 0), min(b + 2 * stride, len(lags) - 1) + 1)
    fine = fine[fine % stride != 0]
    idx = np.concatenate([coarse, fine])
    sf = np.array([score(d) for d in lags[fine]])
    order = np.argsort(idx)
    return lags[idx[order]], np.concatenate([sc, sf])[order]


def estimate_clock_offset(curves: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                          initial_s: float, bound_s: float, step_s: float = 0.002) -> OffsetEstimate:
    """Clock offset from gyro norms, independent of R_sb.

    curves: per IMU on this clock, (t_imu (N,), |w_s| (N,), t_model (G,) phone clock, |w_b| (G,)) with
    the model's |w_b| from the video fit on a dense grid. The normalised cross-correlation curves of
    all IMUs on the clock are summed (a single slow segment alone can lock onto a wrong peak).
    Lags where no IMU has 20 samples inside the model's span are not scored; when no lag is, the
    estimate is the initial value with peak_correlation NaN (never trustworthy).
    """
    clean = []
    for t_imu, w_meas, t_mod, w_mod in curves:
        ok = np.isfinite(w_meas)
        if ok.sum() >= 20:
            clean.append((t_imu[ok], w_meas[ok], t_mod, w_mod, _min_inside(t_imu[ok], t_mod, 20)))
    lo = min((c[2][0] - c[0][-1] for c in clean), default=math.inf)
    hi = max((c[2][-1] - c[0][0] for c in clean), default=-math.inf)
    lags = _lag_grid(initial_s, bound_s, step_s, lo, hi)

    def score(d: float) -> float:
        total, valid = 0.0, False
        for t_imu, w_meas, t_mod, w_mod, need in clean:
            tp = t_imu + d
            inside = (tp >= t_mod[0]) & (tp <= t_mod[-1])
            if inside.sum() < need:
                total -= 1.0
                continue
            a = w_meas[inside]
            b = np.interp(tp[inside], t_mod, w_mod)
            a, b = a - a.mean(), b - b.mean()
            den = math.sqrt(float((a * a).sum() * (b * b).sum())) + 1e-12
            total += float((a * b).sum()) / den
            valid = True
        return total / max(len(curves), 1) if valid else math.nan

    lags, total = _search(lags, score, np.nanargmax)
    if lags.size == 0 or np.all(np.isnan(total)):
        return OffsetEstimate(float(initial_s), math.nan, False)
    i = int(np.nanargmax(total))
    at_bound = abs(abs(float(lags[i]) - initial_s) - bound_s) < 0.5 * step_s
    return OffsetEstimate(float(lags[i]), float(total[i]), at_bound)


def search_offset_by_orientation(R_grid: list[np.ndarray], t_grid: np.ndarray,
                                 streams: list[tuple[np.ndarray, np.ndarray]], initial_s: float,
                                 bound_s: float, step_s: float = 0.01, n_heading: int = 180,
                                 max_samples: int = 200, visible: list[np.ndarray] | None = None
                                 ) -> tuple[float, np.ndarray, np.ndarray]:
    """Clock offset by matching whole orientation sequences, jointly with R_sb and heading.

    For every lag on a grid, each IMU's measured R_n's(t) is compared with the model's segment
    orientation at t + lag through the best R_sb and heading (:func:`solve_sensor_rotation`, coarse
    heading grid); the lag with the smallest mean squared attitude misfit over the IMUs wins. Unlike
    the gyro norm, a 3-D orientation sequence within one stride is not self-similar, so this does not
    lock onto the wrong peak of a periodic gait (a stiff prosthetic knee made |w| of thigh and shank
    alike and the norm correlation pick the bound: 450 ms error, measured).

    R_grid: per IMU (G, 3, 3) model orientations on the phone-clock grid t_grid (G,) (uniform);
    streams: per IMU (t_imu (N,), R_n's (N, 3, 3)); visible: per IMU (G,) bool on t_grid, where the
    video actually constrains the segment (occluded or undetected frames carry no information about
    it and are left out). Returns the best lag (s), the lags and the scores (mean squared RMS angle,
    deg^2). Lags where no IMU has 10 usable samples are not scored (NaN); when none is, the best lag is
    the initial value (a 0.1 s trial must not report the search bound).
    """
    dt = (t_grid[-1] - t_grid[0]) / (len(t_grid) - 1)
    picked = []
    for t_imu, R_meas in streams:
        pick = np.linspace(0, len(t_imu) - 1, min(len(t_imu), max_samples)).astype(int)
        picked.append((t_imu[pick], R_meas[pick]))
    lo = min((t_grid[0] - t[-1] for t, _ in picked if len(t)), default=math.inf)
    hi = max((t_grid[-1] - t[0] for t, _ in picked if len(t)), default=-math.inf)
    lags = _lag_grid(initial_s, bound_s, step_s, lo, hi)

    def usable(m: int, lag: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mask of IMU m's picked samples that land inside the model's span, where the video shows the
        segment, at ``lag`` (a scalar, or an (L, 1) array of lags), and their grid indices."""
        tp = picked[m][0] + lag
        inside = (tp >= t_grid[0]) & (tp <= t_grid[-1])
        g = np.clip(np.round((tp - t_grid[0]) / dt).astype(int), 0, len(t_grid) - 1)
        if visible is not None:
            inside &= visible[m][g]
        return inside, g

    # a lag is scored for an IMU when it has half the usable samples of that IMU's best lag (a lag where
    # the streams barely touch matches spuriously well on a sliver). "Usable" includes the visibility:
    # with the segment occluded for half the trial, half the samples is all any lag can have (a bound on
    # the raw overlap alone left one IMU below it at almost every lag: 180 deg / 530 ms errors, measured)
    probe = lags[np.linspace(0, len(lags) - 1, min(len(lags), MAX_OFFSET_LAGS)).astype(int)] if len(lags) else lags
    need = [max(10, int(0.5 * usable(m, probe[:, None])[0].sum(1).max())) if len(probe) and len(t) else 10
            for m, (t, _) in enumerate(picked)]

    def score(lag: float) -> float:
        total, valid = 0.0, False
        for m, (R_mod, (t_imu, R_meas)) in enumerate(zip(R_grid, picked)):
            inside, g = usable(m, lag)
            if inside.sum() < need[m]:
                total += 1e6
                continue
            _, _, rms = solve_sensor_rotation(R_mod[g[inside]], R_meas[inside], n_heading=n_heading)
            total += rms * rms
            valid = True
        return total / max(len(R_grid), 1) if valid else math.nan

    lags, score_ = _search(lags, score, np.nanargmin)
    scored = ~np.isnan(score_)
    if not scored.any():
        return float(initial_s), np.array([float(initial_s)]), np.array([math.nan])
    lags, score_ = lags[scored], score_[scored]  # only lags that were scored are returned
    return float(lags[int(np.argmin(score_))]), lags, score_


def solve_sensor_rotation(R_nb: np.ndarray, R_nps: np.ndarray, n_heading: int = 720
                          ) -> tuple[np.ndarray, float, float]:
    """min over psi, R_sb of sum_t || R_nb(t) - Rz(psi) R_n's(t) R_sb ||_F^2.

    R_nb: (N, 3, 3) model segment orientations; R_nps: (N, 3, 3) measured R_n's at the same times.
    For fixed psi, R_sb is the orthogonal Procrustes solution of M = sum_t B_t^T A_t with
    B_t = Rz(psi) R_n's(t), A_t = R_nb(t); psi is grid-searched (n_heading tiny SVDs).
    Returns R_sb (3, 3), psi (rad) and the RMS angle (deg) of the fit.
    """
    psi = np.linspace(-np.pi, np.pi, n_heading, endpoint=False)
    c, s = np.cos(psi), np.sin(psi)
    Rz = np.zeros((n_heading, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    # M(psi) = sum_t R_n's(t)^T Rz(psi)^T R_nb(t) is linear in Rz: the sum over t once (81 numbers),
    # then one small contraction per psi (the three-operand einsum summed over t for every psi: ~50x slower)
    N = np.einsum("tji,tkl->jkil", R_nps, R_nb)
    M = np.einsum("pkj,jkil->pil", Rz, N)
    U, S, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    score = S[:, 0] + S[:, 1] + d * S[:, 2]
    p = int(np.argmax(score))
    D = np.diag([1.0, 1.0, d[p]])
    R_sb = U[p] @ D @ Vt[p]
    pred = Rz[p] @ R_nps @ R_sb
    cos = np.clip((np.einsum("tij,tij->t", pred, R_nb) - 1) / 2, -1, 1)
    rms = float(np.degrees(np.sqrt(np.mean(np.arccos(cos) ** 2))))
    return R_sb, float(psi[p]), rms
