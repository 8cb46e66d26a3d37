"""A MeTRAbs-like monocular keypoint detector applied to the true keypoints in the camera frame.

What it does to the truth (camera frame {c}: x right, y down, z = depth along the optical axis):

1. *Difficulty* d_k(t) per keypoint and frame: a class factor (hands/feet worse than the trunk), a
   far-side factor (keypoints deeper than the body's median depth, i.e. the occluded side, up to
   ``1 + far_gain``), a factor for keypoints outside the image, a per-trial video quality (log-normal) and
   a slow plus a per-frame log-normal fluctuation. The simulated MeTRAbs std over augmentations is
   ``std = base_std_mm * d`` and the confidence the paper's sigmoid of it (paper II.D: half maximum 30 mm,
   width 10 mm): ``c = 1 / (1 + exp((std - 30) / 10))``. The errors below scale with d, so the confidence
   is informative, as it is for the real detector.
2. *3D error*: Ornstein-Uhlenbeck (AR(1)) noise with correlation time ``tau_s`` per keypoint, per segment
   (shared by the keypoints of one segment) and for the whole body, plus a white per-frame part; every
   term ``depth_factor`` times larger along z than across the image.
3. *Depth scale*: the whole skeleton is scaled about the camera centre by s(t) = s0 (1 + slow), s0 ~
   N(1, depth_scale_sd) per trial (monocular scale ambiguity). Scaling about the camera centre leaves the
   projection unchanged, as it is for the real detector.
4. *Left/right leg swaps*: Poisson events (``swap_rate_per_s``), each a run of frames in which the left and
   right leg keypoints (femur, tibia, talus, calcn, toes) exchange places; confidence unchanged.
5. *Missed frames*: bursts of frames with NaN keypoints and confidence 0.
6. *2D*: the noisy 3D keypoints projected through the camera (``cv2.projectPoints``) plus white and
   correlated pixel noise.

Magnitudes (defaults in ``conf/simulate.yaml``) are set so that what a good fit cannot absorb matches the
paper's Table I residuals (0.7 cm mean-centred 3D, ~5 px 2D) while the total error is larger (DESIGN §7).
"""

from __future__ import annotations

import numpy as np

from pblfusion.body.names import KEYPOINT_NAMES, KEYPOINT_SEGMENT, SEGMENT_NAMES

from .camera import Intrinsics, project
from .signals import Array, ar1_noise, burst_mask

LEG_SEGMENTS = ("femur", "tibia", "talus", "calcn", "toes")
#: per-segment difficulty factor (extremities are detected worse than the trunk; MeTRAbs/BML-MoVi errors)
SEGMENT_DIFFICULTY = {"hand": 1.4, "toes": 1.3, "calcn": 1.25, "talus": 1.15, "radius": 1.15,
                      "ulna": 1.1, "head": 0.9, "pelvis": 0.95, "torso": 0.95}


def swap_index() -> Array:
    """(87,) permutation exchanging the left and right leg keypoints (segments femur..toes)."""
    idx = np.arange(len(KEYPOINT_NAMES))
    pos = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
    for i, n in enumerate(KEYPOINT_NAMES):
        seg = KEYPOINT_SEGMENT[n]
        base, _, side = seg.rpartition("_")
        if base in LEG_SEGMENTS and side in ("l", "r"):
            other = ("r" if n[0] == "l" else "l") + n[1:]
            assert n[0] == side and other in pos, n
            idx[i] = pos[other]
    return idx


def keypoint_class_factor() -> Array:
    f = np.ones(len(KEYPOINT_NAMES))
    for i, n in enumerate(KEYPOINT_NAMES):
        base = KEYPOINT_SEGMENT[n].rpartition("_")[0] or KEYPOINT_SEGMENT[n]
        f[i] = SEGMENT_DIFFICULTY.get(base, 1.0)
    return f


def confidence_from_std(std_mm: Array, half_max_mm: float = 30.0, width_mm: float = 10.0) -> Array:
    """Paper II.D: sigmoid with half maximum at 30 mm and width 10 mm (confidence falls as std grows)."""
    return 1.0 / (1.0 + np.exp((std_mm - half_max_mm) / width_mm))


