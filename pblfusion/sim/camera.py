"""A handheld phone camera following (or panning after) the walker; its gyroscope and attitude.

The camera pose is analytic in time: position = smoothed walker track (a least-squares cubic spline of
the pelvis path, knots every ``track_smoothing_s``) minus a follow distance, plus the operator's own
walking bob and slow wander; orientation = a look-at of the walker (yaw about {n} z, pitch about the camera
x axis) plus tracking error, a roll of the hand, hand bob and physiological tremor:

    R_nc = Rz(yaw) R0 Rx(pitch) Rz(roll) Rx(tx) Ry(ty) Rz(tz)

with R0 the level camera looking along {n} x (OpenCV axes: x right, y down, z forward). The body angular
velocity w_c = vee(R_nc^T dR_nc/dt) is computed exactly from the chain (``signals.chain_rotation``).

Phone axes {d}: Android sensor axes of a phone held in portrait (x right across the screen, y up along
it, z out of the screen); the rear camera looks along -z_d, image right = +x_d, image down = -y_d, so the
nominal ``R_dc = diag(1, -1, -1)`` (180 deg about x), plus an optional small unknown misalignment.
"""

from __future__ import annotations


import cv2
import numpy as np
from scipy.interpolate import make_lsq_spline
from scipy.spatial.transform import Rotation

from ..trial import Camera
from .signals import Array, Multisine, chain_rotation, expmap

#: Level camera looking along {n} x: columns are the camera axes in {n} (x_c = -y_n, y_c = -z_n, z_c = x_n).
R0_NC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
#: Portrait phone, rear camera, Android sensor axes: camera axes in device axes.
R_DC_PORTRAIT = np.diag([1.0, -1.0, -1.0])


#: The simulator's intrinsics are the trial format's own camera model (one class: pblfusion.trial.Camera).
Intrinsics = Camera


def project(p_c: Array, intr: Intrinsics) -> Array:
    """(..., 3) points in the camera frame (metres) -> (..., 2) pixels via ``cv2.projectPoints`` (float64)."""
    shp = p_c.shape[:-1]
    pts = np.ascontiguousarray(p_c.reshape(-1, 3), dtype=np.float64)
    ok = np.isfinite(pts).all(axis=1)
    out = np.full((pts.shape[0], 2), np.nan)
    if ok.any():
        uv, _ = cv2.projectPoints(pts[ok], np.zeros(3), np.zeros(3), intr.K,
                                  np.asarray(intr.distortion, dtype=np.float64))
        out[ok] = uv.reshape(-1, 2)
    return out.reshape(*shp, 2)


class WalkerTrack:
    """Smooth horizontal path of the walker: LSQ cubic spline of the pelvis (x, y) in {n}."""

    def __init__(self, t: Array, xy: Array, knot_spacing_s: float):
        t0, t1 = float(t[0]), float(t[-1])
        n_int = max(1, int(np.floor((t1 - t0) / knot_spacing_s)))
        inner = np.linspace(t0, t1, n_int + 1)[1:-1]
        knots = np.r_[[t0] * 4, inner, [t1] * 4]
        self.spline = make_lsq_spline(t, xy, knots, k=3)
        d = self.spline(t1) - self.spline(t0)
        self.direction = d / max(np.linalg.norm(d), 1e-9)  # overall walking direction (unit, {n} xy)
        self.t_range = (t0, t1)

    def __call__(self, t: Array, nu: int = 0) -> Array:
        return self.spline(t, nu)


