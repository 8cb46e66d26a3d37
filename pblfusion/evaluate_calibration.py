"""Calibration errors of a fit against a simulated trial's ground_truth/calibration.yaml.

Evaluation only: the fit never reads ground truth. R_sb is compared as a rotation angle (it is
independent of the global frame's heading); the home-frame heading and clock offsets are compared
directly (the phone attitude fixes the global frame's heading, as in the simulator).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .trial import Trial, load_ground_truth


def _angle_deg(qa, qb) -> float:
    Ra = Rotation.from_quat(np.asarray(qa, dtype=float), scalar_first=True)
    Rb = Rotation.from_quat(np.asarray(qb, dtype=float), scalar_first=True)
    return float(np.degrees((Ra.inv() * Rb).magnitude()))


def calibration_errors(trial: Trial, fitted: dict) -> dict:
    gt = load_ground_truth(trial.dir).calibration
    out: dict = {"imus": {}, "clocks": {}}
    fit_imus = {i["name"]: i for i in fitted.get("imus", [])}
    for imu in gt.get("imus", []):
        f = fit_imus.get(imu["name"])
        if f is None:
            continue
        heading = []
        for qt, qf in zip(imu["R_nn_prime_wxyz"], f["R_nn_prime_wxyz"]):
            d = _angle_deg(qt, qf)
            heading.append(d)
        out["imus"][imu["name"]] = {"R_sb_deg": _angle_deg(imu["R_sb_wxyz"], f["R_sb_wxyz"]),
                                     "heading_deg": float(np.mean(heading))}
    for clock, v in gt.get("clocks", {}).items():
        if clock in fitted.get("clocks", {}):
            out["clocks"][clock] = {"offset_error_ms": 1e3 * (fitted["clocks"][clock]["offset_s"] - v["offset_s"])}
    if "body" in gt and "scale" in gt["body"]:
        out["scale_error"] = [float(a - b) for a, b in zip(fitted["body"]["scale"], gt["body"]["scale"])]
    return out


__all__ = ["calibration_errors"]