def detect(p_c: Array, t: Array, intr: Intrinsics, cfg, noise_scale: float,
           rng: np.random.Generator) -> tuple[Array, Array, Array, dict]:
    """Noisy detections of the true keypoints.

    p_c: (F, 87, 3) true keypoints, camera frame, metres; t: (F,) frame times, s.
    Returns keypoints_3d (F, 87, 3) m, keypoints_2d (F, 87, 2) px, confidence (F, 87), info (the drawn
    per-trial quantities: depth scale, swapped and missed frames).
    """
    F, K, _ = p_c.shape
    ns = float(noise_scale)
    seg_of_kp = np.array([SEGMENT_NAMES.index(KEYPOINT_SEGMENT[n]) for n in KEYPOINT_NAMES])

    # 1. difficulty and confidence ------------------------------------------------------------------
    depth_rel = p_c[..., 2] - np.median(p_c[..., 2], axis=1, keepdims=True)
    far = 1.0 + cfg.far_gain * np.clip(depth_rel / cfg.far_scale_m, 0.0, 1.0)
    uv_true = project(p_c, intr)
    outside = ((uv_true[..., 0] < 0) | (uv_true[..., 0] > intr.width) | (uv_true[..., 1] < 0)
               | (uv_true[..., 1] > intr.height))
    quality = np.exp(cfg.quality_sd * rng.standard_normal())
    slow = np.exp(ar1_noise(rng, t, cfg.difficulty_tau_s, cfg.difficulty_slow_sd, (K,)))
    white = np.exp(cfg.difficulty_white_sd * rng.standard_normal((F, K)))
    d = (keypoint_class_factor()[None] * far * np.where(outside, cfg.outside_factor, 1.0)
         * quality * slow * white)
    std_mm = cfg.base_std_mm * d
    conf = confidence_from_std(std_mm, cfg.confidence_half_max_mm, cfg.confidence_width_mm)

    # 2. correlated 3D error ------------------------------------------------------------------------
    axis = np.array([1.0, 1.0, cfg.depth_factor])
    e = ar1_noise(rng, t, cfg.tau_s, cfg.keypoint_sd_m * axis, (K, 3))
    e += cfg.white_sd_m * axis * rng.standard_normal((F, K, 3))
    e += ar1_noise(rng, t, cfg.tau_s, cfg.segment_sd_m * axis, (len(SEGMENT_NAMES), 3))[:, seg_of_kp]
    e *= d[..., None]
    e += ar1_noise(rng, t, cfg.tau_s, cfg.body_sd_m * axis, (1, 3))
    p = p_c + ns * e

    # 3. depth scale about the camera centre -------------------------------------------------------
    s0 = 1.0 + ns * cfg.depth_scale_sd * rng.standard_normal()
    s_t = s0 * (1.0 + ns * ar1_noise(rng, t, cfg.depth_scale_tau_s, cfg.depth_scale_wander, ()))
    p = p * s_t[:, None, None]

    # 4. left/right leg swaps -----------------------------------------------------------------------
    swapped = np.zeros(F, bool)
    n_swaps = rng.poisson(ns * cfg.swap_rate_per_s * max(t[-1] - t[0], 0.0)) if F else 0
    lo, hi = cfg.swap_frames
    for start in rng.integers(0, max(F, 1), size=n_swaps):
        swapped[start:start + int(rng.integers(lo, hi + 1))] = True
    perm = swap_index()
    p[swapped] = p[swapped][:, perm]

    # 5. 2D = projection of the noisy 3D + pixel noise ----------------------------------------------
    uv = project(p, intr)
    uv += ns * (cfg.pixel_sd_px * rng.standard_normal((F, K, 2))
                + ar1_noise(rng, t, cfg.tau_s, cfg.pixel_corr_sd_px, (K, 2)))

    # 6. missed frames (present, NaN, confidence 0) and single missed keypoints --------------------
    keep = burst_mask(rng, t, ns * cfg.missed_frame_fraction, cfg.missed_burst_s)
    miss_kp = rng.uniform(size=(F, K)) < ns * cfg.missed_keypoint_prob
    missing = ~keep[:, None] | miss_kp
    p[missing] = np.nan
    uv[missing] = np.nan
    conf = np.where(missing, 0.0, conf)
    info = {"depth_scale": float(s0), "video_quality": float(quality),
            "swapped_frames": np.flatnonzero(swapped).tolist(),
            "missed_frames": np.flatnonzero(~keep).tolist(),
            "missed_keypoints": int(miss_kp.sum()),
            "median_std_mm": float(np.median(std_mm)), "median_confidence": float(np.median(conf[~missing]))
            if (~missing).any() else 0.0}
    return p, uv, conf, info
