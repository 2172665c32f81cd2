"""Cached reachable sets in memory, and a differentiable lookup of their value.

``torch.nn.functional.grid_sample`` stops at 3-D, so the 4-D multilinear interpolation is written by
hand: 16 corners gathered from the flattened grid, weights from the fractional indices, heading axis
periodic. Its coordinate gradient is computed with the value (``_Multilinear4d``); autograd carries it
on to states and targets.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

# Added (in meters) to a state's value per meter it lies beyond the stored grid: outside is outside,
# and the gradient there still points back toward the grid.
_OUTSIDE_SLOPE = 1.0


@functools.lru_cache(maxsize=16)
def _corner_constants(sizes: tuple, dtype: torch.dtype, device: str):
    """The tensors ``_corner_setup`` needs for one grid shape: made once (outside inference mode, so any
    caller may use them), not on every lookup."""
    with torch.inference_mode(False):
        hi = torch.tensor([sizes[0] - 1.0, sizes[1] - 1.0, sizes[2] - 1.0], dtype=dtype, device=device)
        top = torch.tensor([sizes[0] - 2, sizes[1] - 2, sizes[2] - 2, sizes[3] - 1], device=device)
        strides = torch.tensor([sizes[1] * sizes[2] * sizes[3], sizes[2] * sizes[3], sizes[3]], device=device)
        bits = torch.tensor([[(c_ >> 2) & 1, (c_ >> 1) & 1, c_ & 1] for c_ in range(8)], device=device)
        offsets = (bits * strides).sum(1).unsqueeze(0)  # (1, 8): the corners of axes 0-2 from the lowest
    return hi, top, strides, offsets


def _corner_setup(sizes, index: torch.Tensor, coords: torch.Tensor):
    """Linear indices of the 16 corners (N, 16), fractional positions in the cell (N, 4) and
    d(position)/d(coord) (N, 4): 0 where a coordinate was clamped.

    All four axes at once (a few ops on (N, 4) instead of a dozen per axis): the op count, not the
    arithmetic, is what this costs at guidance sizes.
    """
    n = coords.shape[0]
    # Traced by torch.compile (compile_guidance), the constants become part of the graph: no cache needed there.
    constants = _corner_constants.__wrapped__ if torch.compiler.is_compiling() else _corner_constants
    hi, top, strides, offsets = constants(tuple(sizes), coords.dtype, str(coords.device))
    first = coords[:, :3]
    slopes = torch.cat([((first >= 0.0) & (first <= hi)).to(coords.dtype), coords.new_ones(n, 1)], 1)
    c = torch.cat([torch.minimum(first.clamp(min=0.0), hi), torch.remainder(coords[:, 3:], float(sizes[3]))], 1)
    i0 = torch.minimum(c.floor().long(), top)  # (N, 4)
    w = c - i0.to(c.dtype)
    base = index.long() * (sizes[0] * sizes[1] * sizes[2] * sizes[3]) + (i0[:, :3] * strides).sum(1)  # (N,)
    lin8 = base.unsqueeze(1) + offsets  # (N, 8): corners of axes 0-2
    h0 = i0[:, 3]
    h1 = torch.where(h0 + 1 == sizes[3], torch.zeros_like(h0), h0 + 1)  # the heading axis wraps
    lin = torch.stack([lin8 + h0.unsqueeze(1), lin8 + h1.unsqueeze(1)], 2).reshape(n, 16)  # (N, 8, 2) corners
    return lin, w, slopes


def multilinear_4d_and_grad(flat: torch.Tensor, index: torch.Tensor, coords: torch.Tensor, sizes: tuple,
                            with_grad: bool = True, shifts: tuple[int, ...] | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``multilinear_4d`` on the flattened grids, without autograd: value (N,) and d value / d coords (N, 4)
    (None unless ``with_grad``; 0 along a clamped coordinate).

    shifts: look the same coords up in the grids ``index + shift`` for each shift, for (P, N) values and
    (P, N, 4) gradients; the corners and weights are found once. The corners are contracted axis by axis
    (last first); the gradient along each axis is the difference of the two faces, contracted with the
    weights of the other axes.
    """
    lin, w, slopes = _corner_setup(sizes, index, coords)
    n = coords.shape[0]
    if shifts is not None:
        grid = sizes[0] * sizes[1] * sizes[2] * sizes[3]
        lin = torch.stack([lin + shift * grid for shift in shifts])  # (P, N, 16)
    w0, w1, w2, w3 = w[:, 0], w[:, 1].view(n, 1), w[:, 2].view(n, 1, 1), w[:, 3].view(n, 1, 1, 1)
    c4 = flat.take(lin).view(*lin.shape[:-1], 2, 2, 2, 2)  # axes (i0, i1, i2, i3)
    c3 = torch.lerp(c4[..., 0], c4[..., 1], w3)  # (..., n, 2, 2, 2): axis 3 contracted
    c2 = torch.lerp(c3[..., 0], c3[..., 1], w2)
    c1 = torch.lerp(c2[..., 0], c2[..., 1], w1)
    value = torch.lerp(c1[..., 0], c1[..., 1], w0)
    if not with_grad:
        return value, None
    # d value / d w_d: the difference of the two faces along axis d, interpolated over the others.
    d4 = c4[..., 1] - c4[..., 0]
    d4 = torch.lerp(d4[..., 0], d4[..., 1], w2)
    d4 = torch.lerp(d4[..., 0], d4[..., 1], w1)
    d3 = c3[..., 1] - c3[..., 0]
    d3 = torch.lerp(d3[..., 0], d3[..., 1], w1)
    d2 = c2[..., 1] - c2[..., 0]
    grad = torch.stack([c1[..., 1] - c1[..., 0], torch.lerp(d2[..., 0], d2[..., 1], w0),
                        torch.lerp(d3[..., 0], d3[..., 1], w0), torch.lerp(d4[..., 0], d4[..., 1], w0)], -1)
    return value, grad * slopes


