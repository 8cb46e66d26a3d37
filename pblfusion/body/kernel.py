"""The batched forward-kinematics kernel: pure functions of tensors.

The MJCF tree is one hinge or slide per body; consecutive bodies of one OpenSim joint form a short
*chain* ending in a segment. The kernel works in two stages, each vectorised over the batch and over
all segments at once:

1. Joint chains (local, no tree traversal). For dof k of a segment's chain, with fixed rotation A_k,
   unit axis a_k and K_k = [a_k]x:
       R_loc_k = A_k + sin(q) A_k K_k + (1 - cos q) A_k K_k^2      (hinge; Rodrigues: no singular point)
       t_loc_k = s pos_k + A_k a_k q                               (slide adds its displacement)
   composed as R_j = R_j R_loc_k, t_j += R_j t_loc_k, v_j += R_j A_k a_k qdot (hinge), giving the
   joint's rotation, translation and angular velocity in the parent segment's frame. Chains are
   sorted by length, so dof k touches a contiguous prefix of the segments.
2. Segment tree, one level per depth (6 levels): R_n = R_n,p R_j, p_n = p_n,p + R_n,p t_j,
   w_n = w_n,p + R_n,p v_j.

The angular velocity is exact (DESIGN §4), with no autodiff through the tree: it equals
``vee(R^T dR/dt)`` and ``mujoco.mj_objectVelocity``. Gathers use ``index_select`` (its backward,
``index_add_``, is several times faster on a CPU than advanced indexing's accumulate-put), and the 87
keypoints are one GEMM over the segment poses.

The world frames (stages 1 and 2, :func:`world_frames`) are differentiated by an analytic backward
(:mod:`pblfusion.body.kernel_backward`), not by autograd through the chain and tree products.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor


def take(x: Tensor, dim: int, idx: Tensor) -> Tensor:
    """``x`` indexed by ``idx`` along ``dim`` via index_select (its backward, index_add, is much faster
    on a CPU than advanced indexing's accumulate-put)."""
    return torch.index_select(x, dim, idx)


def mv3(A: Tensor, v: Tensor) -> Tensor:
    """(..., 3, 3) @ (..., 3)."""
    return (A @ v[..., None])[..., 0]


def mtv3(A: Tensor, v: Tensor) -> Tensor:
    """(..., 3, 3)^T @ (..., 3)."""
    return (A.transpose(-1, -2) @ v[..., None])[..., 0]


@dataclass(frozen=True)
class Tree:
    """Constant description of the kinematic tree (tensors of one dtype/device).

    S segments, L = longest joint chain, K keypoints. Segments appear in three orders: *chain order*
    (by chain length, descending), *depth order* (tree levels contiguous) and the public
    SEGMENT_NAMES order.
    """

    chain_len: tuple[int, ...]   # n_k: number of segments (a chain-order prefix) with a dof at step k
    levels: tuple[tuple[int, int], ...]  # depth-order [start, stop) per tree level
    A: Tensor              # (S, L, 3, 3) fixed rotation of the dof body in its parent
    B: Tensor              # (S, L, 3, 3) A K (zero for slides)
    C: Tensor              # (S, L, 3, 3) A K^2 (zero for slides)
    axis_slide: Tensor     # (S, L, 3) A a for slides (the axis in the dof body's parent frame), else 0
    axis_hinge: Tensor     # (S, L, 3) A a for hinges, else 0
    slot_dof: Tensor       # (D,) long: q column of every chain slot, step-major (k, then segment)
    slot_pos_segment: Tensor  # (D,) long: public index of the segment whose scale scales each slot's pos
    pos: Tensor            # (S, L, 3) dof body origin in its parent, unscaled
    chain_to_depth: Tensor  # (S,) long: depth-order position i holds chain-order segment chain_to_depth[i]
    parent_in_level: Tensor  # (S,) long, depth order: parent's index inside the previous level
    depth_to_public: Tensor  # (S,) long: public segment j is depth-order segment depth_to_public[j]
    site_segment: Tensor   # (K,) long, public index
    site_pos: Tensor       # (K, 3) unscaled site offsets in the segment frame
    scale_group: Tensor    # (S,) long, public order: scale parameter besides 'overall' (G = none)
    segment_index: Tensor  # (S,) long: index of each public segment in names.SEGMENT_NAMES

    def to(self, dtype: torch.dtype, device: torch.device | str | None = None) -> "Tree":
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Tensor):
                v = v.to(dtype=dtype, device=device) if v.is_floating_point() else v.to(device=device)
            kw[f.name] = v
        return Tree(**kw)


