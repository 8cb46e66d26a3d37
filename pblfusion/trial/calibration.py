"""Ground truth (simulated trials) and calibration.yaml: read, validate, write."""


from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pblfusion.body.names import (
    COORDINATE_NAMES,
)
from pblfusion.export import atomic_write
from pblfusion.plain import plain
from pblfusion.trial.checker import Checker, fmt_number
from pblfusion.trial.constants import (
    GROUND_TRUTH_DIR,
    PHONE_CLOCK,
    QUAT_COLUMNS,
    QUAT_NORM_TOL,
)
from pblfusion.trial.problems import Problem, TrialError
from pblfusion.trial.safe_yaml import YamlRefusal, load_yaml
from pblfusion.trial.schema import schema_problems
from pblfusion.trial.types import GroundTruth

# ======================================================================================================
# Ground truth and calibration
# ======================================================================================================


def validate_calibration(doc: Any, file: str = "calibration.yaml") -> list[Problem]:
    """Problems of a calibration document (schema, unit quaternions, increasing knot times)."""
    problems = schema_problems(doc, "calibration.schema.json", file)
    if not isinstance(doc, dict) or not isinstance(doc.get("imus"), list):
        return problems
    names = [e.get("name") for e in doc["imus"] if isinstance(e, dict)]
    for n in sorted({n for n in names if isinstance(n, str) and names.count(n) > 1}):
        problems.append(Problem(file, "imus", f"duplicate IMU name {n!r}"))
    for i, e in enumerate(doc["imus"]):
        if not isinstance(e, dict):
            continue
        quats = [("R_sb_wxyz", e.get("R_sb_wxyz"))]
        if isinstance(e.get("R_nn_prime_wxyz"), list):
            quats += [(f"R_nn_prime_wxyz[{j}]", q) for j, q in enumerate(e["R_nn_prime_wxyz"])]
        for key, q in quats:
            if isinstance(q, list) and len(q) == 4 and all(isinstance(v, (int, float)) for v in q):
                n = float(np.linalg.norm(q))
                if not abs(n - 1.0) <= QUAT_NORM_TOL:
                    problems.append(Problem(file, f"imus[{i}].{key}", f"quaternion {q} has norm {fmt_number(n)}; "
                                                                      f"must be unit norm (w, x, y, z)"))
        ts = e.get("R_nn_prime_times_s")
        if isinstance(ts, list) and len(ts) == 3 and all(isinstance(v, (int, float)) for v in ts):
            if not (ts[0] < ts[1] < ts[2]):
                problems.append(Problem(file, f"imus[{i}].R_nn_prime_times_s",
                                        f"knot times {ts} must be strictly increasing (start, middle, end)"))
    return problems


def load_calibration(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a calibration.yaml (ground truth or a fit's); raises TrialError."""
    path = Path(path)
    try:
        doc = load_yaml(path)
    except YamlRefusal as exc:
        raise TrialError(path.parent, [Problem(path.name, exc.where, exc.message)]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrialError(path.parent, [Problem(path.name, "(file)", f"cannot be read: {exc}")]) from None
    problems = validate_calibration(doc, path.name)
    if problems:
        raise TrialError(path.parent, problems)
    return doc


def write_calibration(path: str | os.PathLike, calibration: Mapping[str, Any]) -> Path:
    """Validate and write a calibration.yaml atomically (temp file + rename). Numpy values are fine."""
    path = Path(path)
    doc = plain(dict(calibration))
    problems = validate_calibration(doc, path.name)
    if problems:
        raise TrialError(path.parent, problems)

    def dump(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None)

    return atomic_write(path, dump)


def load_ground_truth(path: str | os.PathLike) -> GroundTruth:
    """Read ``ground_truth/`` of a simulated trial (path: the trial dir or its ground_truth dir)."""
    d = Path(path)
    if (d / GROUND_TRUTH_DIR).is_dir():
        d = d / GROUND_TRUTH_DIR
    chk = Checker(d)
    gt_file = lambda n: f"{GROUND_TRUTH_DIR}/{n}"  # noqa: E731
    angles = camera = None
    calibration: dict[str, Any] = {}
    if not (d / "angles.csv").is_file():
        chk.error(gt_file("angles.csv"), "(file)", f"required file not found in {d}")
    else:
        angles = chk.read_csv(gt_file("angles.csv"), d / "angles.csv", None, PHONE_CLOCK,
                              allowed=COORDINATE_NAMES)
        if angles is not None:
            missing = [c for c in COORDINATE_NAMES if c not in angles.columns]
            if missing:
                chk.error(gt_file("angles.csv"), ",".join(missing),
                          f"missing {len(missing)} of the 40 model coordinates: {missing}")
    if not (d / "calibration.yaml").is_file():
        chk.error(gt_file("calibration.yaml"), "(file)", f"required file not found in {d}")
    else:
        try:
            calibration = load_calibration(d / "calibration.yaml")
        except TrialError as exc:
            chk.problems += [dataclasses.replace(p, file=gt_file(p.file)) for p in exc.problems]
    if (d / "camera_orientation.csv").is_file():
        camera = chk.read_csv(gt_file("camera_orientation.csv"), d / "camera_orientation.csv",
                              QUAT_COLUMNS, PHONE_CLOCK)
    if chk.problems:
        raise TrialError(d.parent, chk.problems)
    assert angles is not None
    return GroundTruth(angles=angles, calibration=calibration, camera_orientation=camera)
