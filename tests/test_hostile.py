"""Hostile and broken input (issue 13): each case is refused (or warned about) with a message naming the
file, the field and the value, nothing is executed and nothing is written. Tiny files; fast."""

from __future__ import annotations

import os
import shutil
import stat
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from trial_factory import make_trial  # noqa: E402

from pblfusion.trial import TrialError, load_calibration, load_trial  # noqa: E402
from pblfusion.trial import checker as checker_mod  # noqa: E402
from pblfusion.trial.constants import MAX_VIDEO_FRAMES  # noqa: E402


def refused(d: Path) -> TrialError:
    before = sorted(p.relative_to(d) for p in d.rglob("*"))
    with pytest.raises(TrialError) as info:
        load_trial(d, warn=False)
    assert sorted(p.relative_to(d) for p in d.rglob("*")) == before, "the loader wrote something"
    return info.value


def problem(err: TrialError, file: str, *fragments: str) -> None:
    hits = [p for p in err.problems if p.file == file and all(f in str(p) for f in fragments)]
    assert hits, f"no problem in {file} with {fragments}:\n{err}"
    assert len(str(err)) < 5000, "the message quotes a huge value"


def warned(d: Path, file: str, *fragments: str) -> None:
    w = load_trial(d, warn=False).warnings
    assert any(p.file == file and all(f in str(p) for f in fragments) for p in w), \
        f"no warning in {file} with {fragments}: {[str(p) for p in w]}"


def edit_manifest(d: Path, fn) -> Path:
    p = d / "trial.yaml"
    p.write_text(fn(p.read_text()))
    return d


# ---- memory --------------------------------------------------------------------------------------------

def test_yaml_alias_bomb_in_a_string_field(tmp_path):
    bomb = "a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
        f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]\n" for i in range(1, 9))
    d = edit_manifest(make_trial(tmp_path), lambda s: bomb + s.replace("id: T01_walk", "id: *a8"))
    t = time.perf_counter()
    problem(refused(d), "trial.yaml", "aliases", "100000")
    assert time.perf_counter() - t < 5


def test_npz_declaring_a_million_frames_is_refused_from_its_headers(tmp_path):
    F = 1_000_000  # 2 keypoints keep the file small; the frame count alone is refused
    names = np.array(["LFHD", "RFHD"])

    def crafted(a):
        return {"time": np.arange(F) / 30.0, "keypoints_3d": np.zeros((F, 2, 3), np.float32),
                "keypoints_2d": np.zeros((F, 2, 2), np.float32), "confidence": np.zeros((F, 2), np.float32),
                "names": names}
    d = make_trial(tmp_path, npz=crafted)
    problem(refused(d), "video_keypoints.npz", "time", f"{F} frames", str(MAX_VIDEO_FRAMES))


def test_npz_uncompressed_size_is_checked_before_decompressing(tmp_path, monkeypatch):
    d = make_trial(tmp_path)
    size = sum(i.file_size for i in zipfile.ZipFile(d / "video_keypoints.npz").infolist())
    monkeypatch.setattr(checker_mod, "MAX_NPZ_UNCOMPRESSED_BYTES", size - 1)
    problem(refused(d), "video_keypoints.npz", "(file)", f"decompresses to {size} bytes",
            "nothing was decompressed")


def test_csv_of_2_gb_without_newlines(tmp_path):
    d = make_trial(tmp_path)
    with open(d / "phone_gyro.csv", "wb") as f:
        f.truncate(2 << 30)  # sparse: no disk used, never read
    problem(refused(d), "phone_gyro.csv", "(file)", "2147483648 bytes", "limit")


def test_csv_line_without_newline(tmp_path):
    d = make_trial(tmp_path, files={"phone_gyro.csv": "time,wx,wy,wz\n" + "1," * 100_000})
    problem(refused(d), "phone_gyro.csv", "(rows)", "line 2 is longer than")


# ---- silently wrong ------------------------------------------------------------------------------------

def test_duplicate_yaml_keys(tmp_path):
    d = edit_manifest(make_trial(tmp_path), lambda s: s + "id: another_trial\n")
    problem(refused(d), "trial.yaml", "duplicate key 'id'", "line 2")


def test_duplicate_keys_in_calibration_yaml(tmp_path):
    p = tmp_path / "calibration.yaml"
    p.write_text("imus: []\nclocks: {}\nclocks: {imu: {offset_s: 1}}\n")
    with pytest.raises(TrialError, match="duplicate key 'clocks'"):
        load_calibration(p)