class HandheldCamera:
    """Pose of the phone camera over time: ``evaluate(t) -> (R_nc (N,3,3), w_c (N,3), p_n (N,3))``."""

    def __init__(self, cfg, track: WalkerTrack, rng: np.random.Generator):
        self.cfg = cfg
        self.track = track
        u = track.direction
        self.u = np.array([u[0], u[1]])
        self.left = np.array([-u[1], u[0]])
        if cfg.side not in ("left", "right", "random"):
            raise ValueError(f"camera.side must be left, right or random, got {cfg.side!r}")
        # +1: the operator keeps to the walker's left, -1: right
        sides = {"left": 1.0, "right": -1.0}
        self.side = float(rng.choice([-1.0, 1.0])) if cfg.side == "random" else sides[cfg.side]
        self.mode = cfg.mode
        if self.mode not in ("follow", "pan"):
            raise ValueError(f"camera.mode must be 'follow' or 'pan', got {self.mode!r}")
        self.height = cfg.height_m[0] + cfg.height_m[1] * rng.standard_normal()
        self.distance = rng.uniform(*cfg.follow_distance_m)
        self.lateral = rng.uniform(*cfg.lateral_offset_m)
        self.pan_distance = rng.uniform(*cfg.pan_distance_m)
        f_bob = rng.uniform(*cfg.hand_bob_hz)
        self.f_bob = f_bob
        bw = 0.1
        # operator's walk: vertical bob at step frequency, lateral at stride frequency (half)
        self.bob_z = Multisine.random(rng, cfg.bob_vertical_m, (f_bob - bw, f_bob + bw), 4)
        self.bob_lat = Multisine.random(rng, cfg.bob_lateral_m, (0.5 * f_bob - bw, 0.5 * f_bob + bw), 4)
        self.wander = Multisine.random(rng, cfg.wander_m, (0.03, 0.4), 8)                    # (x, y) later
        self.wander_y = Multisine.random(rng, cfg.wander_m, (0.03, 0.4), 8)
        self.aim = Multisine.random(rng, np.deg2rad([cfg.aim_error_deg] * 2), (0.05, 0.6), 10)  # yaw, pitch
        self.roll0 = np.deg2rad(cfg.roll_deg * rng.standard_normal())
        self.roll = Multisine.random(rng, np.deg2rad(cfg.roll_wander_deg), (0.05, 0.5), 8)
        self.bob_rot = Multisine.random(rng, np.deg2rad([cfg.bob_rotation_deg] * 2),
                                        (f_bob - bw, f_bob + bw), 4)
        self.tremor = Multisine.random(rng, np.deg2rad([cfg.tremor_deg] * 3), tuple(cfg.tremor_hz), 16)
        self.t_mid = 0.5 * (track.t_range[0] + track.t_range[1])

    def position(self, t: Array) -> tuple[Array, Array]:
        """Camera centre p_n (N, 3) and its velocity (N, 3)."""
        t = np.asarray(t, float)
        wx, dwx = self.wander.value(t)[:, 0], self.wander.d1(t)[:, 0]
        wy, dwy = self.wander_y.value(t)[:, 0], self.wander_y.d1(t)[:, 0]
        bl, dbl = self.bob_lat.value(t)[:, 0], self.bob_lat.d1(t)[:, 0]
        if self.mode == "follow":
            base = self.track(t) - self.distance * self.u + self.side * self.lateral * self.left
            dbase = self.track(t, 1)
        else:
            c0 = self.track(np.array([self.t_mid]))[0] + self.side * self.pan_distance * self.left
            base = np.broadcast_to(c0, (len(t), 2))
            dbase = np.zeros((len(t), 2))
        xy = base + wx[:, None] * self.u + wy[:, None] * self.left + bl[:, None] * self.left
        dxy = dbase + dwx[:, None] * self.u + dwy[:, None] * self.left + dbl[:, None] * self.left
        z = self.height + self.bob_z.value(t)[:, 0]
        dz = self.bob_z.d1(t)[:, 0]
        return np.c_[xy, z], np.c_[dxy, dz]

    def evaluate(self, t: Array) -> tuple[Array, Array, Array]:
        t = np.asarray(t, float)
        p, dp = self.position(t)
        A = self.track(t)
        dA = self.track(t, 1)
        dx, dy = A[:, 0] - p[:, 0], A[:, 1] - p[:, 1]
        ddx, ddy = dA[:, 0] - dp[:, 0], dA[:, 1] - dp[:, 1]
        dzz, ddzz = self.cfg.aim_height_m - p[:, 2], -dp[:, 2]
        h2 = dx ** 2 + dy ** 2
        h = np.sqrt(h2)
        yaw = np.unwrap(np.arctan2(dy, dx))
        dyaw = (dx * ddy - dy * ddx) / h2
        dh = (dx * ddx + dy * ddy) / h
        pitch = np.arctan2(dzz, h)
        dpitch = (h * ddzz - dzz * dh) / (h2 + dzz ** 2)
        ae, dae = self.aim.value(t), self.aim.d1(t)
        br, dbr = self.bob_rot.value(t), self.bob_rot.d1(t)
        rl, drl = self.roll.value(t)[:, 0], self.roll.d1(t)[:, 0]
        tr, dtr = self.tremor.value(t), self.tremor.d1(t)
        R, w = chain_rotation(
            [2, R0_NC, 0, 2, 0, 1, 2],
            [yaw + ae[:, 0], None, pitch + ae[:, 1] + br[:, 0], self.roll0 + rl + br[:, 1],
             tr[:, 0], tr[:, 1], tr[:, 2]],
            [dyaw + dae[:, 0], None, dpitch + dae[:, 1] + dbr[:, 0], drl + dbr[:, 1],
             dtr[:, 0], dtr[:, 1], dtr[:, 2]])
        return R, w, p


def phone_device_rotation(misalignment_deg: float, rng: np.random.Generator) -> tuple[Array, Array]:
    """(R_dc nominal (written to trial.yaml), R_dc true = nominal with an unknown misalignment of
    ``misalignment_deg`` RMS angle)."""
    mis = np.deg2rad(misalignment_deg) * rng.standard_normal(3) / np.sqrt(3.0)
    return R_DC_PORTRAIT.copy(), R_DC_PORTRAIT @ expmap(mis)


def phone_streams(R_nc: Array, w_c: Array, R_dc: Array, cfg, noise_scale: float,
                  rng: np.random.Generator, t: Array) -> tuple[Array, Array, dict]:
    """Phone gyro w_d = R_dc w_c + bias + white noise (N, 3), and attitude quaternions (N, 4) wxyz of
    R_nd = R_nc R_dc^T with a slow and a white orientation error, both in {n}. Returns (gyro, quat, info)."""
    N = len(t)
    bias = noise_scale * cfg.gyro_bias_rad_s * rng.standard_normal(3)
    gyro = w_c @ R_dc.T + bias + noise_scale * cfg.gyro_noise_rad_s * rng.standard_normal((N, 3))
    R_nd = R_nc @ R_dc.T
    slow = Multisine.random(rng, noise_scale * np.deg2rad(cfg.attitude_slow_deg) * np.ones(3), (0.02, 0.3), 8)
    err = slow.value(t) + noise_scale * np.deg2rad(cfg.attitude_noise_deg) * rng.standard_normal((N, 3))
    R_meas = expmap(err) @ R_nd
    q = Rotation.from_matrix(R_meas).as_quat(scalar_first=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return gyro, q, {"gyro_bias_rad_s": bias.tolist()}
