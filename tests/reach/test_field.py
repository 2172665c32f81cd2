"""The hand-written 4-D lookup against scipy, its gradient against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.interpolate import RegularGridInterpolator

from model.reach.field import ReachField, multilinear_4d, to_target_frame
from model.reach.solver import grid_axes


def _periodic_rgi(grid: np.ndarray, axes: list[np.ndarray], period: float) -> RegularGridInterpolator:
    """scipy's linear interpolator with the last axis closed periodically (first slice appended)."""
    closed = np.concatenate([grid, grid[..., :1]], axis=-1)
    last = np.append(axes[-1], axes[-1][0] + period)
    return RegularGridInterpolator([*axes[:-1], last], closed, method="linear")


def test_multilinear_matches_scipy_in_index_space():
    rng = np.random.default_rng(0)
    grid = rng.normal(size=(3, 5, 6, 4, 8))
    n = 2000
    index = rng.integers(0, 3, n)
    hi = np.array([4, 5, 3, 8])
    coords = rng.uniform(0, 1, (n, 4)) * hi
    got = multilinear_4d(torch.as_tensor(grid, dtype=torch.float32), torch.as_tensor(index),
                         torch.as_tensor(coords, dtype=torch.float32)).numpy()
    for g in range(3):
        rgi = _periodic_rgi(grid[g], [np.arange(s, dtype=float) for s in grid.shape[1:]], 8.0)
        sel = index == g
        np.testing.assert_allclose(got[sel], rgi(coords[sel]), atol=1e-4)
    # the heading axis wraps: coordinate c and c + 8 are the same point
    shifted = coords.copy()
    shifted[:, 3] -= 8.0
    again = multilinear_4d(torch.as_tensor(grid), torch.as_tensor(index), torch.as_tensor(shifted)).numpy()
    np.testing.assert_allclose(again, got, atol=1e-4)


def test_field_value_matches_scipy_in_world_coordinates(small_cfg, small_cache):
    field = ReachField(small_cache)
    rng = np.random.default_rng(1)
    n = 3000
    for i, v_max in enumerate(small_cfg.v_max):
        for k in (1, 3):
            ext = float(small_cache["extent"][i, k - 1])
            b = rng.integers(0, small_cfg.n_v0)
            v0 = v_max * b / (small_cfg.n_v0 - 1)  # exactly on a bin: no v0 blending
            x, y, v, th = grid_axes(small_cfg, v_max, ext)
            grid = small_cache["values"][i, b, k - 1].astype(np.float64)
            rgi = _periodic_rgi(grid, [x, y, v, th], 2 * np.pi)
            local = np.stack([rng.uniform(-ext, ext, n), rng.uniform(-ext, ext, n), rng.uniform(0, v_max, n),
                              rng.uniform(-np.pi, np.pi, n)], -1)
            mirrored = local.copy()
            neg = local[:, 1] < 0
            mirrored[neg, 1] *= -1
            mirrored[neg, 3] *= -1
            mirrored[:, 3] = (mirrored[:, 3] + np.pi) % (2 * np.pi) - np.pi
            expected = rgi(mirrored)
            pose = rng.uniform(-4, 4, (n, 3))
            c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
            world = np.stack([pose[:, 0] + c * local[:, 0] - s * local[:, 1],
                              pose[:, 1] + s * local[:, 0] + c * local[:, 1],
                              local[:, 2], local[:, 3] + pose[:, 2]], -1)
            targets = np.stack([pose[:, 0], pose[:, 1], np.full(n, v0), pose[:, 2]], -1)
            f32 = torch.float32
            got = field.value(torch.as_tensor(world, dtype=f32), torch.as_tensor(targets, dtype=f32),
                              torch.full((n,), i), torch.full((n,), k)).numpy()
            np.testing.assert_allclose(got, expected, atol=1e-4)


def test_gradient_matches_finite_differences(small_cache):
    field = ReachField(small_cache, dtype=torch.float64)
    rng = np.random.default_rng(2)
    n = 24
    targets = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.1, 0.9, n),
                        rng.uniform(-np.pi, np.pi, n)], -1)
    back = rng.uniform(0.1, 0.8, n)  # states behind the target, near the set's boundary
    side = rng.choice([-1, 1], n) * rng.uniform(0.02, 0.3, n)  # off y = 0, where the mirror has a kink
    c, s = np.cos(targets[:, 3]), np.sin(targets[:, 3])
    states = targets + np.stack([-back * c - side * s, -back * s + side * c,
                                 rng.normal(0, 0.2, n), rng.normal(0, 0.5, n)], -1)
    states[:, 2] = np.clip(states[:, 2], 0.05, 0.95)
    s = torch.as_tensor(states).requires_grad_(True)
    t = torch.as_tensor(targets).requires_grad_(True)
    sets, steps = torch.zeros(n, dtype=torch.long), torch.as_tensor(rng.integers(1, 4, n))
    assert torch.autograd.gradcheck(lambda a, b: field.value(a, b, sets, steps), (s, t), eps=1e-6, atol=1e-5)