_SLOTS: dict[int, tuple] = {}


def _slot_constants(tree: Tree) -> tuple[Tensor, ...]:
    """The per-dof constants of every chain slot, slot order (step k, then segment), batch-last: A, B, C
    (3, 3, D, 1), axis_slide, axis_hinge, pos (3, D, 1). Cached per tree (trees are cached by the body
    model)."""
    hit = _SLOTS.get(id(tree))
    if hit is not None and hit[0] is tree:
        return hit[1]
    sizes = tree.chain_len
    out = []
    for x in (tree.A, tree.B, tree.C, tree.axis_slide, tree.axis_hinge, tree.pos):
        s = torch.cat([x[:n, k] for k, n in enumerate(sizes)], dim=0)      # (D, 3, 3) or (D, 3)
        out.append(s.permute(*range(1, s.dim()), 0)[..., None].contiguous())  # (3, 3, D, 1) or (3, D, 1)
    _SLOTS[id(tree)] = (tree, tuple(out))
    return _SLOTS[id(tree)][1]


def _mm(A: Tensor, X: Tensor) -> Tensor:
    """Batch-last 3x3 products: A (3, 3, n, B) @ X (3, c, n, B) -> (3, c, n, B). One broadcast multiply
    and one sum over contiguous rows of n*B numbers: several times faster on a CPU than ``bmm`` of n*B
    3x3 matrices, forward and backward (decisions.md, speed 2026-12-23)."""
    return (A[:, :, None] * X[None]).sum(1)


