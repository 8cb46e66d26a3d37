"""The whole study on a tiny cohort through the submitit launcher (submitit_local: the SLURM code path
run on this machine), then evaluate; a second run skips every finished job."""

import json
import subprocess
import sys

import pandas as pd


def test_study_submitit_local_tiny_cohort(tmp_path):
    out = tmp_path / "study"
    # two populations, one trial each: 8 jobs (each a fresh process, ~4 s of imports) cover the
    # submitit path, the video-phase hand-over and the evaluation; the three populations cost 12
    cmd = [sys.executable, "-m", "pblfusion.study", "--out", str(out), "--per-population", "1",
           "--populations", "typical,prosthesis",
           "--duration", "2.5", "--steps", "24", "--", "fit.warmup_steps=8", "fit.samples_per_stream=64",
           "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    runs = sorted((out / "fits").glob("*/*/summary.json"))
    assert len(runs) == 2 * 4  # 2 trials x {video, fusion} x {none, occlusion}
    summaries = [json.loads(r.read_text()) for r in runs]
    assert all(s["status"] == "ok" for s in summaries)
    occ = [s for s in summaries if s["experiment"] == "occlusion"]
    assert all(s["occlusion_window_s"] is not None for s in occ)
    ev = out / "evaluation"
    for f in ("tables.md", "runs.csv", "table1_residuals.csv", "table2_agreement.csv", "fig3_knee_traces.png",
              "fig4_knee_maema.png"):
        assert (ev / f).exists(), f
    runs_csv = pd.read_csv(ev / "runs.csv")
    assert len(runs_csv) == 8
    # submitit_local starts every job at once, so a fusion job may look before its video fit has
    # written video_phase.pt: either way the report says which (test_video_phase.py checks the hand-over)
    reports = sorted((out / "fits").glob("*/fusion_*/report.txt"))
    assert len(reports) == 4
    assert all("taken from the video fit" in r.read_text() or "does not exist (yet)" in r.read_text()
               for r in reports)
    # idempotent: a second run fits nothing again (every summary.json is left untouched)
    mtimes = {r: r.stat().st_mtime for r in runs}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0
    assert all(r.stat().st_mtime == t for r, t in mtimes.items())