def test_outside_the_grid_is_outside_and_slopes_back(small_cache):
    field = ReachField(small_cache)
    ext = float(small_cache["extent"][0, 0])
    dist = torch.tensor([ext + 0.5, ext + 1.0, ext + 3.0])
    states = torch.stack([-dist, torch.zeros(3), torch.full((3,), 0.5), torch.zeros(3)], 1)
    targets = torch.tensor([[0.0, 0.0, 0.5, 0.0]]).expand(3, 4)
    val = field.value(states, targets, torch.zeros(3, dtype=torch.long), torch.ones(3, dtype=torch.long))
    assert (val > 0).all() and (val.diff() > 0).all()


def test_target_faster_than_the_set_is_unreachable(small_cfg, small_cache):
    field = ReachField(small_cache)
    v0 = small_cfg.v_max[0] + 1.0
    targets = torch.tensor([[0.0, 0.0, v0, 0.0]])
    states = torch.tensor([[-v0 * 0.4, 0.0, small_cfg.v_max[0], 0.0]])
    assert field.value(states, targets, torch.tensor([0]), torch.tensor([1])).item() > 0


@pytest.mark.parametrize("heading", [0.0, 1.0, -2.5])
def test_target_frame_puts_target_at_origin(heading):
    target = torch.tensor([[1.0, -2.0, 0.7, heading]])
    ahead = target + torch.tensor([[np.cos(heading), np.sin(heading), 0.0, 0.3]], dtype=torch.float32)
    local = to_target_frame(ahead, target)[0]
    torch.testing.assert_close(local, torch.tensor([1.0, 0.0, 0.7, 0.3]), atol=1e-5, rtol=0)


def test_value_and_grad_is_autograd_of_value(small_cfg, small_cache):
    # States inside, beside and outside the grids, targets below and above the speed limit: every branch.
    field = ReachField(small_cache)
    g = torch.Generator().manual_seed(3)
    n = 4000
    targets = torch.stack([torch.randn(n, generator=g) * 2, torch.randn(n, generator=g) * 2,
                           torch.rand(n, generator=g) * 2.8, torch.rand(n, generator=g) * 6.3 - 3.15], 1)
    states = targets + torch.randn(n, 4, generator=g) * torch.tensor([1.0, 1.0, 0.6, 1.0])
    states[:, 2] = states[:, 2].abs()
    sets = torch.randint(0, len(small_cfg.v_max), (n,), generator=g)
    steps = torch.randint(1, field.slices + 1, (n,), generator=g)
    s, t = states.clone().requires_grad_(True), targets.clone().requires_grad_(True)
    value = field.value(s, t, sets, steps)
    d_s, d_t = torch.autograd.grad(value.sum(), (s, t))
    got, got_s, got_t = field.value_and_grad(states, targets, field.lookup_rows(sets, steps))
    torch.testing.assert_close(got, value.detach(), rtol=0, atol=0)
    torch.testing.assert_close(got_s, d_s, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got_t, d_t, rtol=1e-5, atol=1e-5)


def test_value_without_a_graph_is_the_value_with_one(small_cfg, small_cache):
    # The final feasibility looks up without autograd (both v0 bins from one corner search); same values.
    field = ReachField(small_cache)
    g = torch.Generator().manual_seed(4)
    n = 2000
    targets = torch.stack([torch.randn(n, generator=g), torch.randn(n, generator=g),
                           torch.rand(n, generator=g) * 2.5, torch.rand(n, generator=g) * 6.3 - 3.15], 1)
    states = targets + torch.randn(n, 4, generator=g) * 0.7
    sets = torch.randint(0, len(small_cfg.v_max), (n,), generator=g)
    steps = torch.randint(1, field.slices + 1, (n,), generator=g)
    with_graph = field.value(states.clone().requires_grad_(True), targets, sets, steps).detach()
    with torch.no_grad():
        assert torch.equal(field.value(states, targets, sets, steps), with_graph)
