"""OpenSim is the judge of the OpenSim outputs (pblfusion/outputs): it reads every file, and its own
forward kinematics of model.osim driven by kinematics.mot reproduces pblfusion's to 1 mm.

Inputs: the bundled sample trial's ground truth (true q, scale, marker offsets, camera rotation),
moved 1.43 m down as the fit's camera-centred world has it, so the floor has to be found again."""

from __future__ import annotations

import numpy as np
import opensim as osim
import pandas as pd
import pytest
import yaml
from scipy.spatial.transform import Rotation

from pblfusion.body.names import COORDINATE_NAMES, KEYPOINT_NAMES, SEGMENT_NAMES, TRANSLATION_COORDINATES
from pblfusion.fit import SAMPLE_TRIAL
from pblfusion.outputs import write_fit_outputs
from pblfusion.outputs.frames import n_to_G
from pblfusion.trial import load_trial

DROP = 1.43  # m: the fit's world origin is the camera, not the floor


@pytest.fixture(scope="module")
def truth():
    gt = SAMPLE_TRIAL / "ground_truth"
    ang = pd.read_csv(gt / "angles.csv")
    cal = yaml.safe_load((gt / "calibration.yaml").read_text())
    q = ang[list(COORDINATE_NAMES)].to_numpy(float)
    rot = np.array([n not in TRANSLATION_COORDINATES for n in COORDINATE_NAMES])
    q[:, rot] = np.deg2rad(q[:, rot])
    cam = pd.read_csv(gt / "camera_orientation.csv")
    R_nc = Rotation.from_quat(cam[["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
    return {"t": ang["time"].to_numpy(), "q": q, "scale": np.array(cal["body"]["scale"]),
            "offsets": np.array(cal["body"]["marker_offsets_m"]), "R_nc": R_nc,
            "delta": cal["clocks"]["imu"]["offset_s"]}


@pytest.fixture(scope="module")
def run(tmp_path_factory, body, truth):
    trial = load_trial(SAMPLE_TRIAL)
    assert np.allclose(trial.video.time, truth["t"])
    q = truth["q"].copy()
    q[:, COORDINATE_NAMES.index("pelvis_ty")] -= DROP
    rd = tmp_path_factory.mktemp("run")
    info = write_fit_outputs(rd, trial, body, truth["t"], q, truth["scale"], truth["offsets"], truth["R_nc"],
                             {"imu": truth["delta"]})
    return rd, info, trial


def test_mot_reads_in_opensim_with_csv_numbers_and_feet_on_floor(run, truth):
    rd, info, _ = run
    tab = osim.TimeSeriesTable(str(rd / "kinematics.mot"))
    assert list(tab.getColumnLabels()) == list(COORDINATE_NAMES)
    csv = pd.read_csv(rd / "kinematics.csv")
    mot = tab.getMatrix().to_numpy()
    assert mot.shape == (len(csv), 40)
    assert np.allclose(np.asarray(tab.getIndependentColumn()), csv["time"], atol=1e-6)
    assert np.allclose(mot, csv[list(COORDINATE_NAMES)].to_numpy(), atol=1e-5)
    # the floor is found again: the simulator's own floor (ground keypoints at 0) within 2 cm
    ty = csv["pelvis_ty"].to_numpy()
    assert np.abs(ty - truth["q"][:, COORDINATE_NAMES.index("pelvis_ty")]).max() < 0.02
    assert abs(info["floor"]["floor_height_in_fit_world_m"] + DROP) < 0.02
    assert abs(info["floor"]["lowest_foot_point_m"]["median"]) < 0.02


def test_model_osim_reproduces_our_forward_kinematics(run, body, truth):
    import torch

    rd, _, _ = run
    model = osim.Model(str(rd / "model.osim"))
    state = model.initSystem()
    assert sorted(model.getCoordinateSet().get(i).getName() for i in range(model.getNumCoordinates())) \
        == sorted(COORDINATE_NAMES)
    assert model.getMarkerSet().getSize() == 87 and model.getBodySet().getSize() == 21
    for i, n in enumerate(COORDINATE_NAMES):  # ranges are the MJCF's
        c = model.getCoordinateSet().get(n)
        assert np.allclose([c.getRangeMin(), c.getRangeMax()], body.coordinate_ranges[i].numpy())
    tab = osim.TimeSeriesTable(str(rd / "kinematics.mot"))
    labels = list(tab.getColumnLabels())
    M = tab.getMatrix().to_numpy()
    frames = np.linspace(0, len(M) - 1, 6).astype(int)
    q = M[frames].copy()
    rot = [n not in TRANSLATION_COORDINATES for n in labels]
    q[:, rot] = np.deg2rad(q[:, rot])
    kin = body(torch.tensor(q), None, torch.tensor(truth["scale"]), torch.tensor(truth["offsets"]))
    cs = model.getCoordinateSet()
    worst_m = worst_b = worst_R = 0.0
    for f in range(len(frames)):
        for j, n in enumerate(labels):
            cs.get(n).setValue(state, float(q[f, j]), False)
        model.realizePosition(state)
        mk = np.array([model.getMarkerSet().get(k).getLocationInGround(state).to_numpy() for k in KEYPOINT_NAMES])
        bp = np.array([model.getBodySet().get(s).getPositionInGround(state).to_numpy() for s in SEGMENT_NAMES])
        worst_m = max(worst_m, np.abs(mk - n_to_G(kin.keypoints[f].numpy())).max())
        worst_b = max(worst_b, np.abs(bp - n_to_G(kin.segment_positions[f].numpy())).max())
        for si, s in enumerate(SEGMENT_NAMES):
            R = model.getBodySet().get(s).getTransformInGround(state).R()
            R_G = np.array([[R.get(a, b) for b in range(3)] for a in range(3)])
            R_ours = n_to_G(kin.segment_rotations[f, si].numpy().T).T  # R_Gb = R_Gn R_nb
            worst_R = max(worst_R, np.abs(R_G - R_ours).max())
    assert worst_m < 1e-3 and worst_b < 1e-3 and worst_R < 1e-6, (worst_m, worst_b, worst_R)


def test_trc_reads_in_opensim(run, truth):
    rd, _, trial = run
    tab = osim.TimeSeriesTableVec3(str(rd / "keypoints.trc"))
    labels = list(tab.getColumnLabels())
    assert labels[:87] == [f"{k}_fit" for k in KEYPOINT_NAMES]
    assert labels[87:] == [KEYPOINT_NAMES[i] for i in trial.video.keypoint_indices]
    assert tab.getNumRows() == len(truth["t"])
    flat = tab.flatten()  # keep the SWIG owners alive while numpy copies (a temporary segfaults)
    mat = flat.getMatrix()
    mk = mat.to_numpy().reshape(tab.getNumRows(), -1, 3)
    csv = pd.read_csv(rd / "kinematics.csv")
    # the model's pelvis keypoint follows pelvis_ty (mm); the detected ones sit near the model's
    fit, det = mk[:, :87], mk[:, 87:]
    assert np.nanmedian(fit[:, :, 1].min(1)) < 60.0      # feet near the floor (y up, mm)
    both = [KEYPOINT_NAMES.index(n) for n in labels[87:]]
    d = np.linalg.norm(det - fit[:, both], axis=-1)
    assert np.nanmedian(d) < 60.0                         # detector noise is a few cm
    assert np.isnan(det).any() == (~trial.video.detected).any()
    assert csv["pelvis_ty"].between(0.7, 1.2).all()


def test_imu_sto_reads_as_opensense_reads_it(run, truth):
    rd, info, trial = run
    tab = osim.TimeSeriesTableQuaternion(str(rd / "imu_orientations.sto"))
    assert list(tab.getColumnLabels()) == ["femur_r_imu", "tibia_r_imu"]
    rots = osim.OpenSenseUtilities.convertQuaternionsToRotations(tab)  # what IMUInverseKinematicsTool does
    assert rots.getNumColumns() == 2 and rots.getNumRows() == tab.getNumRows()
    t = np.asarray(tab.getIndependentColumn())
    # the values are the trial's own orientations, shifted onto the phone clock by the clock offset
    o = trial.imus[0].orientation
    row = len(t) // 2
    qq = tab.getRowAtIndex(row).getElt(0, 0)
    got = np.array([qq.get(k) for k in range(4)])
    k = np.argmin(np.abs(o.time + truth["delta"] - t[row]))
    assert abs(o.time[k] + truth["delta"] - t[row]) < 0.02
    err = Rotation.from_quat(got[[1, 2, 3, 0]]).inv() * Rotation.from_quat(o.values[k][[1, 2, 3, 0]])
    assert err.magnitude() < np.deg2rad(5)


def test_injected_header_cannot_end_the_header(tmp_path):
    from pblfusion.export import coordinates_frame, write_mot
    from pblfusion.outputs.tables import write_quaternion_sto, write_trc

    evil = "x\nendheader\ntime\t1\n"
    t = np.arange(5) / 10
    write_mot(tmp_path / "a.mot", coordinates_frame(t, np.zeros((5, 40))), name=evil)
    tab = osim.TimeSeriesTable(str(tmp_path / "a.mot"))
    assert tab.getNumRows() == 5 and tab.getNumColumns() == 40
    write_quaternion_sto(tmp_path / "b.sto", t, {"femur_r_imu": np.tile([1.0, 0, 0, 0], (5, 1))}, {evil: evil})
    assert osim.TimeSeriesTableQuaternion(str(tmp_path / "b.sto")).getNumRows() == 5
    write_trc(tmp_path / "c.trc", t, np.zeros((5, 1, 3)), [evil])
    assert osim.TimeSeriesTableVec3(str(tmp_path / "c.trc")).getNumRows() == 5
    assert (tmp_path / "a.mot").stat().st_mode & 0o777 == 0o644
