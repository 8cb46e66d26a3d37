"""The public body model: ``BodyModel.load()(q, qdot, scale, marker_offsets) -> Kinematics``.

The MJCF is parsed by pytorch-kinematics (the loader the project standardised on); its parsed frame
tree is flattened into the constant :class:`~pblfusion.body.kernel.Tree` the fast kernel runs on. Two
facts about pytorch-kinematics 0.10 shape this module (measured, see docs/decisions.md):

* with mujoco >= 3.3/4.x its ``JOINT_TYPE_MAP`` is keyed by ``mjtJoint`` enum objects whose hash no
  longer matches the ``int32`` joint types the model reports, so every joint raises ``KeyError``.
  :func:`build_pk_chain` re-keys the map by ``int`` before parsing (no other behaviour changes);
* it supports one joint per body and ignores a joint's ``pos`` anchor: the bundled MJCF is written in
  that form (chains of one-hinge bodies, anchors at body origins), and :func:`_tree_from_chain`
  asserts it, so a model that breaks the assumption fails loudly instead of silently.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from . import kernel
from .build_mjcf import MJCF_PATH
from .names import (COORDINATE_NAMES, KEYPOINT_NAMES, KEYPOINT_SET, SCALE_NAMES, SEGMENT_NAMES, SEGMENT_SCALE_GROUP,
                    TRANSLATION_COORDINATES)

N_COORD, N_SEG, N_SCALE = len(COORDINATE_NAMES), len(SEGMENT_NAMES), len(SCALE_NAMES)


@dataclass
class Kinematics:
    """Output of :class:`BodyModel` for a batch of leading shape ``(...)``."""

    keypoints: Tensor                          #: (..., 87, 3) metres, world {n}
    segment_rotations: Tensor                  #: (..., 21, 3, 3) R_nb
    segment_positions: Tensor                  #: (..., 21, 3) segment origins, metres, world {n}
    segment_angular_velocity: Tensor | None    #: (..., 21, 3) rad/s in segment axes (needs qdot)


@contextlib.contextmanager
def _default_dtype(dtype: torch.dtype):
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def build_pk_chain(xml: str, dtype: torch.dtype = torch.float64):
    """Parse MJCF text with pytorch-kinematics, working around its mujoco 4 joint-type lookup."""
    import pytorch_kinematics as pk
    import pytorch_kinematics.mjcf as pk_mjcf

    pk_mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in pk_mjcf.JOINT_TYPE_MAP.items()}
    with _default_dtype(dtype):
        chain = pk.build_chain_from_mjcf(xml)
    return chain.to(dtype=dtype)


def _mj_rotation(quat_wxyz) -> Tensor:
    import mujoco

    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat_wxyz, dtype=np.float64))
    return torch.tensor(R.reshape(3, 3))


def _tree_from_chain(chain, mj, segments: tuple[str, ...] | None = None) -> tuple[kernel.Tree, list[str]]:
    """Flatten pytorch-kinematics' frame tree into the kernel's level-sorted arrays.

    The structure (parents, joint types, joint names, site attachment) is pytorch-kinematics'. The
    numbers are read from the compiled ``mujoco.MjModel`` ``mj`` in float64, because pytorch-kinematics
    0.10 builds its ``Transform3d`` offsets in float32 at parse time (1.4e-8 m error against
    ``mj_kinematics``, measured); the two are checked against each other here.

    ``segments`` restricts the tree to those segments and their ancestors (no keypoints): the IMU
    predictions need only pelvis -> femur -> tibia, a seventh of the full tree's work.
    """
    bodies = []  # (depth, name, parent_name, pos, R, axis, joint_type, coordinate)
    sites = {}   # site name -> (body name, pos)
    seg_set = set(SEGMENT_NAMES)

    def walk(frame, parent_name, depth):
        for ch in frame.children:
            jt = ch.joint.joint_type
            M = ch.link.offset.get_matrix()[0].to(torch.float64)
            if jt == "fixed" and not ch.children and ch.name in KEYPOINT_NAMES:
                pos = torch.tensor(mj.site(ch.name).pos.copy())
                assert torch.allclose(M[:3, :3], torch.eye(3, dtype=M.dtype))
                assert torch.allclose(M[:3, 3], pos, atol=1e-6)
                sites[ch.name] = (parent_name, pos)
                continue
            if jt not in ("revolute", "prismatic"):
                raise ValueError(f"body {ch.name!r}: joint type {jt!r}; the kernel needs one hinge or slide "
                                 "per body")
            J = ch.joint.offset.get_matrix()[0]
            if not torch.allclose(J, torch.eye(4, dtype=J.dtype)):
                raise ValueError(f"joint {ch.joint.name!r} has a pos/anchor offset, which pytorch-kinematics "
                                 "ignores; put joints at their body origin")
            mb, mjnt = mj.body(ch.name), mj.joint(ch.joint.name)
            pos, R, axis = torch.tensor(mb.pos.copy()), _mj_rotation(mb.quat), torch.tensor(mjnt.axis.copy())
            assert torch.allclose(M[:3, 3], pos, atol=1e-6) and torch.allclose(M[:3, :3], R, atol=1e-6)
            assert torch.allclose(ch.joint.axis.to(torch.float64), axis, atol=1e-6)
            bodies.append((depth, ch.name, parent_name, pos, R, axis, jt, ch.joint.name))
            walk(ch, ch.name, depth + 1)

    walk(chain._root, None, 0)
    byname = {b[1]: b for b in bodies}

    def segment_of(body: str) -> str:
        return body.split("__")[0]

    for b in bodies:
        if segment_of(b[1]) not in seg_set:
            raise ValueError(f"body {b[1]!r} belongs to no segment of {SEGMENT_NAMES}")
    for k in KEYPOINT_NAMES:  # sites must hang on the segment body itself, not on a dof body
        if sites[k][0] not in seg_set:
            raise ValueError(f"site {k!r} is attached to {sites[k][0]!r}, not to a segment body")

    # Each segment's chain: its dof bodies from the joint's first dof down to the segment body.
    chains, parent_seg = {}, {}
    for sname in SEGMENT_NAMES:
        c, cur = [], sname
        while cur is not None and segment_of(cur) == sname:
            c.append(byname[cur])
            cur = byname[cur][2]
        chains[sname] = c[::-1]
        parent_seg[sname] = None if cur is None else segment_of(cur)
    if segments is None:
        keep = list(SEGMENT_NAMES)
    else:
        want = set()
        for n in segments:
            while n is not None:
                want.add(n)
                n = parent_seg[n]
        keep = [n for n in SEGMENT_NAMES if n in want]
    site_names = KEYPOINT_NAMES if segments is None else ()
    pub = {n: i for i, n in enumerate(keep)}
    # chain order: longest chain first (stable), so dof k of every chain is a contiguous prefix
    chain_order = sorted(keep, key=lambda n: -len(chains[n]))
    L = len(chains[chain_order[0]])
    chain_len = tuple(sum(1 for n in chain_order if len(chains[n]) > k) for k in range(L))
    # depth order: tree levels contiguous
    depth = {}
    for n in keep:
        d, cur = 0, n
        while parent_seg[cur] is not None:
            d, cur = d + 1, parent_seg[cur]
        depth[n] = d
    depth_order = sorted(keep, key=lambda n: depth[n])
    levels, start = [], 0
    for d in range(max(depth.values()) + 1):
        cnt = sum(1 for n in depth_order if depth[n] == d)
        levels.append((start, start + cnt))
        start += cnt
    if parent_seg[depth_order[0]] is not None or levels[0] != (0, 1):
        raise ValueError("the model must have a single root segment")

    S = len(keep)
    dof = torch.zeros(S, L, dtype=torch.long)
    hinge = torch.zeros(S, L, dtype=torch.bool)
    A = torch.eye(3, dtype=torch.float64).repeat(S, L, 1, 1)
    axes = torch.zeros(S, L, 3, dtype=torch.float64)
    pos = torch.zeros(S, L, 3, dtype=torch.float64)
    pos_segment = torch.zeros(S, L, dtype=torch.long)
    for i, n in enumerate(chain_order):
        for k, b in enumerate(chains[n]):
            dof[i, k] = COORDINATE_NAMES.index(b[7])
            hinge[i, k] = b[6] == "revolute"
            A[i, k], axes[i, k], pos[i, k] = b[4], b[5] / b[5].norm(), b[3]
            par = b[2]
            pos_segment[i, k] = pub[segment_of(par)] if par is not None else pub[n]
    K = torch.zeros(S, L, 3, 3, dtype=torch.float64)
    ax, ay, az = axes.unbind(-1)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -az, ay, -ax
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = az, -ay, ax
    h = hinge[..., None, None]
    G = len(SCALE_NAMES)
    tree = kernel.Tree(
        chain_len=chain_len,
        levels=tuple(levels),
        A=A,
        B=torch.where(h, A @ K, torch.zeros_like(A)),
        C=torch.where(h, A @ K @ K, torch.zeros_like(A)),
        axis_slide=torch.where(hinge[..., None], 0.0, (A @ axes[..., None])[..., 0]),
        axis_hinge=torch.where(hinge[..., None], (A @ axes[..., None])[..., 0], 0.0),
        slot_dof=torch.cat([dof[:n, k] for k, n in enumerate(chain_len)]),
        slot_pos_segment=torch.cat([pos_segment[:n, k] for k, n in enumerate(chain_len)]),
        pos=pos,
        chain_to_depth=torch.tensor([chain_order.index(n) for n in depth_order]),
        parent_in_level=torch.tensor(
            [0 if depth[n] == 0 else depth_order.index(parent_seg[n]) - levels[depth[n] - 1][0]
             for n in depth_order]),
        depth_to_public=torch.tensor([depth_order.index(n) for n in keep]),
        site_segment=torch.tensor([pub[segment_of(sites[k][0])] for k in site_names], dtype=torch.long),
        site_pos=(torch.stack([sites[k][1] for k in site_names]) if site_names
                  else torch.zeros(0, 3, dtype=torch.float64)),
        scale_group=torch.tensor([G if SEGMENT_SCALE_GROUP[n] is None else SCALE_NAMES.index(SEGMENT_SCALE_GROUP[n])
                                  for n in keep]),
        segment_index=torch.tensor([SEGMENT_NAMES.index(n) for n in keep]),
    )
    return tree, [b[1] for b in bodies]


class BodyModel(nn.Module):
    """Differentiable OpenSim-style body: 40 coordinates, 21 segments, 87 keypoints, 8 scale groups.

    ``body(q, qdot=None, scale=None, marker_offsets=None)`` with ``q`` of shape ``(..., 40)`` in model
    order (== MuJoCo ``qpos`` of :attr:`mjcf_path`), radians and metres. ``scale`` is ``(8,)`` or
    ``(..., 8)`` (:data:`~pblfusion.body.names.SCALE_NAMES`; ones = the unscaled model), and
    ``marker_offsets`` ``(87, 3)`` or ``(..., 87, 3)`` metres in segment axes, added after scaling.
    Gradients flow to all four inputs. Works in float32 and float64 (follows ``q``'s dtype).
    """

    coordinate_names = COORDINATE_NAMES
    segment_names = SEGMENT_NAMES
    keypoint_names = KEYPOINT_NAMES
    scale_names = SCALE_NAMES

    def __init__(self, mjcf_path: str | Path = MJCF_PATH, keypoint_set: str = KEYPOINT_SET):
        super().__init__()
        self.mjcf_path = Path(mjcf_path)
        xml = self.mjcf_path.read_text()
        self.pk_chain = build_pk_chain(xml)
        import mujoco

        m = mujoco.MjModel.from_xml_string(xml)
        self._mj = m
        self._tree64, self.body_names = _tree_from_chain(self.pk_chain, m)
        #: the keypoint set whose sites ``forward`` returns (bml_movi_87: the MJCF's sites)
        self.keypoint_set = keypoint_set
        if keypoint_set != KEYPOINT_SET:
            from .keypoint_sites import sites

            names, segs, pos = sites(keypoint_set)
            self.keypoint_names = names
            self._tree64 = dataclasses.replace(
                self._tree64, site_segment=torch.tensor([SEGMENT_NAMES.index(g) for g in segs]),
                site_pos=torch.tensor(pos, dtype=torch.float64))
        self._trees: dict = {}
        self._subtrees64: dict = {}
        self._picks: dict = {}  # (segments, id(subtree)) -> the segments' columns of segment_kinematics
        self.coordinate_ranges = torch.tensor(
            np.stack([m.joint(n).range for n in COORDINATE_NAMES]), dtype=torch.float64)  #: (40, 2)
        self.is_translation = torch.tensor([n in TRANSLATION_COORDINATES for n in COORDINATE_NAMES])
        # Height of the pelvis origin above the lowest keypoint when standing in the zero pose.
        kin = self(torch.zeros(1, N_COORD, dtype=torch.float64))
        self.standing_pelvis_height = float(-kin.keypoints[0, :, 2].min())

    @classmethod
    def load(cls, mjcf_path: str | Path | None = None, keypoint_set: str = KEYPOINT_SET) -> "BodyModel":
        """The bundled model (or another MJCF of the same structure), with the sites of ``keypoint_set``."""
        return cls(MJCF_PATH if mjcf_path is None else mjcf_path, keypoint_set)

    def tree(self, dtype: torch.dtype, device) -> kernel.Tree:
        key = (dtype, str(device))
        if key not in self._trees:
            self._trees[key] = self._tree64.to(dtype, device)
        return self._trees[key]

    def subtree(self, segments: tuple[str, ...], dtype: torch.dtype, device) -> kernel.Tree:
        """The tree restricted to ``segments`` and their ancestors (cached)."""
        segments = tuple(segments)
        if segments not in self._subtrees64:
            bad = [s for s in segments if s not in SEGMENT_NAMES]
            if bad:
                raise ValueError(f"unknown segments {bad}; the model has {SEGMENT_NAMES}")
            self._subtrees64[segments] = _tree_from_chain(self.pk_chain, self._mj, segments)[0]
        key = (segments, dtype, str(device))
        if key not in self._trees:
            self._trees[key] = self._subtrees64[segments].to(dtype, device)
        return self._trees[key]

    def segment_kinematics(self, q: Tensor, segments: tuple[str, ...], qdot: Tensor | None = None,
                           scale: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Rotations R_nb (..., M, 3, 3) and angular velocities w_b (..., M, 3) of ``segments`` only.

        Same numbers as :meth:`forward` for those segments, on the smallest tree that reaches them.
        """
        _check(q, "q", (N_COORD,))
        lead = q.shape[:-1]
        t = self.subtree(tuple(segments), q.dtype, q.device)
        Bsz = int(np.prod(lead)) if len(lead) else 1
        seg = None
        if scale is not None:
            _check(scale, "scale", (N_SCALE,))
            seg = torch.index_select(self.segment_scales(scale.to(q.dtype)), -1, t.segment_index)
            if seg.dim() > 1:
                seg = seg.expand(*lead, seg.shape[-1]).reshape(Bsz, -1)
        qd = None
        if qdot is not None:
            _check(qdot, "qdot", (N_COORD,))
            qd = qdot.reshape(Bsz, N_COORD)
        _, R, _, w = kernel.forward_kinematics(t, q.reshape(Bsz, N_COORD), qd, seg, None, positions=False)
        pick = self._picks.get((segments, id(t)))
        if pick is None:
            names = [SEGMENT_NAMES[i] for i in t.segment_index]
            pick = self._picks[(segments, id(t))] = torch.tensor([names.index(s) for s in segments], device=q.device)
        # index_select, not advanced indexing: its backward (index_add) is much faster on a CPU
        R = torch.index_select(R, 1, pick).reshape(*lead, len(segments), 3, 3)
        if w is not None:
            w = torch.index_select(w, 1, pick).reshape(*lead, len(segments), 3)
        return R, w

    def neutral_pose(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """(40,) zero pose standing with the lowest keypoint at z = 0."""
        q = torch.zeros(N_COORD, dtype=dtype)
        q[COORDINATE_NAMES.index("pelvis_ty")] = self.standing_pelvis_height
        return q

    def segment_scales(self, scale: Tensor) -> Tensor:
        """(..., 8) scale parameters -> (..., 21) per-segment isotropic scale (overall x group)."""
        t = self.tree(scale.dtype, scale.device)
        ext = torch.cat([scale, torch.ones_like(scale[..., :1])], dim=-1)
        return ext[..., :1] * ext[..., t.scale_group]

    def forward(self, q: Tensor, qdot: Tensor | None = None, scale: Tensor | None = None,
                marker_offsets: Tensor | None = None) -> Kinematics:
        _check(q, "q", (N_COORD,))
        lead = q.shape[:-1]
        if qdot is not None:
            _check(qdot, "qdot", (N_COORD,))
            if qdot.shape != q.shape:
                raise ValueError(f"qdot must have the shape of q {tuple(q.shape)}, got {tuple(qdot.shape)}")
        t = self.tree(q.dtype, q.device)
        Bsz = int(np.prod(lead)) if len(lead) else 1
        qf = q.reshape(Bsz, N_COORD)
        qdf = qdot.reshape(Bsz, N_COORD) if qdot is not None else None
        seg = None
        if scale is not None:
            _check(scale, "scale", (N_SCALE,))
            seg = self.segment_scales(scale.to(q.dtype))
            if seg.dim() > 1:
                seg = seg.expand(*lead, N_SEG).reshape(Bsz, N_SEG)
        off = None
        K = len(self.keypoint_names)
        if marker_offsets is not None:
            _check(marker_offsets, "marker_offsets", (K, 3))
            off = marker_offsets.to(q.dtype)
            if off.dim() > 2:
                off = off.expand(*lead, K, 3).reshape(Bsz, K, 3)
        kp, R, p, w = kernel.forward_kinematics(t, qf, qdf, seg, off)
        return Kinematics(
            keypoints=kp.reshape(*lead, K, 3),
            segment_rotations=R.reshape(*lead, N_SEG, 3, 3),
            segment_positions=p.reshape(*lead, N_SEG, 3),
            segment_angular_velocity=None if w is None else w.reshape(*lead, N_SEG, 3),
        )

    def summary(self) -> str:
        r = self.coordinate_ranges
        lines = [f"pblfusion body model: {self.mjcf_path}",
                 f"  {len(COORDINATE_NAMES)} coordinates, {len(SEGMENT_NAMES)} segments, "
                 f"{len(KEYPOINT_NAMES)} keypoints, {len(SCALE_NAMES)} scale groups "
                 f"({', '.join(SCALE_NAMES)})",
                 f"  kinematic tree: {len(self.body_names)} one-dof bodies; {len(SEGMENT_NAMES)} segments in "
                 f"{len(self._tree64.levels)} levels, joint chains up to {len(self._tree64.chain_len)} dofs",
                 f"  standing: pelvis origin {self.standing_pelvis_height:.3f} m above the lowest keypoint"]
        kin = self(self.neutral_pose(torch.float64)[None])
        z = kin.keypoints[0, :, 2]
        lines.append(f"  head centre {float(z[KEYPOINT_NAMES.index('head')]):.3f} m, "
                     f"front of head {float(z[KEYPOINT_NAMES.index('lfronthead')]):.3f} m above the floor")
        lines.append("  coordinate            range")
        for i, n in enumerate(COORDINATE_NAMES):
            unit = "m" if n in TRANSLATION_COORDINATES else "deg"
            lo, hi = r[i].tolist()
            if unit == "deg":
                lo, hi = np.degrees(lo), np.degrees(hi)
            lines.append(f"    {n:<20s} [{lo:8.2f}, {hi:8.2f}] {unit}")
        return "\n".join(lines)


def _check(x: Tensor, name: str, trailing: tuple[int, ...]) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    n = len(trailing)
    if x.dim() < n or tuple(x.shape[-n:]) != trailing:
        exp = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise ValueError(f"{name} must have shape {exp}, got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {x.dtype}")
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        cols = torch.nonzero(bad.reshape(-1, *trailing).any(0)).flatten().tolist()[:8]
        raise ValueError(f"{name} has {int(bad.sum())} non-finite values (NaN/inf), shape {tuple(x.shape)}, "
                         f"first at trailing index {cols}")
