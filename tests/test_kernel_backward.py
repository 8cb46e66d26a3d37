"""The kernel's analytic backward (pblfusion/body/kernel_backward.py) against autograd through the same
forward, and torch.autograd.gradcheck (float64, small batches) of the whole kinematics with it."""

from __future__ import annotations

import pytest
import torch

from pblfusion.body import kernel
from pblfusion.body.kernel_backward import WorldFrames

TREES = [None, ("femur_r", "tibia_r"), ("pelvis",), ("hand_l", "calcn_r")]


def _tree(body, segs):
    return body.tree(torch.float64, "cpu") if segs is None else body.subtree(segs, torch.float64, "cpu")


def _inputs(tree, rates, positions, per_row_pos, B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    D = len(tree.slot_dof)
    q = (0.6 * torch.randn(D, B, generator=g, dtype=torch.float64)).requires_grad_()
    qd = torch.randn(D, B, generator=g, dtype=torch.float64).requires_grad_() if rates else None
    pos = None
    if positions:
        s = 1 + 0.1 * torch.randn(1, D, B if per_row_pos else 1, generator=g, dtype=torch.float64)
        pos = (kernel._slot_constants(tree)[5] * s).requires_grad_()
    return q, qd, pos


@pytest.mark.parametrize("segs", TREES)
@pytest.mark.parametrize("rates", [False, True])
@pytest.mark.parametrize("positions", [False, True])
def test_analytic_backward_equals_autograd(body, segs, rates, positions):
    tree = _tree(body, segs)
    q, qd, pos = _inputs(tree, rates, positions, per_row_pos=positions and rates)
    R1, TV1 = WorldFrames.apply(tree, q, qd, pos)
    R2, TV2, _ = kernel.world_frames(tree, q, qd, pos)   # the same forward, differentiated by autograd
    assert torch.equal(R1, R2) and torch.equal(TV1, TV2)
    g = torch.Generator().manual_seed(1)
    gR, gT = torch.randn(R1.shape, generator=g, dtype=R1.dtype), torch.randn(TV1.shape, generator=g, dtype=TV1.dtype)
    ins = [x for x in (q, qd, pos) if x is not None]
    ga = torch.autograd.grad((R1 * gR).sum() + (TV1 * gT).sum(), ins)
    gb = torch.autograd.grad((R2 * gR).sum() + (TV2 * gT).sum(), ins)
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12 * float(b.abs().max()))


@pytest.mark.parametrize("segs", [None, ("femur_r", "tibia_r")])
def test_gradcheck_world_frames(body, segs):
    tree = _tree(body, segs)
    q, qd, pos = _inputs(tree, True, True, per_row_pos=True, B=2, seed=3)
    assert torch.autograd.gradcheck(lambda q, qd, pos: WorldFrames.apply(tree, q, qd, pos), (q, qd, pos),
                                    eps=1e-6, atol=1e-6)


def test_gradcheck_segment_kinematics_per_row_scale(body):
    """The IMU path: rotations and angular velocities only (positions=False), a scale per row."""
    g = torch.Generator().manual_seed(5)
    q = (0.5 * torch.randn(2, 40, generator=g, dtype=torch.float64)).requires_grad_()
    qd = torch.randn(2, 40, generator=g, dtype=torch.float64).requires_grad_()
    sc = (1 + 0.05 * torch.randn(2, 8, generator=g, dtype=torch.float64)).requires_grad_()
    f = lambda q, qd, sc: body.segment_kinematics(q, ("femur_r", "tibia_r"), qd, sc)
    assert torch.autograd.gradcheck(f, (q, qd, sc), eps=1e-6, atol=1e-6)


def test_no_grad_forward_keeps_nothing(body):
    tree = _tree(body, None)
    q, qd, pos = (x.detach() for x in _inputs(tree, True, True, per_row_pos=False))
    R, TV = WorldFrames.apply(tree, q, qd, pos)
    assert not R.requires_grad and R.grad_fn is None
    R2, TV2, saved = kernel.world_frames(tree, q, qd, pos)
    assert saved is None and torch.equal(R, R2) and torch.equal(TV, TV2)
