"""pblfusion.evaluate on a synthetic cohort of run directories (docs/run_outputs.md).

The cohort: trials of three populations x {video, fusion} x {none, occlusion}; the fusion fits track
the reference better than video, and occlusion corrupts the video fit inside the window. One fusion job
failed, one job never wrote summary.json, one run has a metrics.json that does not parse. Expected
values are computed here by hand from the files that were written (numpy / scipy as the oracle).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from pblfusion import evaluate as ev
from pblfusion.metrics import HIP_KNEE_COORDINATES, compare_angles

TRIALS = {  # trial_id -> (population, sensor side)
    "C01": ("control", "r"), "C02": ("control", "r"), "C03": ("control", "r"), "C04": ("control", "r"),
    "S01": ("stroke", "r"), "S02": ("stroke", "r"), "S03": ("stroke", "l"),
    "P01": ("prosthetic", "r"), "P02": ("prosthetic", "r"),
}
WINDOW = (1.5, 4.5)   # occlusion window, phone clock (s): middle half of a 6 s trial
FAILED = ("P01", "fusion", "none")                 # status "failed"
BROKEN_METRICS = ("P02", "video", "none")          # metrics.json does not parse
NO_SUMMARY = ("P02", "fusion", "occlusion")        # only .hydra/


def _reference(trial_dir: Path) -> pd.DataFrame:
    t = np.arange(0.0, 6.0, 0.01)
    ph = 2 * np.pi * t / 1.1
    ref = pd.DataFrame({"time": t,
                        "hip_flexion_r": 10 + 20 * np.sin(ph), "hip_flexion_l": 10 + 20 * np.sin(ph + np.pi),
                        "knee_angle_r": 30 + 28 * np.sin(ph + 0.7) ** 2,
                        "knee_angle_l": 30 + 28 * np.sin(ph + np.pi + 0.7) ** 2})
    trial_dir.mkdir(parents=True)
    (trial_dir / "trial.yaml").write_text(
        "format: pblfusion-trial/1\nid: x\nreference: reference_angles.csv\n")
    ref.to_csv(trial_dir / "reference_angles.csv", index=False)
    return ref


def _fit_angles(ref: pd.DataFrame, mode: str, experiment: str, side: str, rng) -> pd.DataFrame:
    sigma = 1.0 if mode == "fusion" else 3.0
    pred = ref.copy()
    t = ref["time"].to_numpy()
    for c in HIP_KNEE_COORDINATES:
        err = rng.normal(0.0, sigma, t.size) + rng.normal(0.0, 2.0)        # noise + offset
        pred[c] = ref[c] + err
        if c.endswith("_" + ("l" if side == "r" else "r")):
            pred[c] = ref[c] + rng.normal(0.0, 15.0, t.size)               # the unsensored side is bad
    if experiment == "occlusion":
        inside = (t >= WINDOW[0]) & (t <= WINDOW[1])
        c = f"knee_angle_{side}"
        if mode == "video":
            pred.loc[inside, c] = ref[c][inside].mean() + rng.normal(0.0, 8.0, inside.sum())
        else:
            pred.loc[inside, c] += rng.normal(0.0, 1.5, inside.sum())
    return pred


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, allow_nan=False))


def _hydra(run_dir: Path, trial_dir: Path, mode: str, experiment: str) -> None:
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "config.yaml").write_text(f"trial: {trial_dir}\nmode: {mode}\n")
    (run_dir / ".hydra" / "overrides.yaml").write_text(
        f"- trial={trial_dir}\n- mode={mode}\n- experiment={experiment}\n")


def residual_values(i: int, mode: str, experiment: str) -> dict:
    fusion = mode == "fusion"
    occluded = experiment == "occlusion"
    return {"keypoint_cm": 0.60 + 0.05 * i + (0.07 if fusion else 0.0) + (0.2 if occluded else 0.0),
            "reprojection_px": 5.0 + 0.3 * i ** 1.5,
            "phone_gyro_deg_s": 1.7 + 0.1 * i,
            "imu_gyro_deg_s": 20.0 + 1.1 * i if fusion else None,
            "attitude_deg": 3.5 + 0.2 * i if fusion else None}


@pytest.fixture(scope="module")
def cohort(tmp_path_factory) -> Path:
    """<tmp>/multirun/<job>/ run dirs and <tmp>/trials/<id>/; returns the sweep root."""
    base = tmp_path_factory.mktemp("cohort")
    sweep = base / "multirun"
    rng = np.random.default_rng(42)
    job = 0
    for i, (trial, (pop, side)) in enumerate(TRIALS.items()):
        trial_dir = base / "trials" / trial
        ref = _reference(trial_dir)
        for experiment in ("none", "occlusion"):
            for mode in ("video", "fusion"):
                run_dir = sweep / str(job)
                job += 1
                _hydra(run_dir, trial_dir, mode, experiment)
                if (trial, mode, experiment) == NO_SUMMARY:
                    continue
                summary = {"trial_id": trial, "trial_dir": str(trial_dir), "population": pop,
                           "subject": trial, "mode": mode, "experiment": experiment,
                           "occlusion_window_s": list(WINDOW) if experiment == "occlusion" else None,
                           "status": "ok", "error": None, "steps": 20000, "wall_s": 400.0 + job}
                if (trial, mode, experiment) == FAILED:
                    summary.update(status="failed", error="RuntimeError: loss is NaN at step 812")
                    _write_json(run_dir / "summary.json", summary)
                    continue
                _write_json(run_dir / "summary.json", summary)
                _write_json(run_dir / "residuals.json", residual_values(i, mode, experiment))
                pred = _fit_angles(ref, mode, experiment, side, rng)
                pred.to_csv(run_dir / "angles_at_reference.csv", index=False)
                windows = {"whole": None} | ({"occluded": WINDOW} if experiment == "occlusion" else {})
                metrics = compare_angles(pred, ref, HIP_KNEE_COORDINATES, windows, sensor_side=side)
                if (trial, mode, experiment) == BROKEN_METRICS:
                    (run_dir / "metrics.json").write_text('{"whole": {"knee_angle_r": ')
                else:
                    _write_json(run_dir / "metrics.json", metrics)
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    return sweep


@pytest.fixture(scope="module")
def result(cohort, tmp_path_factory) -> ev.Evaluation:
    return ev.evaluate([cohort], tmp_path_factory.mktemp("eval_out"))


def _ok_runs(cohort: Path):
    """(trial, mode, experiment) -> (summary, residuals, metrics) read straight from the files."""
    out = {}
    for d in sorted(p for p in cohort.iterdir() if p.is_dir()):
        try:
            s = json.loads((d / "summary.json").read_text())
            m = json.loads((d / "metrics.json").read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if s["status"] == "ok":
            res = json.loads((d / "residuals.json").read_text())
            out[(s["trial_id"], s["mode"], s["experiment"])] = (s, res, m)
    return out


def _hand_median_iqr(v):
    v = np.asarray(v, float)
    return float(np.median(v)), float(np.percentile(v, 75) - np.percentile(v, 25))


# --- outputs exist ---------------------------------------------------------------------------------

def test_outputs_exist(result):
    out = result.out_dir
    for name in ("runs.csv", "failures.csv", "table1_residuals.csv", "table2_agreement.csv", "tables.md",
                 "fig4_tests.csv"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in ("fig3_knee_traces.png", "fig4_knee_maema.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*"))        # no temp files left behind


def test_runs_csv_one_row_per_run_dir(result, cohort):
    runs = pd.read_csv(result.out_dir / "runs.csv")
    assert len(runs) == len(TRIALS) * 4
    assert set(runs.columns) >= {"trial_id", "mode", "experiment", "status", "error", "keypoint_cm",
                                 "whole.knee.mae_ma_deg", "whole.knee_angle_r.pearson_r", "sensor_side"}
    assert (runs.status == "ok").sum() == len(TRIALS) * 4 - 3


# --- failures --------------------------------------------------------------------------------------

def test_failed_runs_listed(result):
    f = pd.read_csv(result.out_dir / "failures.csv")
    assert list(f.columns[:4]) == ["trial", "mode", "experiment", "error"]
    rows = {(r.trial, r["mode"], r.experiment): r.error for _, r in f.iterrows()}
    assert rows[FAILED] == "RuntimeError: loss is NaN at step 812"
    assert rows[BROKEN_METRICS].startswith("metrics.json: invalid JSON")
    assert rows[NO_SUMMARY] == "no summary.json: job did not finish"     # trial/mode guessed from .hydra
    assert len(f) == 3
    md = (result.out_dir / "tables.md").read_text()
    assert "loss is NaN at step 812" in md and "no summary.json: job did not finish" in md


# --- Table I ---------------------------------------------------------------------------------------

def test_table1_medians_by_hand(result, cohort):
    t1 = pd.read_csv(result.out_dir / "table1_residuals.csv")
    ok = _ok_runs(cohort)
    for pop, ft, key in [("control", "video", "keypoint_cm"), ("stroke", "fusion", "imu_gyro_deg_s"),
                         ("all", "fusion+occlusion", "attitude_deg"),
                         ("control", "fusion", "reprojection_px")]:
        mode, experiment = (ft.split("+")[0], "occlusion" if "+" in ft else "none")
        vals = [res[key] for (trial, m, e), (s, res, _) in ok.items()
                if m == mode and e == experiment and (pop == "all" or s["population"] == pop)]
        row = t1[(t1.population == pop) & (t1.fit_type == ft)].iloc[0]
        med, iqr = _hand_median_iqr(vals)
        assert row[f"{key}_median"] == pytest.approx(med) and row[f"{key}_iqr"] == pytest.approx(iqr)
        assert row.n_runs == len(vals)
    # control video keypoints: i = 0..3 -> 0.60, 0.65, 0.70, 0.75 cm
    row = t1[(t1.population == "control") & (t1.fit_type == "video")].iloc[0]
    assert row.keypoint_cm_median == pytest.approx(0.675) and row.keypoint_cm_iqr == pytest.approx(0.075)
    # video fits have no IMU residuals -> NaN, shown as "-"
    assert math.isnan(row.imu_gyro_deg_s_median)
    assert "| control | video | 4 | 0.68 (0.07) |" in result.markdown


# --- Table II --------------------------------------------------------------------------------------

def _sensor_values(ok, mode, experiment, window, joint, metric, pop="all"):
    """trial -> value of the sensor side, from metrics.json."""
    coord = ev.JOINTS[joint]
    return {trial: m[window][f"{coord}_{m['sensor_side']}"][metric]
            for (trial, md, e), (s, _, m) in ok.items()
            if md == mode and e == experiment and (pop == "all" or s["population"] == pop)}


def test_table2_medians_by_hand_use_sensor_side(result, cohort):
    t2 = pd.read_csv(result.out_dir / "table2_agreement.csv")
    ok = _ok_runs(cohort)
    main = t2[t2.table == "II"]
    for pop in ("control", "stroke", "all"):
        for mode in ("video", "fusion"):
            row = main[(main.population == pop) & (main.fit_type == mode)].iloc[0]
            for joint in ("hip", "knee"):
                for metric in ("mae_deg", "mae_ma_deg", "pearson_r"):
                    v = list(_sensor_values(ok, mode, "none", "whole", joint, metric, pop).values())
                    med, iqr = _hand_median_iqr(v)
                    assert row[f"{joint}.{metric}.median"] == pytest.approx(med)
                    assert row[f"{joint}.{metric}.iqr"] == pytest.approx(iqr)
    # S03 carries its sensors on the left: its right knee is bad and must not enter the table
    s03 = ok[("S03", "fusion", "none")][2]["whole"]
    assert s03["knee_angle_r"]["mae_ma_deg"] > 5 > s03["knee_angle_l"]["mae_ma_deg"]
    assert set(main.population) == {"control", "stroke", "prosthetic", "all"}


def test_table2_wilcoxon_matches_scipy_on_paired_values(result, cohort):
    t2 = pd.read_csv(result.out_dir / "table2_agreement.csv")
    ok = _ok_runs(cohort)
    row = t2[(t2.table == "II") & (t2.population == "all") & (t2.fit_type == "fusion")].iloc[0]
    for joint in ("hip", "knee"):
        for metric in ("mae_deg", "mae_ma_deg", "pearson_r"):
            v = _sensor_values(ok, "video", "none", "whole", joint, metric)
            f = _sensor_values(ok, "fusion", "none", "whole", joint, metric)
            trials = sorted(set(v) & set(f))
            assert len(trials) == 7                         # P01 fusion failed, P02 video broken
            p = stats.wilcoxon([v[t] for t in trials], [f[t] for t in trials]).pvalue
            assert row[f"{joint}.{metric}.p"] == pytest.approx(p, rel=1e-12)
            assert row[f"{joint}.{metric}.n_pairs"] == 7
    # knee MAE-MA: fusion better in all 7 pairs -> exact two-sided p = 2 / 2**7
    assert row["knee.mae_ma_deg.p"] == pytest.approx(2 / 2 ** 7)
    # control has 4 pairs: no test, with a reason
    crow = t2[(t2.table == "II") & (t2.population == "control") & (t2.fit_type == "fusion")].iloc[0]
    assert math.isnan(crow["knee.mae_ma_deg.p"]) and "< 6" in crow["knee.mae_ma_deg.p_reason"]


def test_tables_md_bold_and_footnote(result):
    md = result.markdown
    assert md == (result.out_dir / "tables.md").read_text()
    for title in ("Table I", "Table II", "Table IIb", "Table IIc", "Fig. 4 statistics", "Failed runs"):
        assert f"### {title}" in md
    table2 = md[md.index("### Table II:"):md.index("### Table IIb")]
    fusion_all = next(line for line in table2.splitlines() if line.startswith("| all | fusion |"))
    assert "**" in fusion_all and "&#185;" in fusion_all
    assert "significantly different from the video fit" in table2
    video_all = next(line for line in table2.splitlines() if line.startswith("| all | video |"))
    assert "**" not in video_all


def test_occlusion_tables(result, cohort):
    t2 = pd.read_csv(result.out_dir / "table2_agreement.csv")
    ok = _ok_runs(cohort)
    occ = t2[(t2.table == "IIb") & (t2.population == "all")].set_index("fit_type")
    assert list(occ.index) == ["video", "fusion", "video+occlusion", "fusion+occlusion"]
    v = _sensor_values(ok, "video", "occlusion", "occluded", "knee", "mae_ma_deg")
    f = _sensor_values(ok, "fusion", "occlusion", "occluded", "knee", "mae_ma_deg")
    assert occ.loc["video+occlusion", "knee.mae_ma_deg.median"] == pytest.approx(np.median(list(v.values())))
    trials = sorted(set(v) & set(f))
    p = stats.wilcoxon([v[t] for t in trials], [f[t] for t in trials]).pvalue
    assert occ.loc["fusion+occlusion", "knee.mae_ma_deg.p"] == pytest.approx(p)
    assert occ.loc["fusion+occlusion", "knee.mae_ma_deg.vs"] == "video+occlusion"
    # occlusion hurts the video fit inside the window far more than it hurts fusion
    median = occ["knee.mae_ma_deg.median"]
    assert median["video+occlusion"] > 2 * median["video"]
    # the unoccluded baseline over the same window, recomputed by hand from the files
    run = next(r for r in result.runs if r.used and (r.trial_id, r.fit_type) == ("C02", "video"))
    pred = pd.read_csv(run.run_dir / "angles_at_reference.csv")
    ref = pd.read_csv(Path(run.trial_dir) / "reference_angles.csv")
    inside = (ref.time >= WINDOW[0]) & (ref.time <= WINDOW[1])
    d = (pred.knee_angle_r - ref.knee_angle_r)[inside]
    base = ev.same_window_baselines(result.runs, ev._Traces(), [])
    assert base[run.run_dir]["occluded"]["knee_angle_r"].mae_ma_deg == pytest.approx(
        np.mean(np.abs(d - d.mean())))
    f4 = pd.read_csv(result.out_dir / "fig4_tests.csv")
    assert {("whole", "video", "fusion"), ("occluded", "video+occlusion", "fusion+occlusion")} <= set(
        zip(f4.window, f4.a, f4.b))


def test_fig3_examples_have_all_conditions(result):
    assert 1 <= len(result.examples) <= 2
    for trial in result.examples:
        fts = {r.fit_type for r in result.runs if r.used and r.trial_id == trial}
        assert fts == set(ev.FIT_TYPES)


# --- run-dir parsing -------------------------------------------------------------------------------

def _good_run(d: Path, experiment: str = "none") -> Path:
    d.mkdir(parents=True)
    _write_json(d / "summary.json", {"trial_id": "T", "trial_dir": "/nowhere", "population": None,
                                     "subject": None, "mode": "video", "experiment": experiment,
                                     "occlusion_window_s": [1.0, 2.0] if experiment == "occlusion" else None,
                                     "status": "ok", "error": None, "steps": 10, "wall_s": 1.0})
    _write_json(d / "residuals.json", residual_values(0, "video", experiment))
    m = {"mae_deg": 1.0, "mae_ma_deg": 0.5, "pearson_r": 0.9, "n": 10}
    _write_json(d / "metrics.json", {"whole": {"knee_angle_r": m}, "sensor_side": None}
                | ({"occluded": {"knee_angle_r": m}} if experiment == "occlusion" else {}))
    return d


def test_good_run_parses(tmp_path):
    r = ev.load_run(_good_run(tmp_path / "r"))
    assert r.ok and r.error is None and r.population_label == "unknown"
    assert r.sensor_side == "r" and not r.sensor_side_given
    assert r.metrics["whole"]["knee_angle_r"].mae_ma_deg == 0.5
    assert math.isnan(r.residuals["imu_gyro_deg_s"])


@pytest.mark.parametrize("file, content, message", [
    ("summary.json", "[1, 2]", "summary.json: expected a JSON object"),
    ("summary.json", '{"trial_id": "T", "status": "ok", "experiment": "none"}',
     "summary.json: missing field 'mode'"),
    ("summary.json", '{"trial_id": "T", "status": "ok", "mode": "imu", "experiment": "none"}',
     "summary.json: field 'mode' = 'imu'"),
    ("residuals.json", '{"keypoint_cm": "0.7", "reprojection_px": 5}',
     "residuals.json: field 'keypoint_cm' = '0.7'"),
    ("residuals.json", '{"reprojection_px": 5}', "residuals.json: missing field 'keypoint_cm'"),
    ("metrics.json", "{not json", "metrics.json: invalid JSON"),
    ("metrics.json", '{"whole": {"knee_angle_r": {"mae_deg": 1, "pearson_r": 1, "n": 3}}}',
     "metrics.json: missing field 'whole.knee_angle_r.mae_ma_deg'"),
    ("metrics.json", '{"whole": {"knee_angle_r": {"mae_deg": "x", "mae_ma_deg": 1, "pearson_r": 1, "n": 3}}}',
     "metrics.json: field 'whole.knee_angle_r': mae_deg must be a number"),
    ("metrics.json", '{"whole": {}, "sensor_side": "right"}', "metrics.json: field 'sensor_side' = 'right'"),
])
def test_malformed_run_is_a_failed_run_naming_file_and_field(tmp_path, file, content, message):
    d = _good_run(tmp_path / "r")
    (d / file).write_text(content)
    r = ev.load_run(d)
    assert r.status == "failed" and r.error.startswith(message), r.error


def test_occlusion_run_needs_window_and_occluded_metrics(tmp_path):
    d = _good_run(tmp_path / "a", "occlusion")
    assert ev.load_run(d).ok
    m = json.loads((d / "metrics.json").read_text())
    del m["occluded"]
    _write_json(d / "metrics.json", m)
    assert "missing field 'occluded'" in ev.load_run(d).error
    d2 = _good_run(tmp_path / "b", "occlusion")
    s = json.loads((d2 / "summary.json").read_text()) | {"occlusion_window_s": None}
    _write_json(d2 / "summary.json", s)
    assert "occlusion_window_s" in ev.load_run(d2).error


def test_missing_residuals_and_no_metrics(tmp_path):
    d = _good_run(tmp_path / "a")
    (d / "metrics.json").unlink()                 # no reference: fine, Table I only
    r = ev.load_run(d)
    assert r.ok and r.metrics == {}
    (d / "residuals.json").unlink()
    assert ev.load_run(d).error == "residuals.json: missing (status is 'ok')"


def test_find_run_dirs_and_duplicates(tmp_path):
    a = _good_run(tmp_path / "sweep" / "0")
    _good_run(tmp_path / "sweep" / "1")
    (a / "plots").mkdir()                                            # not searched inside a run dir
    _good_run(a / "nested")
    (tmp_path / "sweep" / "2" / ".hydra").mkdir(parents=True)        # unfinished job
    found = ev.find_run_dirs([tmp_path / "sweep", a])
    assert [p.name for p in found] == ["0", "1", "2"]
    os.utime(a / "summary.json", (time.time() + 10, time.time() + 10))
    runs = [ev.load_run(p) for p in found]
    notes: list[str] = []
    ev.select_for_tables(runs, notes)
    assert [r.used for r in runs] == [True, False, False]
    assert len(notes) == 1 and "using the newest" in notes[0]
    with pytest.raises(FileNotFoundError, match="not a directory"):
        ev.find_run_dirs([tmp_path / "nope"])


# --- CLI -------------------------------------------------------------------------------------------

def test_cli_prints_tables_and_default_out_dir(tmp_path, capsys):
    sweep = tmp_path / "outputs" / "sweep"
    _good_run(sweep / "0")
    failed = _good_run(sweep / "1")
    (failed / "summary.json").write_text("{")
    assert ev.main([str(sweep)]) == 0
    out = capsys.readouterr().out
    assert "### Table I" in out and "### Table II" in out and "summary.json: invalid JSON" in out
    default = tmp_path / "outputs" / "evaluation"
    assert (default / "tables.md").is_file() and (default / "fig4_knee_maema.png").is_file()
    assert ev.find_run_dirs([tmp_path / "outputs"], exclude=[default]) == [sweep / "0", sweep / "1"]


def test_cli_empty_root(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert ev.main([str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 1
    assert (tmp_path / "o" / "tables.md").is_file() and (tmp_path / "o" / "fig3_knee_traces.png").is_file()
    with pytest.raises(SystemExit):
        ev.main([str(tmp_path / "missing")])
