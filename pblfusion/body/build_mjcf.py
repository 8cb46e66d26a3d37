"""Writes ``pblfusion_body.xml``, pblfusion's own MJCF body model, from published numbers.

Run ``python -m pblfusion.body.build_mjcf`` to regenerate the bundled file; a test checks that the
committed XML equals what this script writes, so the numbers below are the single source of truth.

Sources (numbers are facts; no third-party model XML was read or copied):

* Joint centres, joint-frame orientations, axes and ranges: Rajagopal et al. 2016, "Full-body
  musculoskeletal model for muscle-driven simulation of human gait", IEEE TBME 63(10) (the
  ``Rajagopal2016.osim`` generic model, 1.70 m / 75 kg), as transcribed in
  ``shared/reference/opensim_joint_definitions.txt``. Left-side hip and arm axes follow the mirrored
  convention of Hamner et al. 2010 (J Biomech 43(14)) so that a positive adduction/rotation means the
  same anatomical motion on both sides.
* The walker knee's coupled secondary motions are dropped: a 1-dof hinge about Rajagopal's knee axis
  at the femur-side joint location (the simplification the reference file notes).
* Neck joint (not in Rajagopal 2016) and head: de Leva 1996, "Adjustments to Zatsiorsky-Seluyanov's
  segment inertia parameters", J Biomech 29(9), Table 1 (male): trunk CERV-MIDH 603.3 mm, head
  VERT-CERV 242.9 mm; neck ranges from typical adult cervical range of motion (flexion/extension about
  +-60 deg, lateral bending +-45 deg, axial rotation +-80 deg).
* Segment masses: de Leva 1996 Table 4 (male) mass fractions of a 75 kg body; inertias are rough
  (kinematics never uses them; MuJoCo needs positive values to compile).
* Keypoint sites: the 87 BML-MoVi keypoints (Ghorbani et al. 2021) on the segments of
  ``movi87.csv``, placed anatomically by hand from the landmark descriptions for this skeleton.

Frames. Every segment frame is the OpenSim one (x forward, y up, z to the right) at zero pose. One
fixed rotation at the root (+90 deg about x) maps OpenSim's y-up ground to MuJoCo's z-up world {n}, so
``pelvis_ty`` is height, ``pelvis_tx`` forward, ``pelvis_tz`` lateral (world -y).

pytorch-kinematics supports one joint per body and ignores a joint's ``pos`` anchor, so each
multi-dof OpenSim joint becomes a chain of bodies with one hinge each (the intermediate bodies are
named ``<segment>__<coordinate>``), and every joint sits at its body's origin.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .names import COORDINATE_NAMES, KEYPOINT_NAMES, KEYPOINT_SEGMENT, SEGMENT_NAMES

MJCF_PATH = Path(__file__).with_name("pblfusion_body.xml")
BODY_MASS_KG = 75.0  # Rajagopal 2016 generic subject

PI_2 = 1.5707963300000001


def _frame_axis(euler_xyz: tuple[float, float, float], column: int, sign: float = 1.0) -> np.ndarray:
    """Axis ``column`` of an OpenSim joint frame given as XYZ body-fixed Euler angles (radians)."""
    return sign * Rotation.from_euler("XYZ", euler_xyz).as_matrix()[:, column]


X, Y, Z = np.eye(3)


@dataclass
class Dof:
    coordinate: str
    kind: str  # "hinge" | "slide"
    axis: np.ndarray
    range: tuple[float, float]


@dataclass
class Joint:
    """One OpenSim joint: the child segment, its location in the parent segment, its dofs in order."""

    child: str
    parent: str | None
    location: np.ndarray  # in the parent segment frame, metres (unscaled)
    dofs: list[Dof]
    source: str
    root_quat: tuple[float, ...] | None = None


# de Leva 1996 Table 4, male mass fractions (%). Trunk split UPT+MPT -> torso, LPT -> pelvis;
# foot split talus 40 %, calcn 45 %, toes 15 %; forearm split ulna/radius equally.
MASS_FRACTION = {
    "pelvis": 11.17, "torso": 15.96 + 16.33, "head": 6.94,
    "femur": 14.16, "tibia": 4.33, "talus": 0.548, "calcn": 0.6165, "toes": 0.2055,
    "humerus": 2.71, "ulna": 0.81, "radius": 0.81, "hand": 0.61,
}


def _side(name: str) -> str:
    return name.rsplit("_", 1)[1]


def _mirror(v, side: str) -> np.ndarray:
    """Right-side numbers are given; the left side mirrors z (OpenSim z points to the right)."""
    v = np.asarray(v, dtype=float)
    return v * np.array([1.0, 1.0, -1.0]) if side == "l" else v


def joints() -> list[Joint]:
    J: list[Joint] = []
    J.append(Joint(
        "pelvis", None, np.zeros(3),
        [Dof("pelvis_tx", "slide", X, (-5.0, 5.0)), Dof("pelvis_ty", "slide", Y, (-1.0, 2.0)),
         Dof("pelvis_tz", "slide", Z, (-3.0, 3.0)),
         Dof("pelvis_tilt", "hinge", Z, (-PI_2, PI_2)), Dof("pelvis_list", "hinge", X, (-PI_2, PI_2)),
         Dof("pelvis_rotation", "hinge", Y, (-PI_2, PI_2))],
        "Rajagopal 2016 ground_pelvis (translations in ground, then body-fixed Z-X-Y)",
        root_quat=(np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0)))
    for s in ("r", "l"):
        m = -1.0 if s == "l" else 1.0
        J.append(Joint(
            f"femur_{s}", "pelvis", _mirror([-0.056276, -0.07849, 0.07726], s),
            [Dof(f"hip_flexion_{s}", "hinge", Z, (-0.52359878, 2.0943951)),
             Dof(f"hip_adduction_{s}", "hinge", m * X, (-0.87266463, 0.52359878)),
             Dof(f"hip_rotation_{s}", "hinge", m * Y, (-0.6981317, 0.6981317))],
            "Rajagopal 2016 hip location/ranges; left axes mirrored as Hamner 2010"))
        knee_frame = (-1.64157, 1.44618, 1.5708) if s == "r" else (1.64157, -1.44618, 1.5708)
        J.append(Joint(
            f"tibia_{s}", f"femur_{s}", _mirror([-0.00809, -0.40796, -0.00275], s),
            [Dof(f"knee_angle_{s}", "hinge", _frame_axis(knee_frame, 0, m), (0.0, 2.0944))],
            "Rajagopal 2016 walker_knee: rotation1 axis (x of the joint frame), femur-side location"))
        ankle_frame = (0.175895, -0.105208, 0.0186622) if s == "r" else (-0.175895, 0.105208, 0.0186622)
        J.append(Joint(
            f"talus_{s}", f"tibia_{s}", _mirror([-0.01, -0.4, 0.0], s),
            [Dof(f"ankle_angle_{s}", "hinge", _frame_axis(ankle_frame, 2), (-0.6981317, 0.52359878))],
            "Rajagopal 2016 ankle PinJoint (z of the joint frame)"))
        st_frame = (-1.76819, 0.906223, 1.8196) if s == "r" else (1.76819, -0.906223, 1.8196)
        J.append(Joint(
            f"calcn_{s}", f"talus_{s}", _mirror([-0.04877, -0.04195, 0.00792], s),
            [Dof(f"subtalar_angle_{s}", "hinge", _frame_axis(st_frame, 2), (-0.34906585, 0.34906585))],
            "Rajagopal 2016 subtalar PinJoint (z of the joint frame)"))
        mtp_frame = (-3.14159, 0.619901, 0.0) if s == "r" else (-3.14159, -0.619901, 0.0)
        J.append(Joint(
            f"toes_{s}", f"calcn_{s}", _mirror([0.1788, -0.002, 0.00108], s),
            [Dof(f"mtp_angle_{s}", "hinge", _frame_axis(mtp_frame, 2), (-0.52359878, 0.52359878))],
            "Rajagopal 2016 mtp PinJoint (z of the joint frame)"))
    J.append(Joint(
        "torso", "pelvis", np.array([-0.1007, 0.0815, 0.0]),
        [Dof("lumbar_extension", "hinge", Z, (-PI_2, PI_2)), Dof("lumbar_bending", "hinge", X, (-PI_2, PI_2)),
         Dof("lumbar_rotation", "hinge", Y, (-PI_2, PI_2))],
        "Rajagopal 2016 back joint"))
    # Neck (C7/T1): de Leva CERV is 603.3 mm above the mid-hip point; the hip centres are 78.5 mm below
    # and the lumbar joint 81.5 mm above the pelvis origin -> 0.443 m above the lumbar joint; the joint
    # centre (vertebral body) sits ~5 cm anterior to the C7 spinous process.
    J.append(Joint(
        "head", "torso", np.array([-0.015, 0.43, 0.0]),
        [Dof("neck_extension", "hinge", Z, (-1.0472, 1.0472)), Dof("neck_bending", "hinge", X, (-0.7854, 0.7854)),
         Dof("neck_rotation", "hinge", Y, (-1.3963, 1.3963))],
        "de Leva 1996 trunk length; typical cervical range of motion"))
    for s in ("r", "l"):
        m = -1.0 if s == "l" else 1.0
        J.append(Joint(
            f"humerus_{s}", "torso", _mirror([0.003155, 0.3715, 0.17], s),
            [Dof(f"arm_flex_{s}", "hinge", Z, (-PI_2, PI_2)),
             Dof(f"arm_add_{s}", "hinge", m * X, (-2.0943951, PI_2)),
             Dof(f"arm_rot_{s}", "hinge", m * Y, (-PI_2, PI_2))],
            "Rajagopal 2016 acromial joint"))
        el_frame = (-0.0228627, 0.228018, 0.0051689) if s == "r" else (0.0228627, -0.228018, 0.0051689)
        J.append(Joint(
            f"ulna_{s}", f"humerus_{s}", _mirror([0.013144, -0.286273, -0.009595], s),
            [Dof(f"elbow_flex_{s}", "hinge", _frame_axis(el_frame, 2), (0.0, 2.618))],
            "Rajagopal 2016 elbow PinJoint"))
        ru_frame = (-1.56884, 0.056428, 1.53614) if s == "r" else (1.56884, -0.056428, 1.53614)
        J.append(Joint(
            f"radius_{s}", f"ulna_{s}", _mirror([-0.006727, -0.013007, 0.026083], s),
            [Dof(f"pro_sup_{s}", "hinge", _frame_axis(ru_frame, 2), (0.0, PI_2))],
            "Rajagopal 2016 radioulnar PinJoint"))
        wr_frame = (-1.5708, 0.0, -1.5708) if s == "r" else (1.5708, 0.0, 1.5708)
        J.append(Joint(
            f"hand_{s}", f"radius_{s}", _mirror([-0.008797, -0.235841, 0.01361], s),
            [Dof(f"wrist_flex_{s}", "hinge", _frame_axis(wr_frame, 0), (-1.22173048, 1.22173048)),
             Dof(f"wrist_dev_{s}", "hinge", _frame_axis(wr_frame, 1), (-0.43633231, 0.61086524))],
            "Rajagopal 2016 radius_hand UniversalJoint (x then y of the joint frame)"))
    return J


# Keypoint sites, right side / midline, in the segment frame at zero pose (x fwd, y up, z right), metres.
# Left-side sites mirror z. Read from the landmark column of movi87.csv; the skeleton is Rajagopal's.
_SITES_RIGHT = {
    # torso frame: origin at the lumbar joint (L5/S1 region), shoulders at y = 0.3715
    "backneck": (-0.065, 0.44, 0.0), "upperback": (-0.095, 0.32, 0.0), "clavicle": (0.07, 0.40, 0.0),
    "sternum": (0.13, 0.22, 0.0), "umbilicus": (0.17, 0.06, 0.0), "back": (-0.10, 0.12, 0.05),
    "shom": (0.0, 0.40, 0.18), "breast": (0.12, 0.28, 0.09), "waist": (0.03, 0.15, 0.14),
    "scapula": (-0.10, 0.31, 0.10), "thor": (0.0, 0.30, 0.0),
    # head frame: origin at the C7/T1 neck joint; vertex ~0.24 m above (de Leva VERT-CERV)
    "head": (0.04, 0.11, 0.0), "fronthead": (0.11, 0.17, 0.05), "backhead": (-0.06, 0.16, 0.05),
    "cheek": (0.10, 0.06, 0.05),
    # pelvis frame: origin between the ASIS (OpenSim convention)
    "asis": (0.015, 0.0, 0.125), "psis": (-0.155, 0.03, 0.045), "bum": (-0.13, -0.08, 0.09),
    "hip": (-0.056276, -0.07849, 0.07726), "mhip": (-0.056276, -0.07849, 0.0), "pelv": (-0.06, -0.04, 0.0),
    # femur frame: origin at the hip centre; knee 0.408 m below
    "thigh": (0.0, -0.12, 0.085), "frontthigh": (0.07, -0.22, 0.02), "frontinnerthigh": (0.05, -0.25, -0.04),
    # tibia frame: origin at the knee joint centre
    "knem": (0.0, 0.0, 0.05), "innerknee": (0.0, 0.0, -0.05), "kne": (0.0, 0.0, 0.0),
    "shin": (0.04, -0.15, 0.0),
    # talus frame: origin at the ankle joint centre
    "ankm": (-0.01, -0.01, 0.037), "ank": (0.0, 0.0, 0.0),
    # calcn frame: origin at the subtalar joint (heel); mtp joint at (0.179, -0.002, 0.001)
    "hee": (-0.015, 0.03, 0.0), "fifthmetatarsal": (0.155, 0.0, 0.05), "firstmetatarsal": (0.175, 0.0, -0.03),
    "foo": (0.09, 0.02, 0.0),
    # toes frame: origin at the mtp joint
    "toe": (0.055, 0.005, -0.025), "fourthtoe": (0.04, 0.0, 0.03),
    # humerus frame: origin at the glenohumeral centre (anatomical pose: palms forward)
    "upperarm": (0.0, -0.15, 0.045), "sho": (0.0, 0.0, 0.0),
    # ulna frame: origin at the elbow joint centre
    "elbm": (0.0, 0.0, 0.035), "elbinner": (0.0, 0.0, -0.04), "elb": (0.0, 0.0, 0.0),
    # radius frame: origin at the radio-ulnar joint
    "forearm": (0.0, -0.12, 0.02),
    # hand frame: origin at the wrist joint centre
    "wri": (0.0, 0.0, 0.0), "writhumbside": (0.0, -0.01, 0.035), "wripinkieside": (0.0, -0.01, -0.025),
    "fin": (0.0, -0.085, 0.005), "thumb": (0.02, -0.06, 0.04), "han": (0.0, -0.05, 0.0),
}


def site_position(name: str) -> np.ndarray:
    """Default position of keypoint ``name`` in its segment frame (metres)."""
    if name in _SITES_RIGHT:  # midline or virtual-without-side names
        return np.asarray(_SITES_RIGHT[name], dtype=float)
    side, base = {"l": "l", "r": "r"}[name[0]], name[1:]
    return _mirror(_SITES_RIGHT[base], side)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def _mass(segment: str) -> float:
    return BODY_MASS_KG * MASS_FRACTION[segment.split("_")[0]] / 100.0


def build_xml(segment_scale: dict[str, float] | None = None) -> str:
    """The MJCF text. ``segment_scale`` (tests only) scales every offset by the parent segment's factor
    and every site by its own segment's factor, i.e. the same rule as the differentiable kernel."""
    sc = {s: 1.0 for s in SEGMENT_NAMES} | (segment_scale or {})
    J = joints()
    children: dict[str | None, list[Joint]] = {}
    for j in J:
        children.setdefault(j.parent, []).append(j)
    sites_of: dict[str, list[str]] = {}
    for k in KEYPOINT_NAMES:
        sites_of.setdefault(KEYPOINT_SEGMENT[k], []).append(k)

    out: list[str] = []
    w = out.append
    w('<mujoco model="pblfusion_body">')
    w("  <!-- Generated by pblfusion/body/build_mjcf.py from published numbers; see that file for sources.")
    w("       40 OpenSim coordinates, 21 segments, 87 BML-MoVi keypoint sites. Do not edit by hand. -->")
    w('  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>')
    w('  <default><site size="0.008" rgba="0.9 0.3 0.2 1"/></default>')
    w("  <worldbody>")

    def emit(j: Joint, depth: int) -> None:
        pad = "  " * depth
        loc = j.location * (sc[j.parent] if j.parent else 1.0)
        w(f"{pad}<!-- {j.child}: {j.source} -->")
        opened = 0
        for i, d in enumerate(j.dofs):
            last = i == len(j.dofs) - 1
            name = j.child if last else f"{j.child}__{d.coordinate}"
            attrs = f'name="{name}"'
            if i == 0 and np.any(loc != 0):
                attrs += f' pos="{_fmt(loc)}"'
            if i == 0 and j.root_quat is not None:
                attrs += f' quat="{_fmt(j.root_quat)}"'
            p = pad + "  " * opened
            w(f"{p}<body {attrs}>")
            opened += 1
            if last:
                m = _mass(j.child)
                w(f'{p}  <inertial pos="0 0 0" mass="{m:.6g}" diaginertia="{_fmt([m * 0.01] * 3)}"/>')
            else:
                w(f'{p}  <inertial pos="0 0 0" mass="1e-4" diaginertia="1e-8 1e-8 1e-8"/>')
            w(f'{p}  <joint name="{d.coordinate}" type="{d.kind}" axis="{_fmt(d.axis)}" '
              f'range="{_fmt(d.range)}"/>')
        p = pad + "  " * opened
        for k in sites_of.get(j.child, []):
            w(f'{p}<site name="{k}" pos="{_fmt(site_position(k) * sc[j.child])}"/>')
        for c in children.get(j.child, []):
            emit(c, depth + opened)
        for i in reversed(range(opened)):
            w(pad + "  " * i + "</body>")

    for j in children[None]:
        emit(j, 2)
    w("  </worldbody>")
    w("</mujoco>")
    xml = "\n".join(out) + "\n"
    return xml


def _check(xml: str) -> None:
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    names = tuple(m.joint(i).name for i in range(m.njnt))
    assert names == COORDINATE_NAMES, names
    assert m.nsite == len(KEYPOINT_NAMES)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=MJCF_PATH)
    a = ap.parse_args()
    xml = build_xml()
    _check(xml)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(xml)
    tmp.replace(a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
