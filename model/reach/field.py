"""Cached reachable sets in memory, and a differentiable lookup of their value.

``torch.nn.functional.grid_sample`` stops at 3-D, so the 4-D multilinear interpolation is written by
hand: 16 corners gathered from the flattened grid, weights from the fractional indices, heading axis
periodic. Autograd flows through the weights to states and targets.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# Added (in meters) to a state's value per meter it lies beyond the stored grid: outside is outside,
# and the gradient there still points back toward the grid.
_OUTSIDE_SLOPE = 1.0


def multilinear_4d(grid: torch.Tensor, index: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Multilinear interpolation in stacked 4-D grids, last axis periodic.

    grid (G, n1, n2, n3, n4), index (N,) long into G, coords (N, 4) fractional indices (clamped into
    [0, n-1] on the first three axes, wrapped on the last) -> (N,). Differentiable in coords.
    """
    sizes = grid.shape[1:]
    flat = grid.reshape(-1)
    lo, w = [], []
    for d in range(4):
        c = coords[:, d]
        if d < 3:
            c = c.clamp(0.0, sizes[d] - 1.0)
            i0 = c.detach().floor().clamp(max=sizes[d] - 2).long()
        else:
            c = torch.remainder(c, float(sizes[d]))
            i0 = c.detach().floor().long().clamp(max=sizes[d] - 1)
        lo.append(i0)
        w.append(c - i0.to(c.dtype))
    out = coords.new_zeros(coords.shape[0])
    for corner in range(16):
        bits = [(corner >> d) & 1 for d in range(4)]
        lin = index.long()
        weight = torch.ones_like(out)
        for d in range(4):
            i = lo[d] + bits[d]
            if d == 3:
                i = i % sizes[3]
            lin = lin * sizes[d] + i
            weight = weight * (w[d] if bits[d] else 1.0 - w[d])
        out = out + weight * flat[lin]
    return out


def to_target_frame(states: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """World states (N, 4) seen from world targets (N, 4) -> (N, 4): target at the origin, heading 0.

    Heading is wrapped to [-pi, pi); speed is unchanged.
    """
    dx = states[:, 0] - targets[:, 0]
    dy = states[:, 1] - targets[:, 1]
    c, s = torch.cos(targets[:, 3]), torch.sin(targets[:, 3])
    th = torch.remainder(states[:, 3] - targets[:, 3] + math.pi, 2.0 * math.pi) - math.pi
    return torch.stack([c * dx + s * dy, -s * dx + c * dy, states[:, 2], th], dim=1)


class ReachField:
    """The BRS value grids of ``solver.build_cache``, held as float32 torch tensors.

    ``values`` has shape (S, n_v0, K, nx, ny, nv, ntheta): S v_max sets, n_v0 target-speed bins
    (evenly spaced on [0, v_max]), K slices (k*dt to go, k = 1..K), y >= 0 only.
    """

    def __init__(self, cache: dict[str, np.ndarray] | dict[str, torch.Tensor],
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        def as_t(a: np.ndarray | torch.Tensor) -> torch.Tensor:  # numpy (load_cache) or torch (bundles)
            return torch.as_tensor(a).to(device=device, dtype=dtype)

        self.values = as_t(cache["values"])
        self.v_max = as_t(cache["v_max"])
        self.extent = as_t(cache["extent"])
        self.speed_tol = as_t(cache["speed_tol"])
        self.radius = as_t(cache["radius"])
        self.dt = float(cache["dt"][0])
        self.tube = bool(cache["tube"][0])
        self.a_max = float(cache["a_max"][0])
        self.omega_max = float(cache["omega_max"][0])
        _, self.n_v0, self.slices, self.nx, self.ny, self.nv, self.ntheta = self.values.shape
        if self.n_v0 < 2:
            raise ValueError("reach cache: at least two target-speed bins are needed")
        self._flat = self.values.reshape(-1, self.nx, self.ny, self.nv, self.ntheta)

    @classmethod
    def load(cls, path: str, device: str | torch.device = "cpu",
             dtype: torch.dtype = torch.float32) -> ReachField:
        """Load a safetensors cache written by ``solver.save_cache``."""
        from model.reach.solver import load_cache

        return cls(load_cache(path), device, dtype)

    @property
    def n_sets(self) -> int:
        return int(self.v_max.shape[0])

    def describe(self) -> list[dict[str, float]]:
        """The limits of each set, as GET /v1/model lists them under ``reachable_sets``."""
        return [{"v_max": float(v), "a_max": self.a_max, "omega_max": self.omega_max} for v in self.v_max]

    def value(self, states: torch.Tensor, targets: torch.Tensor, set_index: torch.Tensor,
              steps_to_go: torch.Tensor) -> torch.Tensor:
        """BRS value of world states w.r.t. world targets; <= 0 means reachable in time.

        states (N, 4), targets (N, 4) as (x, y, v, theta); set_index (N,) long in [0, S);
        steps_to_go (N,) long in [1, K] -> (N,) in meters (roughly). The v0 bins are interpolated
        linearly; a target faster than the set's v_max + speed tolerance is unreachable.
        """
        set_index = set_index.long()
        local = to_target_frame(states, targets)
        value, excess = self.local_value(local, targets[:, 2], set_index, steps_to_go.long() - 1)
        vmax, tol, r = self.v_max[set_index], self.speed_tol[set_index], self.radius[set_index]
        too_fast = (targets[:, 2] - vmax - tol) * (r / tol)
        value = torch.maximum(value, too_fast)
        outside = excess > 0
        return torch.where(outside, value.clamp_min(0.0) + _OUTSIDE_SLOPE * excess, value)

    def local_value(self, local: torch.Tensor, v0: torch.Tensor, set_index: torch.Tensor,
                    slice_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value of target-frame states, interpolated over v0 bins.

        local (N, 4), v0 (N,), set_index (N,), slice_index (N,) 0-based -> value (N,) and
        excess (N,): how far (m, and m/s for speed above v_max) the state lies outside the grid.
        """
        vmax = self.v_max[set_index]
        extent = self.extent[set_index, slice_index]
        cell = 2.0 * extent / (self.nx - 1)
        y = local[:, 1]
        th = torch.where(y < 0, -local[:, 3], local[:, 3])  # mirror y -> -y, theta -> -theta
        coords = torch.stack([(local[:, 0] + extent) / cell, y.abs() / cell,
                              local[:, 2] / (vmax / (self.nv - 1)),
                              (th + math.pi) / (2.0 * math.pi / self.ntheta)], dim=1)
        excess = ((local[:, 0].abs() - extent).clamp_min(0.0) + (y.abs() - extent).clamp_min(0.0)
                  + (local[:, 2] - vmax).clamp_min(0.0))
        f = (v0 / (vmax / (self.n_v0 - 1))).clamp(0.0, self.n_v0 - 1.0)
        b0 = f.detach().floor().clamp(max=self.n_v0 - 2).long()
        wb = f - b0.to(f.dtype)
        base = (set_index * self.n_v0 + b0) * self.slices + slice_index
        v_lo = multilinear_4d(self._flat, base, coords)
        v_hi = multilinear_4d(self._flat, base + self.slices, coords)
        return (1.0 - wb) * v_lo + wb * v_hi, excess
