"""The analytic backward of the kinematics kernel's world frames (:func:`pblfusion.body.kernel.world_frames`).

Instead of autograd's chain of 3x3 products backwards through every chain step and tree level, the
gradient of every chain slot's coordinate comes from the slot's world joint axis a, origin o and the
world angular velocity w_up of the frame it turns, and from sums over the segment subtree below it:

* rotating dof i by dq turns everything below it about a_i through o_i: a world point x moves by
  a_i x (x - o_i) dq, a world rotation R by [a_i]x R dq, and every world joint axis below it likewise, so
  a segment's world angular velocity w moves by a_i x (w - w_up_i) dq;
* hence, with per segment F = dL/dp, H = dL/dw and the moment M = p x F + w x H + tau, where
  tau = vee(X - X^T) with X = G R^T (G = dL/dR, so that <G, [a]x R> = a . tau), each summed over the
  subtree S(i) of the slot's segment:

      dL/dq_i  = a_i . (M_S - o_i x F_S - w_up_i x H_S)      (hinge)
      dL/dq_i  = a_i . F_S                                  (slide)
      dL/dqd_i = a_i . H_S                                  (hinge; a slide's rate moves nothing)
      dL/dpos_i = R_i^T F_S                                 (the slot's origin offset, R_i its frame)

Subtree sums are one index_add per tree level (6), the per-slot quantities a handful of batch-last
vector ops over all slots at once. Tested against autograd through the same forward
(tests/test_kernel_backward.py: gradcheck in float64, and equality with the autograd gradients).

First-order reverse mode only: no double backward and no forward-mode (jvp) rule. Nothing in pblfusion
differentiates the kinematics twice or in forward mode (the trajectories' time derivatives are in closed
form or a jvp of the trajectory alone, and the angular velocity is computed exactly by the kernel).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .kernel import Tree, _mm, _slot_constants, take, world_frames

_CONSTS: dict[int, tuple] = {}


def _constants(tree: Tree) -> dict:
    """Per tree (cached): the inverse of depth_to_public, each slot's segment in depth order, the slots'
    axes (3, D, 1) and hinge / slide masks (D, 1)."""
    hit = _CONSTS.get(id(tree))
    if hit is not None and hit[0] is tree:
        return hit[1]
    _, _, _, slide_s, hinge_s, _ = _slot_constants(tree)
    d2p, c2d = tree.depth_to_public, tree.chain_to_depth
    dev = d2p.device
    inv_d2p = torch.empty_like(d2p)
    inv_d2p[d2p] = torch.arange(len(d2p), device=dev)
    depth_of_chain = torch.empty_like(c2d)
    depth_of_chain[c2d] = torch.arange(len(c2d), device=dev)
    slot_chain = torch.cat([torch.arange(n, device=dev) for n in tree.chain_len])
    hinge = (hinge_s != 0).any(0).to(hinge_s.dtype)                       # (D, 1)
    slide = (slide_s != 0).any(0).to(slide_s.dtype)
    c = {"inv_d2p": inv_d2p, "slot_depth": depth_of_chain[slot_chain], "axis": hinge_s + slide_s,
         "hinge": hinge, "slide": slide}
    _CONSTS[id(tree)] = (tree, c)
    return c


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """a x b of batch-last vectors (3, ...): row ops (linalg.cross along dim 0 measured ~5x slower)."""
    return torch.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


class WorldFrames(torch.autograd.Function):
    """(tree, q_s (D, B), qd_s (D, B) | None, pos (3, D, 1 | B) | None) -> (R (3, 3, S, B), TV (3, c, S, B)):
    :func:`~pblfusion.body.kernel.world_frames` with the analytic backward of the module docstring."""

    @staticmethod
    def forward(ctx, tree: Tree, q_s: Tensor, qd_s: Tensor | None, pos: Tensor | None):
        keep = any(ctx.needs_input_grad)
        R, TV, saved = world_frames(tree, q_s, qd_s, pos, keep=keep)
        ctx.tree = tree
        ctx.rates, ctx.positions = qd_s is not None, pos is not None
        ctx.pos_shape = None if pos is None else pos.shape
        if keep:
            ctx.keys = tuple(saved)
            ctx.save_for_backward(*saved.values())
        return R, TV

    @staticmethod
    def backward(ctx, gR: Tensor, gTV: Tensor):
        tree, rates, positions = ctx.tree, ctx.rates, ctx.positions
        sv = dict(zip(ctx.keys, ctx.saved_tensors))
        c = _constants(tree)
        R_d = sv["R_d"]
        gR_d = take(gR, 2, c["inv_d2p"])
        # tau = vee of the antisymmetric part of X = G R^T (doubled): <[a]x, X> = a . tau
        X = (gR_d[:, None] * R_d[None]).sum(2)                           # X[i, k] = sum_j G[i, j] R[k, j]
        M = torch.stack([X[2, 1] - X[1, 2], X[0, 2] - X[2, 0], X[1, 0] - X[0, 1]])  # (3, S, B)
        cols = []
        if positions or rates:
            gTV_d = take(gTV, 2, c["inv_d2p"])
            TV_d = sv["TV_d"]
            if positions:
                F = gTV_d[:, 0]
                M = M + _cross(TV_d[:, 0], F)
                cols.append(F)
            if rates:
                H = gTV_d[:, -1]
                M = M + _cross(TV_d[:, -1], H)
                cols.append(H)
        Z = torch.stack([M, *cols], dim=1)                                # (3, z, S, B) depth order
        # subtree sums, deepest level first
        lsz = [b - a for a, b in tree.levels]
        Zl = list(Z.split(lsz, dim=2))
        for li in range(len(lsz) - 1, 0, -1):
            a, b = tree.levels[li]
            Zl[li - 1] = Zl[li - 1].index_add(2, tree.parent_in_level[a:b], Zl[li])
        Zs = take(torch.cat(Zl, dim=2), 2, c["slot_depth"])              # (3, z, D, B) per slot
        R_par = take(sv["par_R"], 2, c["slot_depth"])
        before_R = sv["before_R"]
        # world axes a = R_par (R_before axis) and [o, w_up] = par_TV + R_par [t, v]: one product of the
        # parents' rotations with the chain-local columns (matrix-vector work, no 3x3 x 3x3 product)
        cols_loc = [(before_R * c["axis"][None]).sum(1)[:, None]]         # (3, 1, D, B) chain-local axes
        if positions or rates:
            cols_loc.append(sv["after_TV"])
        W = _mm(R_par, torch.cat(cols_loc, dim=1))                         # (3, 1 + c, D, B)
        a = W[:, 0]
        e = Zs[:, 0]
        g_qd = g_pos = None
        if positions or rates:
            OW = take(sv["par_TV"], 2, c["slot_depth"]) + W[:, 1:]       # [o, w_up] world
            if positions:
                F = Zs[:, 1]
                e = e - _cross(OW[:, 0], F)
            if rates:
                H = Zs[:, -1]
                e = e - _cross(OW[:, -1], H)
                g_qd = (a * H).sum(0) * c["hinge"]
        e = e * c["hinge"]
        if positions:
            e = e + F * c["slide"]
            if ctx.needs_input_grad[3]:   # R_before^T R_par^T F
                u = (R_par * F[:, None]).sum(0)
                g_pos = (before_R * u[:, None]).sum(0).sum_to_size(ctx.pos_shape)
        g_q = (a * e).sum(0)
        return None, g_q, g_qd, g_pos
