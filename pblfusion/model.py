"""The forward model: trajectory + body + sensors -> predictions of every stream at any times.

:class:`FusionModel` holds every learnable quantity of one fit (trajectory, body scale, marker offsets,
IMU calibration) and predicts every measured stream (:meth:`FusionModel.predict`); the objective compares
the predictions with the measurements. Used by the fit (random samples every step), by the exporters
(whole recording) and by evaluation.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from .body import BodyModel
from .body.names import SCALE_NAMES
from .data import FitData
from .initial import initial_camera_rotation, initial_pose
from .sensors import ImuCalibration, predict_imu_gyro, predict_phone_gyro
from .streams import StreamKey, StreamKind
from .trajectory import PoseHead, Trajectory, build_trajectory


@dataclass
class StreamPrediction:
    """One stream's prediction at its samples.

    value: video -> model keypoints p_n (N, K, 3) m in the detected columns' order; phone_gyro -> w_c
        (N, 3) rad/s; phone_attitude -> R_nc (N, 3, 3); imu_attitude -> the model's segment R_nb
        (N, 3, 3); imu_gyro -> w_s (N, 3) rad/s (paper eq. 6).
    R_nc: video only, the camera orientation at the frames (for both video terms).
    measured: imu_attitude only, the sensor's reading mapped onto its segment R_nn'(t) R_n's R_sb
        (paper eq. 4), the quantity ``value`` is compared with.
    inside: IMU streams only, (N,) bool: the sample's phone time falls inside the video.
    """

    value: Tensor
    R_nc: Tensor | None = None
    measured: Tensor | None = None
    inside: Tensor | None = None


@dataclass
class Predictions:
    """:meth:`FusionModel.predict`'s result: one :class:`StreamPrediction` per requested stream."""

    streams: dict[StreamKey, StreamPrediction]

    def __getitem__(self, key: StreamKey) -> StreamPrediction:
        return self.streams[key]

    def __contains__(self, key: object) -> bool:
        return key in self.streams

    def __iter__(self) -> Iterator[StreamKey]:
        return iter(self.streams)

    def items(self):
        return self.streams.items()


@dataclass
class KinematicsCall:
    """One body-model call of a prediction (:meth:`FusionModel.predict_gather`): ``kind`` "keypoints"
    (video rows: q (N, 40) -> model keypoints (N, K, 3)) or "segments" (IMU rows: q and, in the rated
    pass, qd -> (R_nb (N, M, 3, 3), w_b (N, M, 3) | None) of ``segments``). ``model``'s body, scale and
    marker offsets; ``result`` is filled by :meth:`FusionModel.run_kinematics` or a batch of trials."""

    model: FusionModel
    kind: str
    q: Tensor
    qd: Tensor | None = None
    segments: tuple = ()
    result: object = None


@dataclass
class _Pass:
    cam_keys: list
    Rs: dict
    ws: dict
    video: dict = field(default_factory=dict)
    imu: KinematicsCall | None = None
    imu_keys: list = field(default_factory=list)
    which: Tensor | None = None
    sizes: list = field(default_factory=list)


@dataclass
class PredictPlan:
    """:meth:`FusionModel.predict_gather`'s result: the samples, the IMU rows' phone times, and per
    pass (plain, rated) the evaluated camera and the body-model calls to make."""

    samples: Mapping
    t_phone: dict
    passes: dict = field(default_factory=dict)

    @property
    def calls(self) -> list[KinematicsCall]:
        return [c for p in self.passes.values() for c in [*p.video.values(), *([p.imu] if p.imu else [])]]