@pytest.mark.parametrize("how", ["nan", "zero_keypoints"])
def test_video_without_any_detection(tmp_path, how):
    def damage(a):
        if how == "nan":
            a["keypoints_3d"][:] = np.nan
            a["keypoints_2d"][:] = np.nan
            return a
        F = a["time"].shape[0]
        return {"time": a["time"], "keypoints_3d": np.zeros((F, 0, 3), np.float32),
                "keypoints_2d": np.zeros((F, 0, 2), np.float32), "confidence": np.zeros((F, 0), np.float32),
                "names": np.array([], dtype=str)}
    err = refused(make_trial(tmp_path, npz=damage))
    if how == "nan":
        problem(err, "video_keypoints.npz", "detected in 0 of 60 frames", "at least 2")
    else:
        problem(err, "video_keypoints.npz", "names", "K = 0")


def test_imu_quaternions_written_xyzw(tmp_path):
    def xyzw(df):
        df[["qw", "qx", "qy", "qz"]] = df[["qx", "qy", "qz", "qw"]].to_numpy()
        return df
    err = refused(make_trial(tmp_path, csv={"imu/thigh_r_orientation.csv": xyzw}))
    problem(err, "imu/thigh_r_orientation.csv", "x,y,z,w", "cos")


def test_valid_quaternions_agree_with_the_gyro(tmp_path):
    tr = load_trial(make_trial(tmp_path), warn=False)
    for imu in tr.imus:
        assert checker_mod._gyro_agreement(imu.gyro, imu.orientation.values, imu.orientation) > 0.99


def test_reference_in_radians_warned(tmp_path):
    def rad(df):
        df.iloc[:, 1:] = np.radians(df.iloc[:, 1:].to_numpy())
        return df
    warned(make_trial(tmp_path, csv={"reference_angles.csv": rad}), "reference_angles.csv", "radians",
           "180/pi")


def test_degrees_reference_not_warned(tmp_path):
    assert not [w for w in load_trial(make_trial(tmp_path), warn=False).warnings if "radians" in str(w)]


def test_camera_width_and_height_swapped(tmp_path):
    d = make_trial(tmp_path, manifest={"camera": {"width": 1920, "height": 1080, "cx": 959.5, "cy": 539.5}})
    warned(d, "trial.yaml", "camera.width,height", "1920x1080", "swapped")


def test_short_trial_warned(tmp_path):
    warned(make_trial(tmp_path, duration=0.5), "video_keypoints.npz", "0.466667 s", "less than 1 s")


def test_one_frame_refused(tmp_path):
    d = make_trial(tmp_path, npz=lambda a: {k: (v[:1] if k != "names" else v) for k, v in a.items()})
    problem(refused(d), "video_keypoints.npz", "time", "1 frame", "at least 2")


# ---- files ---------------------------------------------------------------------------------------------

def test_missing_ground_truth_angles_fails_at_load(tmp_path):
    d = make_trial(tmp_path, ground_truth=True)
    (d / "ground_truth" / "angles.csv").unlink()
    problem(refused(d), "ground_truth/angles.csv", "(file)", "not found")


