"""An OpenSim ``.mot`` motion file as the simulator's motion source.

Format (OpenSim Storage): header lines up to ``endheader`` (``inDegrees=yes|no`` among them), then a
tab/space separated row of column labels starting with ``time``, then numbers. Coordinates the file lacks
are 0; columns that are not model coordinates are ignored (listed in ``MotMotion.ignored``). The motion is
a C2 cubic spline per coordinate (scipy ``CubicSpline``, not-a-knot), so q and qdot (its exact derivative)
exist at any time inside the file's range.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from pblfusion.body.names import COORDINATE_NAMES, TRANSLATION_COORDINATES

from .signals import Array


def read_mot(path: str | Path) -> tuple[Array, dict[str, Array], bool]:
    """Read a .mot/.sto file -> (time (N,), {column: values (N,)}, in_degrees).

    Raises ValueError naming the file and line on a malformed file.
    """
    path = Path(path)
    lines = path.read_text().splitlines()
    in_degrees = True  # OpenSim's default when the header does not say
    end = None
    for i, line in enumerate(lines):
        s = line.strip()
        low = s.lower().replace(" ", "")
        if low.startswith("indegrees="):
            in_degrees = low.split("=", 1)[1].startswith("y")
        if low == "endheader":
            end = i
            break
    if end is None:
        raise ValueError(f"{path}: no 'endheader' line; not an OpenSim .mot/.sto file")
    try:
        labels = lines[end + 1].split()
    except IndexError:
        raise ValueError(f"{path}: no column labels after 'endheader' (line {end + 2})") from None
    if not labels or labels[0].lower() != "time":
        raise ValueError(f"{path}: line {end + 2}: first column must be 'time', got {labels[:1]}")
    rows = [ln.split() for ln in lines[end + 2:] if ln.strip()]
    try:
        data = np.array(rows, dtype=float)
    except ValueError as e:
        raise ValueError(f"{path}: non-numeric data after line {end + 2}: {e}") from None
    if data.ndim != 2 or data.shape[1] != len(labels):
        n = data.shape[-1] if data.ndim == 2 else "?"
        raise ValueError(f"{path}: {len(labels)} column labels but rows of {n} values")
    t = data[:, 0]
    if np.any(np.diff(t) <= 0):
        bad = np.flatnonzero(np.diff(t) <= 0)[:5] + end + 3
        raise ValueError(f"{path}: time not strictly increasing at lines {bad.tolist()}")
    return t, {lab: data[:, j] for j, lab in enumerate(labels) if j > 0}, in_degrees


class MotMotion:
    """Motion from a .mot file: ``evaluate(t) -> (q, qdot)`` (N, 40) model order, radians / metres."""

    def __init__(self, path: str | Path, time_shift_s: float = 0.0):
        t, cols, in_degrees = read_mot(path)
        self.path = Path(path)
        self.in_degrees = in_degrees
        self.ignored = sorted(set(cols) - set(COORDINATE_NAMES))
        self.missing = [n for n in COORDINATE_NAMES if n not in cols]
        if self.ignored:
            warnings.warn(f"{path}: ignoring columns that are not model coordinates: {self.ignored}")
        Q = np.zeros((len(t), len(COORDINATE_NAMES)))
        for j, n in enumerate(COORDINATE_NAMES):
            if n in cols:
                v = cols[n]
                Q[:, j] = np.deg2rad(v) if (in_degrees and n not in TRANSLATION_COORDINATES) else v
        self.t = t + time_shift_s
        self.spline = CubicSpline(self.t, Q, axis=0)
        self.t_range = (float(self.t[0]), float(self.t[-1]))

    def evaluate(self, t: Array) -> tuple[Array, Array]:
        t = np.asarray(t, float)
        lo, hi = self.t_range
        if t.size and (t.min() < lo - 1e-9 or t.max() > hi + 1e-9):
            raise ValueError(f"{self.path}: motion asked at t in [{t.min():.3f}, {t.max():.3f}] s, "
                             f"outside the file's range [{lo:.3f}, {hi:.3f}] s")
        return self.spline(t), self.spline(t, 1)

    def q(self, t: Array) -> Array:
        return self.evaluate(t)[0]

    def qdot(self, t: Array) -> Array:
        return self.evaluate(t)[1]


def write_mot(path: str | Path, t: Array, q: Array, names=COORDINATE_NAMES, in_degrees: bool = True,
              name: str = "motion") -> None:
    """Write q (N, C) (radians / metres) as an OpenSim .mot (used by tests and for exporting truth)."""
    q = np.array(q, float)
    if in_degrees:
        for j, n in enumerate(names):
            if n not in TRANSLATION_COORDINATES:
                q[:, j] = np.rad2deg(q[:, j])
    header = [name, "version=1", f"nRows={len(t)}", f"nColumns={len(names) + 1}",
              f"inDegrees={'yes' if in_degrees else 'no'}", "endheader", "\t".join(("time", *names))]
    body = ["\t".join(f"{v:.10g}" for v in (ti, *row)) for ti, row in zip(t, q)]
    Path(path).write_text("\n".join(header + body) + "\n")