def forward_kinematics(tree: Tree, q: Tensor, qdot: Tensor | None = None,
                       seg_scale: Tensor | None = None, marker_offsets: Tensor | None = None,
                       positions: bool = True):
    """Batched FK.

    Args:
        q: (B, D) coordinates (radians / metres), D = number of dofs.
        qdot: (B, D) coordinate rates, or None.
        seg_scale: (S,) or (B, S) per-segment isotropic scale (public order), or None (= unscaled).
        marker_offsets: (K, 3) or (B, K, 3) metres in segment axes, added after scaling, or None.
        positions: False when only rotations (and angular velocities) are wanted: the translations are
            not computed, and keypoints and p_nb are returned as None.

    Returns:
        keypoints (B, K, 3) world; R_nb (B, S, 3, 3); p_nb (B, S, 3); w_b (B, S, 3) segment angular
        velocity in segment axes, or None. Segments in public order.

    Inside, every quantity is batch-last (rotations (3, 3, n, B), vectors (3, n, B)), so each 3x3
    product is elementwise work over contiguous rows (:func:`_mm`). The world frames of the segments
    (:func:`world_frames`) are one autograd node with an analytic backward
    (:mod:`pblfusion.body.kernel_backward`: world joint axes and lever arms); the gathers before it and
    the keypoints and body-axes angular velocities after it are ordinary autograd.
    """
    from .kernel_backward import WorldFrames

    Bsz = q.shape[0]
    _, _, _, _, _, pos_s = _slot_constants(tree)
    q_s = take(q.T, 0, tree.slot_dof)                                     # (D, B)
    qd_s = take(qdot.T, 0, tree.slot_dof) if qdot is not None else None
    pos = None
    if positions:
        pos = pos_s
        if seg_scale is not None:
            ps = take(seg_scale, -1, tree.slot_pos_segment)               # (D,) or (B, D)
            pos = pos_s * (ps[:, None] if ps.dim() == 1 else ps.T)
    R_s, TV_n = WorldFrames.apply(tree, q_s, qd_s, pos)                  # (3, 3, S, B), (3, c, S, B)
    R_nb = R_s.permute(3, 2, 0, 1).contiguous()                           # (B, S, 3, 3)
    if not positions:  # TV holds the angular velocity only
        return None, R_nb, None, (_mtv(R_s, TV_n[:, 0]) if qdot is not None else None)
    p_s = TV_n[:, 0]                                                      # (3, S, B)
    p_nb = p_s.permute(2, 1, 0).contiguous()
    w_b = _mtv(R_s, TV_n[:, 1]) if qdot is not None else None

    # ---- keypoints ----------------------------------------------------------------------------------
    ss = tree.site_segment
    site_pos = tree.site_pos
    if seg_scale is not None:
        site_pos = site_pos * take(seg_scale, -1, ss)[..., None]
    if marker_offsets is not None:
        site_pos = site_pos + marker_offsets
    if site_pos.shape[-2] == 0:
        keypoints = p_nb.new_zeros(Bsz, 0, 3)
    elif site_pos.dim() == 2:
        # Shared site positions: keypoints are one linear map of the segment poses [R | p], i.e. a
        # single GEMM (K, S*4) @ (S*4, 3*B) instead of gathering a 3x3 matrix per keypoint.
        K, S = site_pos.shape[0], R_s.shape[2]
        M = torch.zeros(K, S, 4, dtype=site_pos.dtype, device=site_pos.device)
        M = M.index_put((torch.arange(K, device=ss.device), ss),
                        torch.cat([site_pos, torch.ones_like(site_pos[:, :1])], dim=-1))
        T = torch.cat([R_s, p_s[:, None]], dim=1)                         # (3, 4, S, B)
        X = T.permute(2, 1, 0, 3).reshape(S * 4, 3 * Bsz)
        # (B, K, 3) as a view of the (K, 3, B) product: consumers that work batch-last
        # (losses.video_residuals) permute it back for free; .contiguous() where a copy is needed
        keypoints = (M.reshape(K, S * 4) @ X).view(K, 3, Bsz).permute(2, 0, 1)
    else:
        keypoints = take(p_nb, 1, ss) + mv3(take(R_nb, 1, ss), site_pos)
    return keypoints, R_nb, p_nb, w_b