class FusionModel(nn.Module):
    """Every learnable quantity of one fit, and predictions of every stream."""

    def __init__(self, body: BodyModel, data: FitData, trajectory_cfg: dict):
        super().__init__()
        self.body = body
        self.data = data
        R_nc0, self.camera_init = initial_camera_rotation(data)
        q0, self.pose_init = initial_pose(body, data, R_nc0)
        head = PoseHead(body.coordinate_ranges, q0, R_nc0, static_camera=data.static_camera)
        cfg = dict(trajectory_cfg)
        kind = cfg.pop("kind")
        kind = getattr(kind, "value", kind)  # a TrajectoryKind or its string
        self.trajectory: Trajectory = build_trajectory(kind, data.t0, data.t1, head, **cfg)
        self.log_scale = nn.Parameter(torch.zeros(len(SCALE_NAMES)))
        self.marker_offsets = nn.Parameter(torch.zeros(len(body.keypoint_names), 3))
        self._kp_identity = bool(torch.equal(data.kp_index, torch.arange(len(body.keypoint_names))))
        self.imu_segments = tuple(d.segment for d in data.imus)
        clocks = list(dict.fromkeys(d.clock for d in data.imus))
        self.calib = ImuCalibration([d.name for d in data.imus], list(self.imu_segments),
                                    [d.clock for d in data.imus], clocks,
                                    [data.clock_offsets[c][0] for c in clocks],
                                    [data.clock_offsets[c][1] for c in clocks], data.knot_times) \
            if data.imus else None

    def scale(self) -> Tensor:
        return torch.exp(self.log_scale)

    def param_groups(self, o) -> list[dict]:
        """Adam groups (paper §II.J): trajectory + body; IMU calibration and clock offsets, whose rates
        stay 0 until the sensors join (the fit sets them). ``o``: the optimiser config."""
        groups = [{"params": [*self.trajectory.parameters(), self.log_scale, self.marker_offsets],
                   "lr": o.lr0, "betas": (o.beta1, o.beta2), "weight_decay": o.weight_decay,
                   "name": "trajectory"}]
        if self.calib is not None:
            groups += self.calib.param_groups(o)
        return groups

    # ---- every stream at once -----------------------------------------------------------------------
    def predict(self, samples: Mapping[StreamKey, Tensor]) -> Predictions:
        """Predictions of every stream at the given sample indices (into that stream's rows of
        :class:`~pblfusion.data.FitData`).

        All streams share two trajectory evaluations (one plain, one with time derivatives) and one
        kinematics call per kind, so the op count per step does not grow with the number of IMUs
        (measured: benchmarks/bench_fit.py). Each evaluation computes the camera only at the rows of
        the streams that need it (video, phone) and the coordinates only at the rows that need them
        (video, IMUs): :meth:`~pblfusion.trajectory.Trajectory.evaluate`.

        Three stages (a batch of trials runs the middle one for all its trials at once,
        pblfusion.batch): :meth:`predict_gather` (trajectory, clocks; the body-model calls to make),
        :meth:`run_kinematics` (those calls), :meth:`predict_scatter` (the streams' predictions)."""
        plan = self.predict_gather(samples)
        self.run_kinematics(plan.calls)
        return self.predict_scatter(plan)

    def predict_gather(self, samples: Mapping[StreamKey, Tensor]) -> PredictPlan:
        """The trajectory evaluations of :meth:`predict` and the body-model calls still to be made."""
        d, traj = self.data, self.trajectory
        # per pass (plain, rated): the streams by what they need of the head; (key, phone times)
        need = {False: {"camera": [], "both": [], "coords": []}, True: {"camera": [], "both": [], "coords": []}}
        t_phone: dict[StreamKey, Tensor] = {}
        for key, i in samples.items():
            kind = key.kind
            if kind is StreamKind.VIDEO:
                t, role = d.t_video[i], "both"
            elif kind is StreamKind.PHONE_ATTITUDE:
                t, role = d.t_patt[i], "camera"
            elif kind is StreamKind.PHONE_GYRO:
                t, role = d.t_pgyro[i], "camera"
            else:
                imu = d.imus[key.imu]
                t_imu = imu.t_att[i] if kind is StreamKind.IMU_ATTITUDE else imu.t_gyro[i]
                t_phone[key] = self.imu_times(key.imu, t_imu)
                t, role = t_phone[key].clamp(d.t0, d.t1), "coords"
            need[kind.needs_rates][role].append((key, t))
        plan = PredictPlan(samples, t_phone)
        segs = tuple(dict.fromkeys(self.imu_segments))
        for rates, g in need.items():
            if not any(g.values()):
                continue
            cat = lambda rows: torch.cat([t for _, t in rows]) if rows else d.t_video[:0]
            cam_keys = [k for k, _ in g["camera"] + g["both"]]
            # the rated pass's camera rows are the phone gyro's: w_c only, no R_nc
            need_R = not rates or any(k.kind is not StreamKind.PHONE_GYRO for k in cam_keys)
            q, qd, R, w_c = traj.evaluate(cat(g["camera"]), cat(g["both"]), cat(g["coords"]), rates=rates,
                                          camera_rotation=need_R)
            q_keys = [k for k, _ in g["both"] + g["coords"]]
            cam_sizes = [len(t) for _, t in g["camera"] + g["both"]]
            q_sizes = [len(t) for _, t in g["both"] + g["coords"]]
            Rs = dict(zip(cam_keys, R.split(cam_sizes))) if R is not None else {}
            qs = dict(zip(q_keys, q.split(q_sizes)))
            ws = dict(zip(cam_keys, w_c.split(cam_sizes))) if rates else {}
            p = _Pass(cam_keys, Rs, ws)
            for key in cam_keys:
                if key.kind is StreamKind.VIDEO:
                    p.video[key] = KinematicsCall(self, "keypoints", qs[key])
            imu_keys = [k for k, _ in g["coords"]]
            if imu_keys:
                which = torch.cat([torch.full((len(qs[k]),), k.imu, dtype=torch.long) for k in imu_keys])
                n = len(which)  # the IMU rows are the last ones, in imu_keys' order
                p.imu_keys, p.which, p.sizes = imu_keys, which, [len(qs[k]) for k in imu_keys]
                p.imu = KinematicsCall(self, "segments", q[len(q) - n:], qd[len(qd) - n:] if rates else None, segs)
            plan.passes[rates] = p
        return plan

    def run_kinematics(self, calls: list[KinematicsCall]) -> None:
        """Make the body-model calls of one :class:`PredictPlan` (this model's scale and offsets)."""
        for c in calls:
            if c.kind == "keypoints":
                c.result = self.body(c.q, None, self.scale(), self.marker_offsets).keypoints
            else:
                c.result = self.body.segment_kinematics(c.q, c.segments, c.qd, self.scale())

    def predict_scatter(self, plan: PredictPlan) -> Predictions:
        """The streams' predictions from a :class:`PredictPlan` whose kinematics calls were made."""
        d, samples = self.data, plan.samples
        out: dict[StreamKey, StreamPrediction] = {}
        R_sb = None
        for rates, p in plan.passes.items():
            for key in p.cam_keys:
                if key.kind is StreamKind.VIDEO:
                    kp = p.video[key].result
                    if not self._kp_identity:  # detected columns in another order / a subset
                        kp = torch.index_select(kp, 1, d.kp_index)
                    out[key] = StreamPrediction(kp, R_nc=p.Rs[key])
                elif key.kind is StreamKind.PHONE_ATTITUDE:
                    out[key] = StreamPrediction(p.Rs[key])
                elif key.kind is StreamKind.PHONE_GYRO:
                    out[key] = StreamPrediction(p.ws[key])  # w_c = vee(R_nc^T dR_nc/dt) (eq. 7), exactly
            if p.imu is None:
                continue
            imu_keys, which, sizes = p.imu_keys, p.which, p.sizes
            R_all, w_all = p.imu.result
            if R_sb is None:
                R_sb = self.calib.R_sb()  # once for both passes
            if not rates:
                R_nb = self._own_segment(R_all, p.imu.segments, which)
                # every IMU's readings mapped onto its segment in one call (rows in imu_keys' order)
                tp_all = torch.cat([plan.t_phone[k] for k in imu_keys])
                R_nps = torch.cat([d.imus[k.imu].R_nps[samples[k]] for k in imu_keys])
                meas = self.imu_attitude_from_sensor(which, tp_all.clamp(d.t0, d.t1), R_nps, R_sb)
                for key, R_model, m in zip(imu_keys, R_nb.split(sizes), meas.split(sizes)):
                    tp = plan.t_phone[key]
                    out[key] = StreamPrediction(R_model, measured=m, inside=(tp >= d.t0) & (tp <= d.t1))
            else:
                w = predict_imu_gyro(self._own_segment(w_all, p.imu.segments, which), torch.index_select(R_sb, 0, which))
                for key, w_hat in zip(imu_keys, w.split(sizes)):
                    tp = plan.t_phone[key]
                    out[key] = StreamPrediction(w_hat, inside=(tp >= d.t0) & (tp <= d.t1))
        return Predictions(out)

    # ---- predictions ----------------------------------------------------------------------------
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
        return self._own_segment(R, segs, imu)

    def imu_gyros_from_q(self, q: Tensor, qd: Tensor, imu: Tensor) -> Tensor:
        """Predicted gyro w_s = R_sb w_b (N, 3) rad/s of each row's IMU (paper eq. 6)."""
        segs = tuple(dict.fromkeys(self.imu_segments))
        _, w = self.body.segment_kinematics(q, segs, qd, self.scale())
        return predict_imu_gyro(self._own_segment(w, segs, imu), self.calib.R_sb()[imu])

    def _own_segment(self, X: Tensor, segs: tuple[str, ...], imu: Tensor) -> Tensor:
        """Each row's own IMU segment of a per-segment result X (N, len(segs), ...) -> (N, ...)."""
        col = torch.tensor([segs.index(s) for s in self.imu_segments], device=imu.device)[imu]
        # one index_select of the flattened rows (its backward, index_add, is much faster on a CPU than
        # advanced indexing's accumulate-put)
        flat = X.reshape(X.shape[0] * X.shape[1], *X.shape[2:])
        return torch.index_select(flat, 0, torch.arange(len(imu), device=imu.device) * X.shape[1] + col)

    def imu_attitude_from_sensor(self, imu: Tensor, t_phone: Tensor, R_nps: Tensor,
                                 R_sb: Tensor | None = None) -> Tensor:
        """The sensor's reading mapped onto its segment in {n}: R_nn'(t) R_n's R_sb (paper eq. 4).
        ``R_sb``: the calibration's R_sb() when the caller already has it."""
        R_sb = self.calib.R_sb() if R_sb is None else R_sb
        return self.calib.R_nn_prime(imu, t_phone) @ R_nps @ torch.index_select(R_sb, 0, imu)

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
