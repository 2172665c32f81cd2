"""The hard feasibility check's BRS values, compiled (numba; imported by ``model.reach.runtime`` on first use).

The same values as ``model.reach.guidance.transition_values`` (the torch reference, which guidance's soft check
keeps using for autograd): for each row, token and k = 1..C, the BRS value of the state k steps before the
token's target. Torch spends about thirty whole-tensor ops on that, each over every checked state; here each
state is one pass through a loop that reads its 32 grid corners. A ``draw`` 200 request scores every one of its
M draws, so that is where this counts.

Float64 arithmetic on the float32 inputs: the values agree with torch's float32 ones to rounding (about 1e-6 m),
so only a state within that of the boundary can be judged otherwise. Module-level functions, so that numba's
on-disk cache (``cache=True``) keeps their machine code between runs.
"""

import math

import numpy as np
from numba import njit

_STILL_EPS = 1e-6  # model.reach.dynamics._STILL_EPS: below this a step has no heading
_OUTSIDE_SLOPE = 1.0  # model.reach.field._OUTSIDE_SLOPE


@njit(cache=True, inline="always")
def _lerp(a, b, w):
    # torch.lerp's formula on CPU, so that the interpolation rounds as torch's does.
    if w < 0.5:
        return a + w * (b - a)
    return b - (b - a) * (1.0 - w)


@njit(cache=True, inline="always")
def _point(history, future, b, i):
    """Point i of row b of [history, future]."""
    h = history.shape[1]
    if i < h:
        return np.float64(history[b, i, 0]), np.float64(history[b, i, 1])
    return np.float64(future[b, i - h, 0]), np.float64(future[b, i - h, 1])


@njit(cache=True, inline="always")
def _state(history, future, b, j, dt):
    """(x, y, v, theta) of point j+1 of row b by a backward difference (``states_from_positions``)."""
    x0, y0 = _point(history, future, b, j)
    x1, y1 = _point(history, future, b, j + 1)
    dx, dy = x1 - x0, y1 - y0
    r2 = dx * dx + dy * dy
    v = math.sqrt(r2 + _STILL_EPS * _STILL_EPS) / dt
    theta = 0.0 if r2 < _STILL_EPS * _STILL_EPS else math.atan2(dy, dx)
    return x1, y1, v, theta


@njit(cache=True, inline="always")
def _face(flat, lin, w2, w3, s2, h0, h1):
    """Axes 2 and 3 (the heading) contracted at the cell's face whose lowest corner is ``lin``."""
    lo = _lerp(np.float64(flat[lin + h0]), np.float64(flat[lin + h1]), w3)
    hi = _lerp(np.float64(flat[lin + s2 + h0]), np.float64(flat[lin + s2 + h1]), w3)
    return _lerp(lo, hi, w2)


@njit(cache=True, inline="always")
def _corners(flat, lin, w0, w1, w2, w3, s0, s1, s2, h0, h1):
    """The multilinear value in the cell whose lowest corner is ``lin``, contracted as ``model.reach.field``
    does: the heading axis first, then axes 2, 1 and 0."""
    a0 = _lerp(_face(flat, lin, w2, w3, s2, h0, h1), _face(flat, lin + s1, w2, w3, s2, h0, h1), w1)
    a1 = _lerp(_face(flat, lin + s0, w2, w3, s2, h0, h1), _face(flat, lin + s0 + s1, w2, w3, s2, h0, h1), w1)
    return _lerp(a0, a1, w0)


