"""Structured config schema of ``python -m pblfusion.fit`` (one dataclass per Hydra config group).

Registered in Hydra's ConfigStore as ``fit_schema``; ``conf/fit.yaml`` and the group files in
``conf/`` choose values, so a mistyped key fails at start-up, not after a long fit. Every choice field is an
``Enum``: a mistyped choice (``fit.mode=fusoin``) fails when Hydra composes the config. The defaults here
equal the values in ``conf/`` (a test composes the config and compares); their sources are documented
where the values are chosen (the YAML files).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from .streams import Term


class _Choice(str, Enum):
    """A choice field; str() is its value, so interpolations such as the study's run directories
    (``${fit.mode}_${experiment.name}``) read ``fusion_none``, not ``FitMode.fusion_Experiment.none``."""

    def __str__(self) -> str:
        return self.value


class FitMode(_Choice):
    video = "video"      # keypoints + reprojection + phone gyro/attitude
    fusion = "fusion"    # + the IMUs


class HomeModel(_Choice):
    heading = "heading"  # R_nn'(t) = Rz(psi(t)), psi piecewise linear through three knots
    full = "full"        # SLERP between three learned full rotations (paper; pblfusion.home_model)


class TrajectoryKind(_Choice):
    spline = "spline"
    mlp = "mlp"


class Robust(_Choice):
    squared = "squared"  # r^2
    huber = "huber"      # r^2/2 inside delta, delta (r - delta/2) outside
    cauchy = "cauchy"    # delta^2/2 log(1 + (r/delta)^2)


class AnnealKind(_Choice):
    constant = "constant"
    linear = "linear"
    cosine = "cosine"
    step = "step"


class CalibInit(_Choice):
    closed_form = "closed_form"   # DESIGN §6
    none = "none"                 # start from identity


class SessionFit(_Choice):
    joint = "joint"        # a session's trials share body scale, marker offsets and R_sb per sensor set
    separate = "separate"  # every trial alone (still one process), one after another
    batch = "batch"        # every trial alone, all optimised together in one loop (pblfusion/batch.py)


class Experiment(_Choice):
    none = "none"
    occlusion = "occlusion"


@dataclass
class TrialConfig:
    dir: Optional[str] = None      # trial directory; None = root/name, or the bundled sample trial
    name: str = "sample"
    root: Optional[str] = None     # directory of trials: the trial is root/name (sweeps over trial.name)
    dirs: List[str] = field(default_factory=list)  # several trials in one process (pblfusion.session)


@dataclass
class AutoStop:
    """fit.steps=auto (pblfusion/fit.py, docs/decisions.md P5-P6): the schedules (calibration start,
    annealing, learning rates) are fractions of ``length`` steps, with their own calibration start and
    annealing fractions (``calib_start``, ``anneal_start``, ``anneal_end``; null keeps optim's / anneal's); from the step where the sensors are at
    full weight (max(optim.calib_start, anneal.end) x length) an exponential moving average (time
    constant ``ema_steps``) of every data term is kept; every ``check_every`` steps the relative change
    of each average over the last ``window`` steps is taken, and the fit stops once every term's is below
    ``tol`` at ``patience`` consecutive checks (or at fit.max_steps)."""

    length: int = 1000
    calib_start: Optional[float] = 0.3   # replace optim.calib_start / anneal.start / anneal.end with
    anneal_start: Optional[float] = 0.3  # steps=auto (fractions of length); null: use those
    anneal_end: Optional[float] = 0.45
    ema_steps: int = 50
    window: int = 100
    check_every: int = 25
    tol: float = 0.05
    patience: int = 2


@dataclass
class FitSection:
    mode: FitMode = FitMode.fusion
    steps: Any = "auto"            # "auto": stop by the plateau rule (AutoStop), at most max_steps; or an int
    max_steps: int = 3000          # fit.steps=auto: the most steps
    auto: "AutoStop" = field(default_factory=lambda: AutoStop())
    samples_per_stream: int = 500  # per 10 s of video (data.samples_per_step), at most samples_max
    samples_max: int = 1000
    heading_knot_s: float = 5.0    # about this many s between R_nn' heading knots (3 knots up to 12.5 s)
    resume: bool = False
    skip_if_done: bool = True      # a run dir whose summary.json says "ok" is not fitted again
    checkpoint_every: int = 250
    checkpoint_every_s: float = 60.0  # wall seconds between checkpoints (0: off); see preempt.py
    threads: int = 2
    progress: bool = True
    residual_chunk: int = 2048
    warmup_steps: int = 150
    warmup_lr: float = 1e-2
    home_model: HomeModel = HomeModel.heading  # R_nn' heading-only, or SLERP of three full rotations
    session: SessionFit = SessionFit.joint     # with trial.dirs: how a session's trials are fitted
    save_video_phase: bool = False  # fit.mode=video: write video_phase.pt at the sensors' start step
    start_from: Optional[str] = None  # fit.mode=fusion: a video fit's video_phase.pt to start from


@dataclass
class TrajectoryConfig:
    kind: TrajectoryKind = TrajectoryKind.spline
    knot_dt_s: float = 0.05        # spline
    width: int = 128               # mlp
    depth: int = 3
    n_freq: int = 12
    max_freq_hz: float = 8.0


@dataclass
class TermConfig:
    weight: float = 1.0
    robust: Robust = Robust.squared
    delta: float = 0.0             # huber / cauchy scale, in the residual's unit (cm, px, deg, deg/s)


def _term(weight: float, robust: Robust = Robust.squared, delta: float = 0.0):
    return field(default_factory=lambda: TermConfig(weight, robust, delta))


@dataclass
class LossConfig:
    keypoint: TermConfig = _term(1.0, Robust.huber, 10.0)
    keypoint_hip_centred: TermConfig = _term(0.17, Robust.huber, 25.0)  # replaces keypoint for mediapipe_33
    reprojection: TermConfig = _term(0.05, Robust.huber, 20.0)
    phone_gyro: TermConfig = _term(0.05)
    phone_attitude: TermConfig = _term(0.1)
    imu_attitude: TermConfig = _term(0.5)
    imu_gyro: TermConfig = _term(0.001)
    marker_offsets: TermConfig = _term(100.0)
    scale_prior: TermConfig = _term(0.1)


@dataclass
class AnnealConfig:
    kind: AnnealKind = AnnealKind.cosine
    start: float = 0.5             # fraction of the fit
    end: float = 0.75
    terms: List[Term] = field(default_factory=lambda: [Term.imu_attitude, Term.imu_gyro])


@dataclass
class OptimConfig:
    lr0: float = 1e-2
    lr1: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.8
    weight_decay: float = 1e-5
    calib_start: float = 0.5       # fraction of the fit at which the sensor calibration starts
    calib_lr: float = 3e-3
    restart_lr: float = 1e-2       # trajectory lr when the sensors join (0: no restart)
    calib_init: CalibInit = CalibInit.closed_form
    offset_lr: float = 1e-3
    offset_beta1: float = 0.85


@dataclass
class ExperimentConfig:
    name: Experiment = Experiment.none
    occlusion_fraction: float = 0.5


@dataclass
class FitConfig:
    trial: TrialConfig = field(default_factory=TrialConfig)
    fit: FitSection = field(default_factory=FitSection)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    anneal: AnnealConfig = field(default_factory=AnnealConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    seed: int = 0


def register() -> None:
    cs = ConfigStore.instance()
    cs.store(name="fit_schema", node=FitConfig)


__all__ = ["FitConfig", "AutoStop", "register", "MISSING", "FitMode", "HomeModel", "TrajectoryKind", "Robust",
           "AnnealKind", "CalibInit", "Experiment", "TermConfig", "LossConfig", "SessionFit"]
