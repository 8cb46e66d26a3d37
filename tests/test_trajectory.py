"""Trajectories: time derivatives against torch.func.jvp through the whole map and finite differences."""

import pytest
import torch

from pblfusion.trajectory import N_RAW, PoseHead, build_trajectory


@pytest.fixture
def head(body):
    R0 = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return PoseHead(body.coordinate_ranges, body.neutral_pose(), R0)


@pytest.mark.parametrize("kind", ["spline", "mlp"])
def test_rates_equal_jvp_and_finite_differences(head, kind):
    torch.manual_seed(0)
    traj = build_trajectory(kind, 1.0, 4.0, head, knot_dt_s=0.1, width=32, depth=2, n_freq=6)
    with torch.no_grad():  # a non-trivial trajectory
        for p in traj.parameters():
            p.add_(0.3 * torch.randn_like(p))
    traj = traj.double()
    t = torch.linspace(1.05, 3.95, 37, dtype=torch.float64)
    q, qd, R, Rd = traj.with_rates(t)
    (q2, R2), (qd2, Rd2) = torch.func.jvp(traj.forward, (t,), (torch.ones_like(t),))
    assert torch.allclose(q, q2) and torch.allclose(R, R2)
    assert torch.allclose(qd, qd2, atol=1e-9) and torch.allclose(Rd, Rd2, atol=1e-9)
    h = 1e-6
    (qp, Rp), (qm, Rm) = traj(t + h), traj(t - h)
    assert torch.allclose(qd, (qp - qm) / (2 * h), atol=1e-5)
    assert torch.allclose(Rd, (Rp - Rm) / (2 * h), atol=1e-5)


def test_head_starts_at_initial_pose_and_respects_ranges(head, body):
    u = torch.zeros(3, N_RAW)
    q, R = head(u)
    q0 = body.neutral_pose()
    lo, hi = body.coordinate_ranges[:, 0].float(), body.coordinate_ranges[:, 1].float()
    c, h = (lo + hi) / 2, (hi - lo) / 2
    inner = ((q0 - c).abs() <= 0.8 * h) | head.is_translation
    # u = 0 is the initial pose wherever it lies in the inner 80 % of the range; elsewhere 20 % inside
    # the nearest bound (a saturated tanh would have no gradient)
    assert torch.allclose(q[0, inner], q0[inner], atol=1e-5)
    assert torch.allclose(((q[0, ~inner] - c[~inner]) / h[~inner]).abs(), torch.tensor(0.8), atol=1e-5)
    q, _ = head(1e3 * torch.randn(200, N_RAW))
    lo, hi = body.coordinate_ranges[:, 0].float(), body.coordinate_ranges[:, 1].float()
    bounded = ~head.is_translation
    assert bool(((q >= lo - 1e-5) & (q <= hi + 1e-5))[:, bounded].all())


def test_time_offset_gradient_flows_through_time(head):
    traj = build_trajectory("spline", 0.0, 2.0, head, knot_dt_s=0.1)
    with torch.no_grad():
        traj.ctrl.add_(torch.randn_like(traj.ctrl))
    delta = torch.zeros((), requires_grad=True)
    q, qd, _, _ = traj.with_rates(torch.linspace(0.2, 1.8, 50) + delta)
    (q.sum() + qd.sum()).backward()
    assert torch.isfinite(delta.grad) and float(delta.grad.abs()) > 0
