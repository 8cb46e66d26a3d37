"""report.html: one self-contained page, opened by headless Chromium (Debian's `chromium`; .ci/run installs
it); the screenshot must not be blank. Also: nothing external is referenced and input is escaped."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

from pblfusion.export import write_json
from pblfusion.outputs.report import build_report, write_report

from test_outputs_osim import run, truth  # noqa: F401  (module fixtures: a run dir from the sample truth; body: conftest)


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    raise AssertionError("headless Chromium not found: install Debian's `chromium` (apt-get install chromium); "
                         ".ci/run does")


@pytest.fixture(scope="module")
def report(run):  # noqa: F811
    rd, info, trial = run
    write_json(rd / "summary.json", {"trial_id": "<script>alert(1)</script>", "population": "control",
                                     "mode": "fusion", "experiment": "none", "status": "ok", "steps": 10,
                                     "wall_s": 1.0})
    write_json(rd / "residuals.json", {"keypoint_cm": 1.6, "reprojection_px": 5.4, "phone_gyro_deg_s": 2.0,
                                       "imu_gyro_deg_s": 90.0, "attitude_deg": 3.0})
    path = write_report(rd, trial, ["a test warning"])
    return rd, path


def test_report_is_self_contained_and_escaped(report):
    rd, path = report
    text = path.read_text()
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert "http://" not in text and "https://" not in text and "src='data:image/png;base64," in text
    assert "a test warning" in text
    assert "3.8x the paper" in text  # IMU gyro 90 deg/s vs the paper's 23.59: flagged
    assert "Cadence" in text and "stride time" in text


def test_report_renders_in_headless_chromium(report, tmp_path):
    rd, path = report
    shot = tmp_path / "shot.png"
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}",
           "--hide-scrollbars", "--window-size=1200,1600", f"--screenshot={shot}", path.resolve().as_uri()]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=50)
    assert shot.exists(), f"chromium wrote no screenshot (rc {r.returncode}): {r.stderr[-2000:]}"
    from matplotlib.image import imread

    img = imread(shot)[..., :3]
    assert img.shape[0] >= 1000 and img.shape[1] >= 1000
    ink = (img.mean(-1) < 0.9).mean()          # fraction of non-white pixels: text, tables, plots
    assert ink > 0.02 and img.std() > 0.05, (ink, img.std())


def test_report_without_optional_files(tmp_path):
    text = build_report(tmp_path)  # an empty run dir still gives a page
    assert "<html" in text and "No gait.json" in text
    json.dumps(np.zeros(1).tolist())
