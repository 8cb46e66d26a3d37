"""The batched forward-kinematics kernel: pure functions of tensors.

The tree is one hinge or slide joint per body (the form pytorch-kinematics parses), bodies sorted so
that every level of the tree is one contiguous slice. Per body i with parent p(i):

    R_loc_i = A_i + sin(q) B_i + (1 - cos q) C_i      (hinge; A = R_fixed, B = A K, C = A K^2, K = [axis]x)
    t_loc_i = s_p(i) pos_i + A_i axis_i q             (slide adds its displacement; hinge: s_p(i) pos_i)
    R_n,i   = R_n,p(i) R_loc_i
    p_n,i   = p_n,p(i) + R_n,p(i) t_loc_i
    w_n,i   = w_n,p(i) + R_n,p(i) A_i axis_i qdot      (hinge; slide adds nothing)

The last line is the exact angular velocity (DESIGN §4): no autodiff through the tree is needed for
the gyroscope, and it equals ``vee(R^T dR/dt)`` and ``mujoco.mj_objectVelocity``.
Rodrigues' formula has no singular point, so gradients are finite everywhere (zero angles included).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Tree:
    """Constant description of the kinematic tree (tensors of one dtype/device).

    N bodies (one dof each), S segments, K keypoints, G scale parameters.
    """

    levels: tuple[tuple[int, int], ...]  # [start, stop) slice of bodies per depth level
    parent: Tensor        # (N,) long, -1 for the root (its parent is the world)
    dof: Tensor           # (N,) long, column of q driving body i
    is_hinge: Tensor      # (N,) bool
    pos: Tensor           # (N, 3) body origin in the parent frame, unscaled
    A: Tensor             # (N, 3, 3) fixed rotation of the body in its parent
    B: Tensor             # (N, 3, 3) A [axis]x   (zero for slides)
    C: Tensor             # (N, 3, 3) A [axis]x^2 (zero for slides)
    axis_p: Tensor        # (N, 3) A axis: the joint axis in the parent's frame
    offset_segment: Tensor  # (N,) long, segment whose scale scales pos (the parent's segment)
    segment_body: Tensor  # (S,) long, body index of each segment
    site_segment: Tensor  # (K,) long
    site_pos: Tensor      # (K, 3) unscaled site offsets in the segment frame
    scale_group: Tensor   # (S,) long, scale parameter of each segment besides 'overall' (G = none)
    root_R: Tensor        # (3, 3) world rotation of the root's parent frame (identity: MJCF world)

    def to(self, dtype: torch.dtype, device: torch.device | str | None = None) -> "Tree":
        kw = {}
        for k, v in self.__dict__.items():
            if isinstance(v, Tensor) and v.is_floating_point():
                kw[k] = v.to(dtype=dtype, device=device)
            elif isinstance(v, Tensor):
                kw[k] = v.to(device=device)
            else:
                kw[k] = v
        return Tree(**kw)


def forward_kinematics(tree: Tree, q: Tensor, qdot: Tensor | None = None,
                       seg_scale: Tensor | None = None, marker_offsets: Tensor | None = None):
    """Batched FK.

    Args:
        q: (B, N) coordinates in dof order (radians / metres).
        qdot: (B, N) coordinate rates, or None.
        seg_scale: (S,) or (B, S) per-segment scale, or None (= unscaled).
        marker_offsets: (K, 3) or (B, K, 3) metres in segment axes, added after scaling, or None.

    Returns:
        keypoints (B, K, 3) world, R_nb (B, S, 3, 3), p_nb (B, S, 3), w_b (B, S, 3) or None
        (segment angular velocity in segment axes).
    """
    Bsz, N = q.shape[0], tree.parent.shape[0]
    qd = q[:, tree.dof]                                   # (B, N)
    s, c = torch.sin(qd), torch.cos(qd)
    hinge = tree.is_hinge
    s = torch.where(hinge, s, torch.zeros_like(s))
    omc = torch.where(hinge, 1.0 - c, torch.zeros_like(c))
    R_loc = tree.A + s[..., None, None] * tree.B + omc[..., None, None] * tree.C   # (B, N, 3, 3)

    if seg_scale is None:
        pos = tree.pos.expand(Bsz, N, 3)
    else:
        pos = tree.pos * seg_scale[..., tree.offset_segment, None]                  # (B|1, N, 3)
        pos = pos.expand(Bsz, N, 3)
    slide_q = torch.where(hinge, torch.zeros_like(qd), qd)
    t_loc = pos + tree.axis_p * slide_q[..., None]                                 # (B, N, 3)
    if qdot is not None:
        qdd = torch.where(hinge, qdot[:, tree.dof], torch.zeros_like(qd))
        v_loc = tree.axis_p * qdd[..., None]                                       # (B, N, 3)
        cols = torch.stack([t_loc, v_loc], dim=-1)                                 # (B, N, 3, 2)
    else:
        cols = t_loc[..., None]                                                    # (B, N, 3, 1)

    Rs, Ts = [], []  # per level: (B, n, 3, 3), (B, n, 3, 1|2) world translation (and angular vel.)
    for li, (a, b) in enumerate(tree.levels):
        if li == 0:
            Rp = tree.root_R.expand(Bsz, b - a, 3, 3)
            R = Rp @ R_loc[:, a:b]
            T = Rp @ cols[:, a:b]
        else:
            # bodies are sorted by depth, so every parent lies in the previous level
            par = tree.parent[a:b] - tree.levels[li - 1][0]
            Rp = Rs[-1][:, par]
            R = Rp @ R_loc[:, a:b]
            T = Ts[-1][:, par] + Rp @ cols[:, a:b]
        Rs.append(R)
        Ts.append(T)
    R_n = torch.cat(Rs, dim=1)                                                     # (B, N, 3, 3)
    T_n = torch.cat(Ts, dim=1)

    seg = tree.segment_body
    R_nb = R_n[:, seg]                                                             # (B, S, 3, 3)
    p_nb = T_n[:, seg, :, 0]                                                       # (B, S, 3)
    w_b = None
    if qdot is not None:
        w_n = T_n[:, seg, :, 1]
        w_b = (R_nb.transpose(-1, -2) @ w_n[..., None])[..., 0]

    site_pos = tree.site_pos
    if seg_scale is not None:
        site_pos = site_pos * seg_scale[..., tree.site_segment, None]
    if marker_offsets is not None:
        site_pos = site_pos + marker_offsets
    site_pos = site_pos.expand(Bsz, *tree.site_pos.shape)
    Rk = R_nb[:, tree.site_segment]                                                # (B, K, 3, 3)
    keypoints = p_nb[:, tree.site_segment] + (Rk @ site_pos[..., None])[..., 0]
    return keypoints, R_nb, p_nb, w_b