@njit(cache=True)
def transition_values(history, future, lengths, sets, tau, chunk_steps, flat, sizes, v_max, speed_tol, radius,
                      extent, n_v0, slices, dt):
    """BRS values (B, tau, C) float64 and valid (B, tau, C) bool of the checked states.

    history (B, H, 2) float32, left-padded; future (B, T >= tau*C, 2) float32; lengths (B,): real history points;
    sets (B,): each row's v_max set; flat: the field's grids flattened (1-D float32), whose 4-D shape is ``sizes``
    (nx, ny, nv, ntheta); v_max, speed_tol, radius (S,) and extent
    (S, K) the field's; n_v0 target-speed bins, slices K, dt seconds.
    """
    n_rows, h = history.shape[0], history.shape[1]
    nx, ny, nv, nth = sizes[0], sizes[1], sizes[2], sizes[3]
    s2 = nth
    s1 = nv * nth
    s0 = ny * nv * nth
    grid = nx * s0
    th_cell = 2.0 * math.pi / nth
    values = np.zeros((n_rows, tau, chunk_steps))
    valid = np.zeros((n_rows, tau, chunk_steps), dtype=np.bool_)
    for b in range(n_rows):
        si = sets[b]
        first_valid = h - lengths[b]
        vmax = np.float64(v_max[si])
        tol = np.float64(speed_tol[si])
        fast_slope = np.float64(radius[si]) / tol
        v_step = vmax / (nv - 1)
        bin_width = vmax / (n_v0 - 1)
        for tok in range(tau):
            target_idx = h - 2 + tok * chunk_steps + 1  # the state of point i is state i - 1
            tx, ty, tv, tth = _state(history, future, b, target_idx, dt)
            c, sn = math.cos(tth), math.sin(tth)
            # The target speed's two v0 bins (clamped into the stored ones) and the speed limit.
            f = min(max(tv / bin_width, 0.0), n_v0 - 1.0)
            b0 = min(math.floor(f), n_v0 - 2)
            wb = f - b0
            too_fast = (tv - vmax - tol) * fast_slope
            for k in range(1, chunk_steps + 1):
                state_idx = target_idx - k
                if state_idx < 0 or state_idx < first_valid:  # a history state without a predecessor
                    continue
                valid[b, tok, k - 1] = True
                sx, sy, sv, sth = _state(history, future, b, state_idx, dt)
                dx, dy = sx - tx, sy - ty
                lx, ly = c * dx + sn * dy, -sn * dx + c * dy
                th = (sth - tth + math.pi) % (2.0 * math.pi) - math.pi  # Python's %, as torch.remainder
                ext = np.float64(extent[si, k - 1])
                cell = 2.0 * ext / (nx - 1)
                if ly < 0:  # the grids hold y >= 0: mirror y -> -y, theta -> -theta
                    th = -th
                coords = ((lx + ext) / cell, abs(ly) / cell, sv / v_step, (th + math.pi) / th_cell)
                excess = max(abs(lx) - ext, 0.0) + max(abs(ly) - ext, 0.0) + max(sv - vmax, 0.0)
                # Corners: axes 0-2 clamped into the grid, the heading axis wrapped.
                c0 = min(max(coords[0], 0.0), nx - 1.0)
                c1 = min(max(coords[1], 0.0), ny - 1.0)
                c2 = min(max(coords[2], 0.0), nv - 1.0)
                c3 = coords[3] % nth
                i0 = min(math.floor(c0), nx - 2)
                i1 = min(math.floor(c1), ny - 2)
                i2 = min(math.floor(c2), nv - 2)
                i3 = min(math.floor(c3), nth - 1)
                h1 = 0 if i3 + 1 == nth else i3 + 1
                base = (si * n_v0 * slices + (k - 1) + b0 * slices) * grid + i0 * s0 + i1 * s1 + i2 * s2
                w0, w1, w2, w3 = c0 - i0, c1 - i1, c2 - i2, c3 - i3
                v_lo = _corners(flat, base, w0, w1, w2, w3, s0, s1, s2, i3, h1)
                v_hi = _corners(flat, base + slices * grid, w0, w1, w2, w3, s0, s1, s2, i3, h1)
                top = max((1.0 - wb) * v_lo + wb * v_hi, too_fast)
                values[b, tok, k - 1] = max(top, 0.0) + _OUTSIDE_SLOPE * excess if excess > 0 else top
    return values, valid