def world_frames(tree: Tree, q_s: Tensor, qd_s: Tensor | None, pos: Tensor | None, keep: bool = False):
    """The segments' world frames from the chain slots' coordinates (no autograd needed inside).

    q_s, qd_s: (D, B) every chain slot's coordinate and rate (slot order), qd_s None without rates;
    pos: (3, D, 1 | B) every slot's (scaled) origin offset in its parent, None without positions.
    Returns R (3, 3, S, B) world rotations and TV (3, c, S, B) the columns [p, w] (world position,
    world angular velocity; c = 0, 1 or 2 as positions / rates are asked for), public order, and, with
    ``keep``, what the analytic backward needs: per slot the rotation before it within its chain
    (3, 3, D, B) and the chain's [t, v] after it (3, c, D, B); per segment, depth order, the parent's
    world frame (R (3, 3, S, B), TV (3, c, S, B)) and the segment's own (R, TV).
    """
    Bsz = q_s.shape[1]
    # ---- stage 1: joint chains, chain order -------------------------------------------------------
    # The local rotations and translations of all slots are computed at once, then split per step
    # (split/cat instead of slicing).
    sizes = list(tree.chain_len)
    A_s, B_s, C_s, slide_s, hinge_s, _ = _slot_constants(tree)
    R_locs = (A_s + torch.sin(q_s) * B_s + (1.0 - torch.cos(q_s)) * C_s).split(sizes, dim=2)  # B = C = 0 for slides
    cols = []  # t (translation) and v (angular velocity) share every rotation they are multiplied by,
    # so they travel together as the columns of one (3, 1|2, n, B) tensor: one product, not two.
    if pos is not None:
        cols.append((pos + slide_s * q_s).expand(3, -1, Bsz))
    if qd_s is not None:
        cols.append(hinge_s * qd_s)
    TV_locs = torch.stack(cols, dim=1).split(sizes, dim=2) if cols else None
    R = TV = None
    done_R, done_TV = [], []
    before_R, after_TV = [], []
    for k, n in enumerate(sizes):
        if k > 0 and n < sizes[k - 1]:  # segments [n, n_prev) finished at step k-1
            m = sizes[k - 1] - n
            R, Rd = R.split([n, m], dim=2)
            done_R.append(Rd)
            if TV is not None:
                TV, TVd = TV.split([n, m], dim=2)
                done_TV.append(TVd)
        if k == 0:
            R, TV = R_locs[0], (TV_locs[0] if TV_locs is not None else None)
            if keep:
                before_R.append(torch.eye(3, dtype=q_s.dtype, device=q_s.device)[:, :, None, None].expand(3, 3, n, Bsz))
        else:
            if keep:
                before_R.append(R)
            if TV is not None:
                TV = TV + _mm(R, TV_locs[k])
            R = _mm(R, R_locs[k])
        if keep and TV is not None:
            after_TV.append(TV)
    done_R.append(R)
    if TV is not None:
        done_TV.append(TV)
    # chain order, then depth order
    c2d = tree.chain_to_depth
    R_j = take(torch.cat(done_R[::-1], dim=2), 2, c2d)
    TV_j = take(torch.cat(done_TV[::-1], dim=2), 2, c2d) if TV is not None else None

    # ---- stage 2: segment tree, depth order -------------------------------------------------------
    lsz = [b - a for a, b in tree.levels]
    R_l = R_j.split(lsz, dim=2)
    TV_l = TV_j.split(lsz, dim=2) if TV_j is not None else None
    Rs, TVs = [R_l[0]], ([TV_l[0]] if TV_l is not None else None)
    par_R, par_TV = [], []
    for li in range(1, len(lsz)):
        a, b = tree.levels[li]
        par = tree.parent_in_level[a:b]
        Rp = take(Rs[-1], 2, par)
        if TVs is not None:
            TVp = take(TVs[-1], 2, par)
            TVs.append(TVp + _mm(Rp, TV_l[li]))
            if keep:
                par_TV.append(TVp)
        Rs.append(_mm(Rp, R_l[li]))
        if keep:
            par_R.append(Rp)
    d2p = tree.depth_to_public
    R_d = torch.cat(Rs, dim=2)
    TV_d = torch.cat(TVs, dim=2) if TVs is not None else None
    R_out = take(R_d, 2, d2p)                                             # (3, 3, S, B)
    TV_out = take(TV_d, 2, d2p) if TV_d is not None else R_out.new_zeros(3, 0, R_out.shape[2], Bsz)
    if not keep:
        return R_out, TV_out, None
    n0 = lsz[0]
    eye = torch.eye(3, dtype=q_s.dtype, device=q_s.device)[:, :, None, None].expand(3, 3, n0, Bsz)
    saved = {"before_R": torch.cat(before_R, dim=2), "par_R": torch.cat([eye, *par_R], dim=2), "R_d": R_d}
    if TV_d is not None:
        saved["after_TV"] = torch.cat(after_TV, dim=2)
        saved["par_TV"] = torch.cat([TV_d.new_zeros(3, TV_d.shape[1], n0, Bsz), *par_TV], dim=2)
        saved["TV_d"] = TV_d
    return R_out, TV_out, saved


def _mtv(R_s: Tensor, v: Tensor) -> Tensor:
    """Batch-last R^T v: R_s (3, 3, S, B), v (3, S, B) -> (B, S, 3)."""
    return (R_s * v[:, None]).sum(0).permute(2, 1, 0).contiguous()
