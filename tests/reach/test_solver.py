"""The offline BRS against what the dynamics can and cannot do (synthetic, small grids)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.reach.dynamics import DubinsLimits, step
from model.reach.field import ReachField
from model.reach.solver import build_cache, grid_axes, load_cache, save_cache, to_float16
from tests.reach.conftest import CHUNK, DT


def _backward_rollouts(rng, v0: np.ndarray, k: int, limits: DubinsLimits, substeps: int) -> np.ndarray:
    """States k*dt before a target at the origin (heading 0, speed v0 (n,)), target frame: (n, 4).

    Controls are random (half uniform in the box, half bang-bang), piecewise constant over dt/substeps,
    and clipped so the speed stays in [0, v_max] on the way back: each rollout is a valid forward
    trajectory that ends exactly on the target state.
    """
    s = np.zeros((len(v0), 4))
    s[:, 2] = v0
    h = DT / substeps
    for _ in range(k * substeps):
        u = rng.uniform(-1, 1, (len(v0), 2))
        bang = rng.random(len(v0)) < 0.5
        u[bang] = np.sign(u[bang])
        u1 = np.clip(u[:, 0] * limits.a_max, (s[:, 2] - limits.v_max) / h, s[:, 2] / h)
        s = step(s, np.stack([u1, u[:, 1] * limits.omega_max], -1), -h, limits, substeps=4)
    return s


def _to_world(local: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Target-frame states (n, 4) -> world, for target poses (n, 3) = (x, y, heading)."""
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    out = local.copy()
    out[:, 0] = pose[:, 0] + c * local[:, 0] - s * local[:, 1]
    out[:, 1] = pose[:, 1] + s * local[:, 0] + c * local[:, 1]
    out[:, 3] = local[:, 3] + pose[:, 2]
    return out


def _query(field, local, v0, k, set_index, rng) -> torch.Tensor:
    """Field values of target-frame states seen from random world targets (checks the transform too)."""
    n = len(v0)
    pose = np.stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n)], -1)
    targets = np.stack([pose[:, 0], pose[:, 1], v0, pose[:, 2]], -1)
    return field.value(torch.as_tensor(_to_world(local, pose)), torch.as_tensor(targets),
                       torch.full((n,), set_index), torch.full((n,), k))


@pytest.mark.parametrize("tube", [False, True])
def test_time_reversed_rollouts_are_inside(small_cfg, small_cache, tube):
    cfg = dataclasses.replace(small_cfg, tube=tube)
    cache = small_cache if not tube else build_cache(dataclasses.replace(cfg, v_max=cfg.v_max[:1]), DT, CHUNK,
                                                     progress=False)
    field = ReachField(cache, dtype=torch.float64)
    rng = np.random.default_rng(0)
    n, worst = 2000, {}
    for i in range(field.n_sets):  # per slice and set: 3 x 2 x 2000 = 12,000 rollouts (6,000 for the tube)
        limits = DubinsLimits(cfg.v_max[i], cfg.a_max, cfg.omega_max)
        for k in range(1, CHUNK + 1):
            v0 = rng.uniform(0.0, limits.v_max, n)
            local = _backward_rollouts(rng, v0, k, limits, cfg.substeps)
            worst[(i, k)] = float(_query(field, local, v0, k, i, rng).max())
    assert max(worst.values()) <= 0.0, f"rollout states found outside: worst value per (set, slice) {worst}"


def test_nothing_beyond_top_speed_reach_is_inside(small_cfg, small_cache):
    field = ReachField(small_cache, dtype=torch.float64)
    rng = np.random.default_rng(1)
    for i, v_max in enumerate(small_cfg.v_max):
        ext = small_cache["extent"][i]
        for k in range(1, CHUNK + 1):
            # every stored node
            reach = v_max * k * DT + small_cfg.target_radius
            x, y, _, _ = grid_axes(small_cfg, v_max, float(ext[k - 1]))
            far = np.hypot(x[:, None], y[None, :]) > reach
            vals = small_cache["values"][i, :, k - 1].astype(np.float32)  # (n_v0, nx, ny, nv, nth)
            assert (vals[:, far] > 0).all()
            # random lookups beyond the reach plus one cell diagonal (interpolation may borrow a node)
            n, cell = 3000, 2.0 * ext[k - 1] / (small_cfg.nx - 1)
            r = rng.uniform(reach + 1.5 * cell, reach + 3.0, n)
            phi = rng.uniform(-np.pi, np.pi, n)
            local = np.stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(0, v_max, n),
                              rng.uniform(-np.pi, np.pi, n)], -1)
            v0 = rng.uniform(0, v_max, n)
            assert (_query(field, local, v0, k, i, rng) > 0).all()


def test_float16_storage_flips_no_sign(small_solved, small_cache):
    v32 = np.stack([v for v, _ in small_solved])
    assert (v32 <= 0).any() and (v32 > 0).any()
    stored = small_cache["values"]
    assert stored.dtype == np.float16
    flips = int(((v32 <= 0) != (stored <= 0)).sum())
    assert flips == 0, f"{flips} of {v32.size} nodes change side in float16"
    assert np.abs(stored.astype(np.float32) - v32).max() < 2e-3 * max(1.0, np.abs(v32).max())
    # values a plain cast would send to 0 keep their side
    tiny = np.array([1e-9, 2e-8, -1e-9, 0.0, -0.0, 5e-5, -5e-5], dtype=np.float32)
    assert ((to_float16(tiny) <= 0) == (tiny <= 0)).all()
    assert (tiny.astype(np.float16)[:2] <= 0).all()  # what the snap protects against


def test_cache_round_trip(tmp_path, small_cache):
    path = tmp_path / "brs.safetensors"
    save_cache(str(path), small_cache)
    back = load_cache(str(path))
    assert set(back) == set(small_cache)
    assert back["values"].dtype == np.float16
    for key, val in small_cache.items():
        np.testing.assert_array_equal(back[key], val)


def test_straight_drive_at_target_speed_is_inside(small_cfg, small_cache):
    """The state k*dt behind the target, at its speed and heading, reaches it: inside every slice."""
    field = ReachField(small_cache, dtype=torch.float64)
    assert ((small_cache["values"] <= 0).mean(axis=(3, 4, 5, 6)) > 0).all()  # no slice is empty
    for i, v_max in enumerate(small_cfg.v_max):
        for b in range(small_cfg.n_v0):
            v0 = v_max * b / (small_cfg.n_v0 - 1)
            for k in range(1, CHUNK + 1):
                local = torch.tensor([[-v0 * k * DT, 0.01, v0, 0.0]], dtype=torch.float64)
                val = field.local_value(local, torch.tensor([v0], dtype=torch.float64), torch.tensor([i]),
                                        torch.tensor([k - 1]))[0]
                assert float(val) < 0, (i, b, k)
