"""The forward model: trajectory + body + sensors -> predictions of every stream at any times.

Used by the fit (random samples every step), by the exporters (whole recording) and by evaluation.
:func:`prepare_data` turns a validated :class:`~pblfusion.trial.Trial` into tensors once; the
:class:`FusionModel` holds every learnable parameter (trajectory, body scale, marker offsets, IMU
calibration).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from .body import BodyModel
from .body.names import COORDINATE_NAMES, KEYPOINT_NAMES, KEYPOINT_SEGMENT
from .rotations import quat_to_matrix
from .sensors import ImuCalibration, predict_imu_gyro, predict_phone_gyro
from .trajectory import PoseHead, Trajectory, build_trajectory
from .trial import Trial

LEG_SEGMENTS = ("femur", "tibia", "talus", "calcn", "toes")


@dataclass
class ImuData:
    name: str
    segment: str
    clock: str
    t_att: Tensor | None = None     # (N,) imu clock
    R_nps: Tensor | None = None     # (N, 3, 3) measured R_n's
    t_gyro: Tensor | None = None    # (N,) imu clock
    w_s: Tensor | None = None       # (N, 3) rad/s


@dataclass
class FitData:
    """A trial as tensors (float32), NaN rows removed, occlusion applied."""

    t0: float
    t1: float
    t_video: Tensor                 # (F,) phone clock
    kp_index: Tensor                # (K,) long: model keypoint index of each detected keypoint column
    kp3d: Tensor                    # (F, K, 3) camera frame, metres, NaN -> 0
    kp2d: Tensor                    # (F, K, 2) px, NaN -> 0
    conf: Tensor                    # (F, K) confidence, 0 where missing or occluded
    camera: dict                    # fx, fy, cx, cy, distortion (tensor)
    t_pgyro: Tensor | None = None   # (N,) phone clock
    w_c: Tensor | None = None       # (N, 3) phone gyro in camera axes
    t_patt: Tensor | None = None
    R_nc_meas: Tensor | None = None  # (N, 3, 3) phone attitude as camera orientation R_nd R_dc
    imus: list[ImuData] = field(default_factory=list)
    occlusion_window: tuple[float, float] | None = None
    clock_offsets: dict = field(default_factory=dict)  # clock -> (initial_s, bound_s) from trial.yaml

    @property
    def knot_times(self) -> tuple[float, float, float]:
        return (self.t0, 0.5 * (self.t0 + self.t1), self.t1)


def occlusion_window(trial: Trial, fraction: float = 0.5) -> tuple[float, float]:
    """The middle ``fraction`` of the recording (paper §II.K: "the middle half")."""
    T = trial.t1 - trial.t0
    a = trial.t0 + 0.5 * (1 - fraction) * T
    return (a, a + fraction * T)


def sensor_side(trial: Trial) -> str | None:
    sides = {imu.segment.rsplit("_", 1)[1] for imu in trial.imus
             if imu.segment.rsplit("_", 1)[0] in LEG_SEGMENTS}
    return sides.pop() if len(sides) == 1 else None


def prepare_data(trial: Trial, use_imus: bool, occlusion: tuple[float, float] | None = None,
                 occlusion_side: str | None = None) -> FitData:
    v = trial.video
    f32 = torch.float32
    kp3d = torch.tensor(np.nan_to_num(v.keypoints_3d, nan=0.0), dtype=f32)
    kp2d = torch.tensor(np.nan_to_num(v.keypoints_2d, nan=0.0), dtype=f32)
    conf = torch.tensor(np.where(v.detected, v.confidence, 0.0), dtype=f32)
    if occlusion is not None:
        side = occlusion_side or "r"
        hide = [i for i, n in enumerate(v.names)
                if KEYPOINT_SEGMENT[n] in {f"{b}_{side}" for b in LEG_SEGMENTS}]
        frames = (v.time >= occlusion[0]) & (v.time <= occlusion[1])
        conf[np.ix_(frames, hide)] = 0.0
    cam = trial.camera
    data = FitData(
        t0=trial.t0, t1=trial.t1, t_video=torch.tensor(v.time, dtype=torch.float64).to(f32),
        kp_index=torch.tensor(v.keypoint_indices), kp3d=kp3d, kp2d=kp2d, conf=conf,
        camera={"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
                "distortion": torch.tensor(cam.distortion, dtype=f32)},
        occlusion_window=occlusion)
    R_dc = torch.tensor(trial.phone.R_dc, dtype=f32)
    if trial.phone.gyro is not None:
        g = trial.phone.gyro
        ok = g.complete
        data.t_pgyro = torch.tensor(g.time[ok], dtype=f32)
        data.w_c = torch.tensor(g.values[ok], dtype=f32) @ R_dc   # w_c = R_dc^T w_d (row vectors)
    if trial.phone.attitude is not None:
        a = trial.phone.attitude
        ok = a.complete
        data.t_patt = torch.tensor(a.time[ok], dtype=f32)
        data.R_nc_meas = quat_to_matrix(torch.tensor(a.values[ok], dtype=torch.float64)).to(f32) @ R_dc
    if use_imus:
        for imu in trial.imus:
            d = ImuData(imu.name, imu.segment, imu.clock)
            if imu.orientation is not None:
                ok = imu.orientation.complete
                d.t_att = torch.tensor(imu.orientation.time[ok], dtype=f32)
                d.R_nps = quat_to_matrix(torch.tensor(imu.orientation.values[ok])).to(f32)
            if imu.gyro is not None:
                ok = imu.gyro.complete
                d.t_gyro = torch.tensor(imu.gyro.time[ok], dtype=f32)
                d.w_s = torch.tensor(imu.gyro.values[ok], dtype=f32)
            if d.t_att is not None or d.t_gyro is not None:
                data.imus.append(d)
        for clock in dict.fromkeys(d.clock for d in data.imus):
            off = trial.offset(clock)
            data.clock_offsets[clock] = (float(off.initial_s), max(float(off.bound_s), 1e-3))
    return data


def segment_visibility(data: FitData, segment: str, min_fraction: float = 0.5) -> Tensor:
    """(F,) bool: video frames in which the keypoints that pin ``segment``'s orientation — those on the
    segment and on its child segments (the knee's keypoints for the femur, the ankle's for the tibia) —
    are mostly detected (confidence > 0, which also excludes occlusion). Frames where no such keypoint
    exists in the trial count as visible."""
    from .body.build_mjcf import joints

    kids = {j.child for j in joints() if j.parent == segment}
    names = [KEYPOINT_NAMES[i] for i in data.kp_index.tolist()]
    cols = [c for c, n in enumerate(names) if KEYPOINT_SEGMENT[n] == segment or KEYPOINT_SEGMENT[n] in kids]
    if not cols:
        return torch.ones(len(data.t_video), dtype=torch.bool)
    return (data.conf[:, cols] > 0).float().mean(-1) >= min_fraction


def _mean_rotation(R: Tensor) -> Tensor:
    """Chordal L2 mean of rotations (N, 3, 3): projection of the arithmetic mean onto SO(3)."""
    U, _, Vt = torch.linalg.svd(R.double().mean(0))
    D = torch.eye(3, dtype=torch.float64)
    D[2, 2] = torch.sign(torch.det(U @ Vt))
    return (U @ D @ Vt).float()


def initial_camera_rotation(data: FitData) -> tuple[Tensor, str]:
    """R_nc0: the median-like (chordal mean) phone attitude, else a level camera looking along +x.

    Without attitude the camera's absolute orientation is unobservable (DESIGN §5, gauge): the fit then
    starts from an upright, level camera; joint angles do not depend on this choice.
    """
    if data.R_nc_meas is not None and len(data.R_nc_meas):
        return _mean_rotation(data.R_nc_meas), "phone attitude (chordal mean)"
    # camera z (optical axis) = world +x, camera x (right) = world -y, camera y (down) = world -z
    R = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return R, "level camera (no phone attitude: gauge pinned upright)"


def initial_pose(body: BodyModel, data: FitData, R_nc0: Tensor, default_depth_m: float = 1.5) -> tuple[Tensor, str]:
    """Standing zero pose with the pelvis where the detector puts it.

    The pelvis origin is placed at the median detected pelvis keypoint ('pelv', else the mean of the
    detected keypoints), rotated into {n} by R_nc0; without any detection, ``default_depth_m`` in
    front of the camera (the lab's initialisation: 1.5 m). The heading comes from the detected hips.
    """
    q = body.neutral_pose(torch.float32).clone()
    names = [KEYPOINT_NAMES[i] for i in data.kp_index.tolist()]
    valid = data.conf > 0
    src = "default depth"
    if "pelv" in names and bool(valid[:, names.index("pelv")].any()):
        j = names.index("pelv")
        p_c = data.kp3d[valid[:, j], j].median(0).values
        src = "median detected pelvis"
    elif bool(valid.any()):
        p_c = (data.kp3d * valid[..., None]).sum((0, 1)) / valid.sum()
        src = "mean of detected keypoints"
    else:
        p_c = torch.tensor([0.0, 0.0, default_depth_m])
    p_n = R_nc0 @ p_c
    C = {n: i for i, n in enumerate(COORDINATE_NAMES)}
    # OpenSim ground axes in {n}: x -> x, y (up) -> z, z -> -y
    q[C["pelvis_tx"]], q[C["pelvis_ty"]], q[C["pelvis_tz"]] = p_n[0], p_n[2], -p_n[1]
    psi = median_heading(data, R_nc0[None].expand(len(data.t_video), 3, 3))
    if psi is not None:
        q[C["pelvis_rotation"]] = psi
        src += ", heading from the detected hips"
    return q, src


def median_heading(data: FitData, R_nc: Tensor) -> float | None:
    """Pelvis heading (pelvis_rotation, rad) from the detected hip centres: the pelvis' right axis in
    {n} at heading psi is (sin psi, -cos psi, 0), so psi = atan2(r_x, -r_y) with r = rhip - lhip."""
    names = [KEYPOINT_NAMES[i] for i in data.kp_index.tolist()]
    if "rhip" not in names or "lhip" not in names:
        return None
    a, b = names.index("rhip"), names.index("lhip")
    ok = (data.conf[:, a] > 0) & (data.conf[:, b] > 0)
    if not bool(ok.any()):
        return None
    r = (R_nc[ok] @ (data.kp3d[ok, a] - data.kp3d[ok, b])[..., None])[..., 0]
    h = r[:, :2] / r[:, :2].norm(dim=-1, keepdim=True).clamp_min(1e-9)
    m = h.mean(0)  # circular mean of the right-axis direction
    return float(torch.atan2(m[0], -m[1]))


def camera_targets(data: FitData, R_nc0: Tensor) -> tuple[Tensor, str]:
    """A first guess of R_nc at every video frame: the phone attitude (SLERP), else the phone gyro
    integrated from R_nc0, else R_nc0. Used only to warm-start the trajectory."""
    from scipy.spatial.transform import Rotation, Slerp

    t = data.t_video.double().numpy()
    if data.R_nc_meas is not None and len(data.R_nc_meas) > 1:
        ta = data.t_patt.double().numpy()
        sl = Slerp(ta, Rotation.from_matrix(data.R_nc_meas.double().numpy()))
        R = sl(np.clip(t, ta[0], ta[-1])).as_matrix()
        return torch.tensor(R, dtype=torch.float32), "phone attitude"
    if data.w_c is not None and len(data.w_c) > 1:
        tg = data.t_pgyro.double().numpy()
        w = data.w_c.double().numpy()
        Rs = [Rotation.from_matrix(R_nc0.double().numpy())]
        for k in range(len(tg) - 1):  # R_nc(t + dt) = R_nc(t) exp(w_c dt)  (w_c in camera axes)
            Rs.append(Rs[-1] * Rotation.from_rotvec(w[k] * (tg[k + 1] - tg[k])))
        sl = Slerp(tg, Rotation.concatenate(Rs))
        # anchor the integration at the middle of the video rather than its start
        R = sl(np.clip(t, tg[0], tg[-1])).as_matrix()
        return torch.tensor(R, dtype=torch.float32), "phone gyro integrated"
    return R_nc0[None].expand(len(t), 3, 3).clone(), "constant"


def pelvis_targets(data: FitData, R_nc: Tensor) -> tuple[Tensor, Tensor] | None:
    """(valid (F,), pelvis origin target (F, 3) in OpenSim ground axes) from the detected pelvis."""
    names = [KEYPOINT_NAMES[i] for i in data.kp_index.tolist()]
    if "pelv" not in names:
        return None
    j = names.index("pelv")
    ok = data.conf[:, j] > 0
    p_n = (R_nc @ data.kp3d[:, j, :, None])[..., 0]
    return ok, torch.stack([p_n[:, 0], p_n[:, 2], -p_n[:, 1]], dim=-1)


class FusionModel(nn.Module):
    """Every learnable quantity of one fit, and predictions of every stream."""

    def __init__(self, body: BodyModel, data: FitData, trajectory_cfg: dict):
        super().__init__()
        self.body = body
        R_nc0, self.camera_init = initial_camera_rotation(data)
        q0, self.pose_init = initial_pose(body, data, R_nc0)
        head = PoseHead(body.coordinate_ranges, q0, R_nc0)
        cfg = dict(trajectory_cfg)
        kind = cfg.pop("kind")
        self.trajectory: Trajectory = build_trajectory(kind, data.t0, data.t1, head, **cfg)
        self.log_scale = nn.Parameter(torch.zeros(8))
        self.marker_offsets = nn.Parameter(torch.zeros(87, 3))
        self.imu_segments = tuple(d.segment for d in data.imus)
        clocks = list(dict.fromkeys(d.clock for d in data.imus))
        self.calib = ImuCalibration([d.name for d in data.imus], list(self.imu_segments),
                                    [d.clock for d in data.imus], clocks,
                                    [data.clock_offsets[c][0] for c in clocks],
                                    [data.clock_offsets[c][1] for c in clocks], data.knot_times) \
            if data.imus else None

    def scale(self) -> Tensor:
        return torch.exp(self.log_scale)

    # ---- predictions ----------------------------------------------------------------------------
    def keypoints(self, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Model keypoints p_n (N, 87, 3), R_nc (N, 3, 3) and q (N, 40) at phone times t."""
        q, R_nc = self.trajectory(t)
        kin = self.body(q, None, self.scale(), self.marker_offsets)
        return kin.keypoints, R_nc, q

    def camera(self, t: Tensor, rates: bool) -> tuple[Tensor, Tensor | None]:
        """R_nc (N, 3, 3) and, with ``rates``, the phone gyro prediction w_c (N, 3)."""
        if not rates:
            return self.trajectory(t)[1], None
        _, _, R, Rd = self.trajectory.with_rates(t)
        return R, predict_phone_gyro(R, Rd)

    def imu_times(self, m: int, t_imu: Tensor) -> Tensor:
        """IMU clock -> phone clock: t_phone = t_imu + delta."""
        return t_imu + self.calib.delta()[self.calib.clock_of[m]]

    # IMU predictions from already evaluated coordinates, for any mix of IMUs (one row each): the fit
    # evaluates the trajectory once for all streams and calls these; the per-IMU helpers below too.
    def imu_orientations_from_q(self, q: Tensor, imu: Tensor) -> Tensor:
        """Model R_nb (N, 3, 3) of each row's IMU segment. q: (N, 40); imu: (N,) long IMU index."""
        segs = tuple(dict.fromkeys(self.imu_segments))
        R, _ = self.body.segment_kinematics(q, segs, None, self.scale())
        col = torch.tensor([segs.index(s) for s in self.imu_segments])[imu]
        return R[torch.arange(len(imu)), col]

    def imu_gyros_from_q(self, q: Tensor, qd: Tensor, imu: Tensor) -> Tensor:
        """Predicted gyro w_s = R_sb w_b (N, 3) rad/s of each row's IMU (paper eq. 6)."""
        segs = tuple(dict.fromkeys(self.imu_segments))
        _, w = self.body.segment_kinematics(q, segs, qd, self.scale())
        col = torch.tensor([segs.index(s) for s in self.imu_segments])[imu]
        return predict_imu_gyro(w[torch.arange(len(imu)), col], self.calib.R_sb()[imu])

    def imu_attitude_from_sensor(self, imu: Tensor, t_phone: Tensor, R_nps: Tensor) -> Tensor:
        """The sensor's reading mapped onto its segment in {n}: R_nn'(t) R_n's R_sb (paper eq. 4)."""
        return self.calib.R_nn_prime(imu, t_phone) @ R_nps @ self.calib.R_sb()[imu]

    def segment_orientation(self, m: int, t_phone: Tensor) -> Tensor:
        """Model R_nb (N, 3, 3) of IMU m's segment at phone times."""
        q, _ = self.trajectory(t_phone)
        return self.imu_orientations_from_q(q, torch.full((len(t_phone),), m, dtype=torch.long))

    def imu_gyro(self, m: int, t_phone: Tensor) -> Tensor:
        """Predicted w_s (N, 3) rad/s of IMU m at phone times."""
        q, qd, _, _ = self.trajectory.with_rates(t_phone)
        return self.imu_gyros_from_q(q, qd, torch.full((len(t_phone),), m, dtype=torch.long))

    @torch.no_grad()
    def coordinates(self, t: Tensor, chunk: int = 4096) -> Tensor:
        """q (N, 40) at phone times t (no grad)."""
        return torch.cat([self.trajectory(t[i:i + chunk])[0] for i in range(0, len(t), chunk)])