def test_outputs_respect_the_umask(tmp_path):
    from pblfusion import export

    old = os.umask(0o022)
    try:
        p = export.write_text(tmp_path / "a.txt", "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        os.umask(0o002)
        p = export.write_json(tmp_path / "b.json", {"a": 1})
        assert stat.S_IMODE(p.stat().st_mode) == 0o664
    finally:
        os.umask(old)


def test_written_trial_is_readable_by_others(tmp_path):
    old = os.umask(0o022)
    try:
        d = make_trial(tmp_path)
    finally:
        os.umask(old)
    assert stat.S_IMODE(d.stat().st_mode) == 0o755
    assert stat.S_IMODE((d / "trial.yaml").stat().st_mode) == 0o644


# ---- tracebacks where a message belongs ----------------------------------------------------------------

def test_deeply_nested_yaml(tmp_path):
    d = edit_manifest(make_trial(tmp_path), lambda s: s + "deep: " + "[" * 5000 + "]" * 5000 + "\n")
    problem(refused(d), "trial.yaml", "nested more than")


def test_corrupt_npz_member(tmp_path):
    d = make_trial(tmp_path)
    p = d / "video_keypoints.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(p, **arrays)
    b = bytearray(p.read_bytes())
    i = b.find(b"keypoints_3d.npy")
    b[i + 300:i + 400] = b"\x07" * 100
    p.write_bytes(bytes(b))
    problem(refused(d), "video_keypoints.npz", "keypoints_3d", "corrupt")


def test_npy_renamed_npz(tmp_path):
    d = make_trial(tmp_path)
    np.save(tmp_path / "x.npy", np.zeros((3, 87, 3), np.float32))
    shutil.move(tmp_path / "x.npy", d / "video_keypoints.npz")
    problem(refused(d), "video_keypoints.npz", "(file)", ".npy file, not an .npz")


def test_yaml_11_exponent_read_as_string(tmp_path):
    d = edit_manifest(make_trial(tmp_path), lambda s: s.replace("fx: 1433.3", "fx: 1.4333e3"))
    problem(refused(d), "trial.yaml", "camera.fx", "'1.4333e3'", "string", "write 1433.3 or 1.4333e+3")


def test_big_endian_npz_is_converted(tmp_path):
    def be(a):
        return {k: (v.astype(v.dtype.newbyteorder(">")) if v.dtype.kind == "f" else v) for k, v in a.items()}
    d = make_trial(tmp_path)
    ref = load_trial(d, warn=False).video
    d2 = make_trial(tmp_path, "be", npz=be)
    v = load_trial(d2, warn=False).video
    assert v.time.dtype == np.float64 and v.time.dtype.isnative and v.keypoints_3d.dtype.isnative
    np.testing.assert_array_equal(v.keypoints_3d, ref.keypoints_3d)
    np.testing.assert_array_equal(v.time, ref.time)


def test_milliseconds_hint_kept_when_refused(tmp_path):
    def ms(df):
        df["time"] *= 1000.0
        return df
    err = refused(make_trial(tmp_path, csv={"phone_gyro.csv": ms}))
    problem(err, "phone_gyro.csv", "time", "does not overlap")
    assert any("milliseconds" in str(w) for w in err.warnings) and "milliseconds" in str(err)


def test_trailing_commas_reported_by_line(tmp_path):
    d = make_trial(tmp_path)
    p = d / "phone_gyro.csv"
    lines = p.read_text().splitlines()
    p.write_text("\n".join([lines[0]] + [ln + "," for ln in lines[1:]]) + "\n")
    problem(refused(d), "phone_gyro.csv", "(rows)", "lines 2, 3, 4", "trailing comma")


# ---- earlier gaps stay closed --------------------------------------------------------------------------

@pytest.mark.parametrize("tag", ["!!python/object/apply:os.system ['touch pwned']", "!!binary aGVsbG8=",
                                 "!custom x"])
def test_yaml_tags_refused(tmp_path, tag):
    d = edit_manifest(make_trial(tmp_path), lambda s: s.replace("population: control", f"population: {tag}"))
    problem(refused(d), "trial.yaml", "YAML tag", "refused")
    assert not (Path.cwd() / "pwned").exists()


def test_npz_with_a_pickle_is_never_unpickled(tmp_path):
    marker = tmp_path / "unpickled"

    class Evil:
        def __reduce__(self):
            return (Path.touch, (marker,))
    d = make_trial(tmp_path, npz=lambda a: {**a, "names": np.array([Evil()] * 87, dtype=object)})
    problem(refused(d), "video_keypoints.npz", "names", "pickle")
    assert not marker.exists()


@pytest.mark.parametrize("target", ["../outside.csv", "/etc/passwd", "link", "/dev/zero", "dev"])
def test_paths_leaving_the_trial(tmp_path, target):
    d = make_trial(tmp_path)
    if target == "link":
        (tmp_path / "outside.csv").write_text((d / "phone_gyro.csv").read_text())
        (d / "link.csv").symlink_to(tmp_path / "outside.csv")
        target = "link.csv"
    elif target == "dev":
        (d / "dev.csv").symlink_to("/dev/zero")
        target = "dev.csv"
    d = edit_manifest(d, lambda s: s.replace("gyro: phone_gyro.csv", f"gyro: {target}"))
    err = refused(d)
    assert any(p.field == "phone.gyro" and target in p.message for p in err.problems), str(err)


# ---- time: offset searches -----------------------------------------------------------------------------

def _gyro_curves(delta, t0_imu=0.5, t1_imu=5.0):
    t_mod = np.linspace(0, 6, 1200)
    sig = lambda t: np.abs(np.sin(2 * np.pi * 0.9 * t)) + 0.3 * np.sin(2 * np.pi * 2.3 * t) ** 2  # noqa: E731
    t_imu = np.linspace(t0_imu, t1_imu, max(int((t1_imu - t0_imu) * 500), 2))
    return [(t_imu - delta, sig(t_imu), t_mod, sig(t_mod))]


def test_gyro_offset_search_with_a_3700_s_bound_is_bounded():
    from pblfusion import sensors

    delta = 1800.137  # the IMU clock runs 30 min behind the phone; bound 3700 s (3.7 M lags at 2 ms)
    t = time.perf_counter()
    est = sensors.estimate_clock_offset(_gyro_curves(delta), 0.0, 3700.0)
    assert time.perf_counter() - t < 10
    assert abs(est.delta_s - delta) < 0.004 and est.trustworthy


def test_orientation_offset_search_with_a_3700_s_bound_is_bounded():
    from scipy.spatial.transform import Rotation

    from pblfusion import sensors

    t_grid = np.linspace(0, 6, 1201)
    rot = lambda t: Rotation.from_rotvec(np.stack([0.6 * np.sin(2 * np.pi * 0.9 * t), 0.4 * np.sin(  # noqa: E731
        2 * np.pi * 0.5 * t + 1), 0.3 * np.cos(2 * np.pi * 1.3 * t)], 1)).as_matrix()
    delta = -2500.25
    t_imu = np.linspace(0.5, 5.0, 300) - delta
    t = time.perf_counter()
    best, lags, score = sensors.search_offset_by_orientation([rot(t_grid)], t_grid, [(t_imu, rot(t_imu + delta))],
                                                             0.0, 3700.0, n_heading=36, max_samples=60)
    assert time.perf_counter() - t < 20 and len(lags) < 10_000
    assert abs(best - delta) < 0.011


def test_offset_of_a_0_1_s_trial_is_not_the_search_bound():
    from pblfusion import sensors

    # a 0.1 s trial: 3 video frames, 10 IMU samples at 100 Hz; no lag can be scored from so little
    t_mod = np.linspace(0, 0.1, 7)
    t_imu = np.linspace(0, 0.09, 10)
    short = [(t_imu, np.sin(9 * t_imu), t_mod, np.sin(9 * t_mod))]
    est = sensors.estimate_clock_offset(short, 0.05, 0.5)
    assert est.delta_s == 0.05 and not est.trustworthy
    t_grid = np.linspace(0, 0.1, 4)
    R = np.tile(np.eye(3), (4, 1, 1))
    best, _, _ = sensors.search_offset_by_orientation([R], t_grid, [(np.linspace(0, 0.1, 4), R)], 0.05, 0.5)
    assert best == 0.05


def test_yaml_long_string_repeated_by_aliases(tmp_path):
    text = "x" * 500_000  # 0.5 MB once; 100 aliases would expand to 50 MB
    d = edit_manifest(make_trial(tmp_path), lambda s: f"big: &big {text}\nmany: [{', '.join(['*big'] * 100)}]\n" + s)
    problem(refused(d), "trial.yaml", "once aliases")


def test_orientation_offset_search_when_the_segment_is_occluded_for_half_the_trial():
    """Occluded frames carry no information and are left out of the match; the lag where the most
    usable samples remain must still be scored. (A bound of half the raw overlap left the IMU below it
    at every lag once half the trial was occluded: the search returned its initial value, or any lag
    that happened to reach the bound — 180 deg / 530 ms errors on the study cohort.)"""
    from scipy.spatial.transform import Rotation

    from pblfusion import sensors
    t_grid = np.linspace(0, 10, 2001)
    rot = lambda t: Rotation.from_rotvec(np.stack([0.6 * np.sin(2 * np.pi * 0.9 * t), 0.4 * np.sin(  # noqa: E731
        2 * np.pi * 0.5 * t + 1), 0.3 * np.cos(2 * np.pi * 1.3 * t)], 1)).as_matrix()
    delta = -0.22
    t_imu = np.linspace(0, 10, 1000) - delta          # the IMU records exactly as long as the video
    visible = (t_grid < 2.5) | (t_grid > 8.0)         # the segment occluded in [2.5, 8] s: 45 % seen
    best, lags, score = sensors.search_offset_by_orientation(
        [rot(t_grid)] * 2, t_grid, [(t_imu, rot(t_imu + delta))] * 2, 0.0, 0.5, n_heading=36,
        visible=[visible, visible])
    assert abs(best - delta) < 0.011
    assert np.sqrt(score.min()) < 1.0 and np.isfinite(score).all()