class _Multilinear4d(torch.autograd.Function):
    """Value and coordinate gradient in one pass (``multilinear_4d_and_grad``). Backward is one multiply;
    autograd would keep ~30 intermediates."""

    @staticmethod
    def forward(ctx, flat: torch.Tensor, index: torch.Tensor, coords: torch.Tensor, sizes: tuple) -> torch.Tensor:
        value, grad = multilinear_4d_and_grad(flat, index, coords, sizes, ctx.needs_input_grad[2])
        if grad is not None:
            ctx.save_for_backward(grad)
        return value

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        (grad,) = ctx.saved_tensors
        return None, None, grad_out.unsqueeze(1) * grad, None


def multilinear_4d(grid: torch.Tensor, index: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Multilinear interpolation in stacked 4-D grids, last axis periodic.

    grid (G, n1, n2, n3, n4), index (N,) long into G, coords (N, 4) fractional indices (clamped into
    [0, n-1] on the first three axes, wrapped on the last) -> (N,). Differentiable in coords (not in
    grid): guidance pays for this lookup on every guided step, so value and gradient share one pass.
    """
    return _Multilinear4d.apply(grid.reshape(-1), index, coords, tuple(grid.shape[1:]))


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
        rows = self.lookup_rows(set_index, steps_to_go)
        local = to_target_frame(states, targets)
        value, excess = self._local_value(local, targets[:, 2], rows)
        return self._limited(value, excess, targets[:, 2], rows)[0]

    def lookup_rows(self, set_index: torch.Tensor, steps_to_go: torch.Tensor) -> LookupRows:
        """What a lookup's rows need of the set and the slice (set_index (N,), steps_to_go (N,) in [1, K]).

        It depends on neither state nor target, so guidance makes it once per request (``value_and_grad``).
        """
        set_index, slice_index = set_index.long(), steps_to_go.long() - 1
        vmax, tol = self.v_max[set_index], self.speed_tol[set_index]
        extent = self.extent[set_index, slice_index]
        return LookupRows(set_index * (self.n_v0 * self.slices) + slice_index, vmax, extent,
                          2.0 * extent / (self.nx - 1), vmax / (self.nv - 1), vmax / (self.n_v0 - 1), tol,
                          self.radius[set_index] / tol)

    def value_and_grad(self, states: torch.Tensor, targets: torch.Tensor,
                       rows: LookupRows) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``value`` and its derivatives without autograd: value (N,), d value / d states (N, 4) and
        d value / d targets (N, 4); states and targets as for ``value``, rows from ``lookup_rows``.

        Each row's value depends on that row alone, so these two are its whole Jacobian. Guidance needs
        only this gradient; by hand it takes a fraction of autograd's ops. The value is ``value``'s
        arithmetic; the derivatives are autograd's, subgradients included (half to each side at a tie of
        the maximum, the clamps' masks inclusive, sign(0) = 0).
        """
        local = to_target_frame(states, targets)
        v0 = targets[:, 2]
        p = self._grid_point(local, v0, rows)
        (v_lo, v_hi), (d_lo, d_hi) = multilinear_4d_and_grad(self._flat.view(-1), p.base, p.coords,
                                                             tuple(self._flat.shape[1:]), shifts=(0, self.slices))
        wb = p.wb
        interp = (1.0 - wb) * v_lo + wb * v_hi
        value, too_fast, top, outside = self._limited(interp, p.excess, v0, rows)
        one = value.new_ones(())
        tie = interp == too_fast  # torch.maximum's gradient: half to each side at a tie
        d_top = torch.where(outside, (top >= 0.0).to(value.dtype), one)
        d_interp = d_top * torch.where(tie, 0.5, (interp > too_fast).to(value.dtype))  # d value / d interp
        d_fast = d_top * torch.where(tie, 0.5, (interp < too_fast).to(value.dtype))
        d_excess = outside.to(value.dtype) * _OUTSIDE_SLOPE
        g = d_interp.unsqueeze(1) * ((1.0 - wb).unsqueeze(1) * d_lo + wb.unsqueeze(1) * d_hi)  # d / d coords
        lx, ly, lv = local[:, 0], local[:, 1], local[:, 2]
        d_lx = g[:, 0] / rows.cell + d_excess * torch.sign(lx) * (lx.abs() - rows.extent >= 0.0)
        d_ly = (g[:, 1] / rows.cell + d_excess * (ly.abs() - rows.extent >= 0.0)) * torch.sign(ly)
        d_lv = g[:, 2] / rows.v_step + d_excess * (lv - rows.vmax >= 0.0)
        d_lth = g[:, 3] / (2.0 * math.pi / self.ntheta) * torch.where(ly < 0, -one, one)
        d_v0 = d_interp * (v_hi - v_lo) * p.d_wb + d_fast * rows.fast_slope
        # Back through to_target_frame: (dx, dy) rotated by -theta_t; theta_t turns the frame.
        c, s = torch.cos(targets[:, 3]), torch.sin(targets[:, 3])
        d_x, d_y = c * d_lx - s * d_ly, s * d_lx + c * d_ly
        d_states = torch.stack([d_x, d_y, d_lv, d_lth], 1)
        d_targets = torch.stack([-d_x, -d_y, d_v0, d_lx * ly - d_ly * lx - d_lth], 1)
        return value, d_states, d_targets

    def _limited(self, value: torch.Tensor, excess: torch.Tensor, v0: torch.Tensor, rows: LookupRows):
        """The interpolated value with the speed limit and the outside slope: (value, too_fast, the max of the
        two, outside), all (N,)."""
        too_fast = (v0 - rows.vmax - rows.tol) * rows.fast_slope
        top = torch.maximum(value, too_fast)
        outside = excess > 0
        return torch.where(outside, top.clamp_min(0.0) + _OUTSIDE_SLOPE * excess, top), too_fast, top, outside

    def local_value(self, local: torch.Tensor, v0: torch.Tensor, set_index: torch.Tensor,
                    slice_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value of target-frame states, interpolated over v0 bins.

        local (N, 4), v0 (N,), set_index (N,), slice_index (N,) 0-based -> value (N,) and
        excess (N,): how far (m, and m/s for speed above v_max) the state lies outside the grid.
        """
        return self._local_value(local, v0, self.lookup_rows(set_index, slice_index.long() + 1))

    def _local_value(self, local: torch.Tensor, v0: torch.Tensor,
                     rows: LookupRows) -> tuple[torch.Tensor, torch.Tensor]:
        p = self._grid_point(local, v0, rows)
        if p.coords.requires_grad:  # autograd carries the lookup's gradient on (guidance by autograd)
            v = multilinear_4d(self._flat, torch.cat([p.base, p.base + self.slices]), p.coords.repeat(2, 1))
            v_lo, v_hi = v.chunk(2)
        else:  # no graph (the final feasibility): both v0 bins from one corner search, the same values
            sizes = tuple(self._flat.shape[1:])
            (v_lo, v_hi), _ = multilinear_4d_and_grad(self._flat.view(-1), p.base, p.coords, sizes, with_grad=False,
                                                      shifts=(0, self.slices))
        return (1.0 - p.wb) * v_lo + p.wb * v_hi, p.excess

    def _grid_point(self, local: torch.Tensor, v0: torch.Tensor, rows: LookupRows) -> _GridPoint:
        """Where target-frame states (N, 4) with target speeds v0 (N,) fall in the stored grids."""
        extent, cell, vmax = rows.extent, rows.cell, rows.vmax
        y = local[:, 1]
        th = torch.where(y < 0, -local[:, 3], local[:, 3])  # mirror y -> -y, theta -> -theta
        coords = torch.stack([(local[:, 0] + extent) / cell, y.abs() / cell, local[:, 2] / rows.v_step,
                              (th + math.pi) / (2.0 * math.pi / self.ntheta)], dim=1)
        excess = ((local[:, 0].abs() - extent).clamp_min(0.0) + (y.abs() - extent).clamp_min(0.0)
                  + (local[:, 2] - vmax).clamp_min(0.0))
        raw = v0 / rows.bin_width
        f = raw.clamp(0.0, self.n_v0 - 1.0)
        b0 = f.detach().floor().clamp(max=self.n_v0 - 2).long()
        wb = f - b0.to(f.dtype)
        d_wb = ((raw >= 0.0) & (raw <= self.n_v0 - 1.0)).to(raw.dtype) / rows.bin_width  # clamp's mask
        return _GridPoint(coords, excess, wb, d_wb, rows.base + b0 * self.slices)


@dataclass(frozen=True)
class LookupRows:
    """Per-row constants of a BRS lookup (``ReachField.lookup_rows``), all (N,)."""

    base: torch.Tensor  # long: the row's set and slice in the flattened grids, at v0 bin 0
    vmax: torch.Tensor  # the set's top speed
    extent: torch.Tensor  # half-width of the x and y grid (m)
    cell: torch.Tensor  # grid spacing of x and y (m)
    v_step: torch.Tensor  # grid spacing of the speed axis
    bin_width: torch.Tensor  # spacing of the target-speed bins
    tol: torch.Tensor  # the set's speed tolerance
    fast_slope: torch.Tensor  # value per m/s of target speed beyond v_max + tol


@dataclass(frozen=True)
class _GridPoint:
    coords: torch.Tensor  # (N, 4) fractional indices into a 4-D grid
    excess: torch.Tensor  # (N,) how far outside the grid
    wb: torch.Tensor  # (N,) weight of the upper v0 bin
    d_wb: torch.Tensor  # (N,) d wb / d v0 (not part of the value)
    base: torch.Tensor  # (N,) long: the lower v0 bin's grid in the flattened stack
