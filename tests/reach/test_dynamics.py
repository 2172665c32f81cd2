"""Extended Dubins car: steps, rollouts and states from positions."""

from __future__ import annotations

import numpy as np
import torch

from model.reach.dynamics import DubinsLimits, extreme_controls, rollout, states_from_positions, states_vjp, step

LIM = DubinsLimits(v_max=1.5, a_max=1.0, omega_max=2.0)


def test_backward_step_inverts_forward_step():
    rng = np.random.default_rng(0)
    s = np.stack([rng.normal(size=500), rng.normal(size=500), rng.uniform(0.5, 1.0, 500),
                  rng.uniform(-np.pi, np.pi, 500)], -1)
    u = rng.uniform(-1, 1, (500, 2)) * [0.5, 2.0]  # |u1| * dt stays clear of the speed limits
    back = step(step(s, u, 0.4, LIM), u, -0.4, LIM)
    np.testing.assert_allclose(back[:, :3], s[:, :3], atol=1e-9)
    np.testing.assert_allclose(np.cos(back[:, 3] - s[:, 3]), 1.0, atol=1e-12)


def test_limits_hold_along_a_rollout():
    rng = np.random.default_rng(1)
    controls = rng.uniform(-5, 5, (20, 30, 2))  # far beyond the limits: they are clipped
    path = rollout(np.zeros((20, 4)), controls, 0.4, LIM)
    assert path.shape == (20, 31, 4)
    assert (path[..., 2] >= 0).all() and (path[..., 2] <= LIM.v_max + 1e-12).all()
    dv = np.abs(np.diff(path[..., 2], axis=1))
    assert (dv <= LIM.a_max * 0.4 + 1e-9).all()
    step_len = np.linalg.norm(np.diff(path[..., :2], axis=1), axis=-1)
    assert (step_len <= LIM.v_max * 0.4 + 1e-9).all()


def test_extreme_controls_are_the_nine_corners_and_centres():
    u = extreme_controls(LIM)
    assert u.shape == (9, 2)
    assert {tuple(r) for r in u} == {(a, w) for a in (-1.0, 0.0, 1.0) for w in (-2.0, 0.0, 2.0)}


def test_states_from_positions_are_backward_differences():
    pts = torch.tensor([[0.0, 0.0], [0.4, 0.0], [0.4, 0.8], [0.4, 0.8]])
    s = states_from_positions(pts, 0.4)
    assert s.shape == (3, 4)
    torch.testing.assert_close(s[:, :2], pts[1:])
    torch.testing.assert_close(s[:2, 2], torch.tensor([1.0, 2.0]))
    torch.testing.assert_close(s[:2, 3], torch.tensor([0.0, np.pi / 2]))
    assert s[2, 2] < 1e-4  # the last point did not move: speed ~0, heading 0


def test_gradients_are_finite_for_stationary_points():
    pts = torch.zeros(2, 6, 2)
    pts[1, 3:] = 1.0  # a walker that jumps once and then stands
    pts.requires_grad_(True)
    s = states_from_positions(pts, 0.4)
    s.sum().backward()
    assert torch.isfinite(pts.grad).all()


def test_states_vjp_is_autograd_of_the_states():
    g = torch.Generator().manual_seed(0)
    pts = torch.cumsum(torch.randn(3, 9, 2, generator=g) * 0.3, 1)
    pts[1, 4:] = pts[1, 3]  # a walker that stops: still steps have a zero heading gradient
    weights = torch.randn(3, 8, 4, generator=g)
    p = pts.clone().requires_grad_(True)
    (expected,) = torch.autograd.grad((states_from_positions(p, 0.4) * weights).sum(), p)
    torch.testing.assert_close(states_vjp(pts, 0.4, weights), expected, rtol=1e-5, atol=1e-5)
