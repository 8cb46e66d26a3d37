"""Accuracy over a simulated cohort: agreement with the reference and recovered calibration.

    python benchmarks/accuracy.py [--study runs/study]      # reuse (or first run) python -m pblfusion.study

Reads every fit of the study (video and fusion, no occlusion) and prints median (IQR) of the
sensor-side hip and knee MAE, MAE-MA and Pearson r per mode, the share of trials where fusion beats
video on knee MAE-MA, and the recovered R_sb angle error and clock-offset error (against the
simulator's ground truth, read only here), with the targets of the fit issue beside them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np


def med_iqr(x) -> str:
    x = np.asarray([v for v in x if v is not None and np.isfinite(v)], dtype=float)
    if not len(x):
        return "-"
    q1, q2, q3 = np.percentile(x, [25, 50, 75])
    return f"{q2:.2f} ({q3 - q1:.2f})"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--study", type=Path, default=Path("runs/study"))
    ap.add_argument("--per-population", type=int, default=4)
    a = ap.parse_args()
    fits = a.study / "fits"
    if not fits.exists():
        subprocess.run([sys.executable, "-m", "pblfusion.study", "--out", str(a.study), "--per-population",
                        str(a.per_population), "--experiments", "none"], check=True)
    rows = {}
    for s in sorted(fits.glob("*/*/summary.json")):
        summ = json.loads(s.read_text())
        if summ["status"] != "ok" or summ["experiment"] != "none":
            continue
        met = json.loads((s.parent / "metrics.json").read_text())
        cal_p = s.parent / "calibration_errors.json"
        cal = json.loads(cal_p.read_text()) if cal_p.exists() else {}
        rows[(summ["trial_id"], summ["mode"])] = (summ, met, cal)
    trials = sorted({t for t, _ in rows})
    print(f"{len(trials)} trials ({', '.join(sorted({rows[k][0]['population'] for k in rows}))}), "
          f"{len(rows)} fits from {fits}")
    print(f"{'mode':<8} {'hip MAE':>13} {'knee MAE':>13} {'hip MAE-MA':>13} {'knee MAE-MA':>13} {'hip r':>13} {'knee r':>13}")
    per_mode = {}
    for mode in ("video", "fusion"):
        vals = {k: [] for k in ("hm", "km", "hma", "kma", "hr", "kr")}
        for t in trials:
            if (t, mode) not in rows:
                continue
            _, met, _ = rows[(t, mode)]
            side = met.get("sensor_side") or "r"
            h, k = met["whole"][f"hip_flexion_{side}"], met["whole"][f"knee_angle_{side}"]
            vals["hm"].append(h["mae_deg"]), vals["km"].append(k["mae_deg"])
            vals["hma"].append(h["mae_ma_deg"]), vals["kma"].append(k["mae_ma_deg"])
            vals["hr"].append(h["pearson_r"]), vals["kr"].append(k["pearson_r"])
        per_mode[mode] = vals
        print(f"{mode:<8} " + " ".join(f"{med_iqr(vals[c]):>13}" for c in ("hm", "km", "hma", "kma", "hr", "kr")))
    both = [t for t in trials if (t, "video") in rows and (t, "fusion") in rows]
    better = 0
    for t in both:
        side = rows[(t, "fusion")][1].get("sensor_side") or "r"
        f = rows[(t, "fusion")][1]["whole"][f"knee_angle_{side}"]["mae_ma_deg"]
        v = rows[(t, "video")][1]["whole"][f"knee_angle_{side}"]["mae_ma_deg"]
        better += f < v
    rsb, off = [], []
    for t in trials:
        if (t, "fusion") in rows:
            cal = rows[(t, "fusion")][2]
            rsb += [e["R_sb_deg"] for e in cal.get("imus", {}).values()]
            off += [abs(e["offset_error_ms"]) for e in cal.get("clocks", {}).values()]
    fk = np.median(per_mode["fusion"]["kma"]) if per_mode["fusion"]["kma"] else float("nan")
    vk = np.median(per_mode["video"]["kma"]) if per_mode["video"]["kma"] else float("nan")
    fh = np.median(per_mode["fusion"]["hma"]) if per_mode["fusion"]["hma"] else float("nan")
    print(f"fusion beats video on knee MAE-MA in {better}/{len(both)} trials "
          f"({100 * better / max(len(both), 1):.0f} %; target >= 80 %)")
    print(f"R_sb angle error, all IMUs: median (IQR) {med_iqr(rsb)} deg, max {max(rsb) if rsb else float('nan'):.2f} "
          f"(target median <= 5)")
    print(f"|clock offset error|: median (IQR) {med_iqr(off)} ms, max {max(off) if off else float('nan'):.1f} (target <= 10)")
    print("targets: fusion knee MAE-MA median <= 2.5: " + ("met" if fk <= 2.5 else "NOT met") + f" ({fk:.2f}); "
          "video knee MAE-MA <= 3.35: " + ("met" if vk <= 3.35 else "NOT met") + f" ({vk:.2f}); "
          "hip MAE-MA <= 2.0 (fusion): " + ("met" if fh <= 2.0 else "NOT met") + f" ({fh:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
