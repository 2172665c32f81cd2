"""Offline backward reachable sets (BRS) of the extended Dubins car, in the target's frame.

The dynamics are invariant under translation and rotation, so one set per (v_max, target speed v0)
covers every target: the target sits at the origin with heading 0 and speed v0.

1. Value function. ``V_k(s) <= 0`` means: from state s = (x, y, v, theta), some admissible control
   reaches the target set exactly ``k*dt`` later (per slice, ``cfg.tube = False``, the default) or
   within ``<= k*dt`` (tube). The target set is

       |(x, y)| <= r   and   (e_along / tol_along)^2 + (e_across / tol_across(v0))^2 <= 1

   with e the velocity error as a vector, split along / across the target's heading, and
   ``tol_across(v0) = max(velocity_tol, v0 * heading_tol)``. Backward-difference noise is isotropic
   in velocity, so a slow target leaves the heading free and a fast one pins it to +-heading_tol.
   ``l(s) = max(|p| - r, r * (ellipse radius - 1))`` reads as meters outside; so does V, and
   ``ReachConfig.softness`` is in that unit.
2. Scheme. Semi-Lagrangian value iteration ``V_{j+1}(s) = min_u V_j(Phi_u(s, h))`` over the 9 extreme
   controls, ``h = dt / substeps``, ``Phi`` the forward flow (speed saturated to [0, v_max]), V_j read
   with cubic splines (``scipy.ndimage.map_coordinates(order=3)``, theta periodic). The first step
   reads ``l`` exactly; the tube takes ``min(l, .)`` each step. After each step V is raised to the
   true lower bound ``|p| - v_max*t - r``, which removes the cubic undershoot at the set's far tip.
3. Grids. Slice k (k = 1..chunk_steps) has its own (x, y) half width
   ``E_k = (v_max*k*dt + r)*(1 + extent_margin)``: nothing farther can reach the target, so every slice
   gets the same relative resolution. Only y >= 0 is stored (mirror ``V(x, -y, v, -theta) = V(x, y, v,
   theta)``). Tolerances are raised to at least ``min_tol_cells`` grid cells.
4. Defaults (dt = 0.4 s, 4 slices): 3 v_max sets (1, 2, 3 m/s) x 5 v0 bins x 4 slices of
   31 x 16 x 9 x 20 (x, y >= 0, v, theta) nodes = 5.36 M values, 10.7 MB as float16. Cells: 0.056 m
   (v_max 1, k = 1) to 0.41 m (v_max 3, k = 4) in position, v_max/8 in speed, 18 deg in heading.
   Tolerances: r = 0.3 m; along 0.3 / 0.5 / 0.75 m/s (v_max 1 / 2 / 3); across >= 0.3 m/s and
   >= v0 * 0.63 rad (36 deg, two heading cells). The build runs once, offline (``reachcast brs``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from model.config import ReachConfig
from model.reach.dynamics import DubinsLimits, extreme_controls, step

_PAD = 3  # periodic padding of the heading axis; a cubic stencil needs 2 cells either side
_FLOW_SUBSTEPS = 2  # midpoint steps inside one solver step h
_F16_SNAP = 1e-4  # meters; |V| below this is stored as +-_F16_SNAP so float16 keeps its sign


@dataclass(frozen=True)
class Tolerances:
    radius: float  # meters around the target position
    along: float  # m/s, velocity error along the target's heading (a speed error)
    across_min: float  # m/s, smallest velocity error across the target's heading
    heading_min: float  # rad; the across tolerance is at least v0 * heading_min


def tolerances(cfg: ReachConfig, v_max: float) -> Tolerances:
    """The target-set tolerances of one v_max set, raised to ``min_tol_cells`` grid cells."""
    dv = v_max / (cfg.nv - 1)
    dth = 2.0 * np.pi / cfg.ntheta
    return Tolerances(radius=cfg.target_radius,
                      along=max(cfg.speed_tol, cfg.min_tol_cells * dv),
                      across_min=cfg.velocity_tol,
                      heading_min=max(cfg.heading_tol, cfg.min_tol_cells * dth))


def across_tol(tol: Tolerances, v0: float) -> float:
    """Velocity tolerance (m/s) across the heading of a target moving at v0."""
    return float(max(tol.across_min, v0 * tol.heading_min))


def target_function(states: np.ndarray, v0: float, tol: Tolerances) -> np.ndarray:
    """l(s) in meters, <= 0 inside the target set; states (..., 4) in the target frame -> (...).

    The velocity error is measured as a vector, split along / across the target's heading, in an
    ellipse: backward-difference noise is isotropic in velocity, so a slow walker's heading is free.
    """
    r = tol.radius
    d_pos = np.hypot(states[..., 0], states[..., 1]) - r
    v, th = states[..., 2], states[..., 3]
    e_along = (v * np.cos(th) - v0) / tol.along
    e_across = v * np.sin(th) / across_tol(tol, v0)
    d_vel = (np.hypot(e_along, e_across) - 1.0) * r
    return np.maximum(d_pos, d_vel)


def slice_extent(cfg: ReachConfig, v_max: float, t: float) -> float:
    """(x, y) half width (m) of the grid for time-to-go t (s)."""
    return (v_max * t + cfg.target_radius) * (1.0 + cfg.extent_margin)


def grid_axes(cfg: ReachConfig, v_max: float, extent: float) -> tuple[np.ndarray, ...]:
    """Axes of the stored half grid: x (nx,), y >= 0 (nx//2+1,), v (nv,), theta (ntheta,)."""
    if cfg.nx % 2 == 0 or cfg.ntheta % 2:
        raise ValueError("ReachConfig: nx must be odd and ntheta even (mirror symmetry)")
    x = np.linspace(-extent, extent, cfg.nx)
    y = np.linspace(0.0, extent, cfg.nx // 2 + 1)
    v = np.linspace(0.0, v_max, cfg.nv)
    th = -np.pi + np.arange(cfg.ntheta) * (2.0 * np.pi / cfg.ntheta)
    return x, y, v, th


def grid_states(axes: tuple[np.ndarray, ...]) -> np.ndarray:
    """All grid states, shape (nx, ny, nv, ntheta, 4)."""
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def mirror_full(half: np.ndarray) -> np.ndarray:
    """Half grid (..., nx, ny, nv, nth) over y >= 0 -> full grid (..., nx, 2*ny-1, nv, nth) over y."""
    nth = half.shape[-1]
    flip = (-np.arange(nth)) % nth  # theta -> -theta on the grid -pi + j*dth
    lower = half[..., :, :0:-1, :, :][..., flip]
    return np.concatenate([lower, half], axis=-3)


def _coefficients(half: np.ndarray) -> np.ndarray:
    """Cubic B-spline coefficients of the full grid, heading axis padded periodically."""
    c = ndimage.spline_filter1d(mirror_full(half), 3, axis=3, mode="grid-wrap")
    for ax in range(3):
        c = ndimage.spline_filter1d(c, 3, axis=ax, mode="mirror")
    return np.concatenate([c[..., -_PAD:], c, c[..., :_PAD]], axis=3)


def _foot_coords(states: np.ndarray, cfg: ReachConfig, limits: DubinsLimits, h: float,
                 prev_extent: float) -> np.ndarray:
    """Fractional indices, in the previous full grid, of each state's flow under each control.

    states (N, 4) -> (9, 4, N). Points leaving the grid are clipped onto its border, whose values
    are positive by the extent margin, so they stay outside.
    """
    feet = step(states[None], extreme_controls(limits)[:, None], h, limits, _FLOW_SUBSTEPS)
    cell = 2.0 * prev_extent / (cfg.nx - 1)
    fx = np.clip((feet[..., 0] + prev_extent) / cell, 0, cfg.nx - 1)
    fy = np.clip((feet[..., 1] + prev_extent) / cell, 0, cfg.nx - 1)
    fv = np.clip(feet[..., 2] / (limits.v_max / (cfg.nv - 1)), 0, cfg.nv - 1)
    fth = (feet[..., 3] + np.pi) / (2.0 * np.pi / cfg.ntheta) % cfg.ntheta + _PAD
    return np.stack([fx, fy, fv, fth], axis=1)


def solve_set(cfg: ReachConfig, v_max: float, dt: float, chunk_steps: int,
              bar: tqdm | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Value grids of one v_max set for every v0 bin and slice.

    Returns values (n_v0, chunk_steps, nx, nx//2+1, nv, ntheta) float32 and extents (chunk_steps,).
    """
    limits = DubinsLimits(v_max, cfg.a_max, cfg.omega_max)
    tol = tolerances(cfg, v_max)
    v0s = np.linspace(0.0, v_max, cfg.n_v0)
    h = dt / cfg.substeps
    values, extents = [], []
    prev: list[np.ndarray] = []
    prev_extent = 0.0
    for j in range(1, chunk_steps * cfg.substeps + 1):
        extent = slice_extent(cfg, v_max, j * h)
        states = grid_states(grid_axes(cfg, v_max, extent))
        shape, flat = states.shape[:-1], states.reshape(-1, 4)
        if j == 1:  # read l exactly at the feet: no interpolation error in the first step
            feet = step(flat[None], extreme_controls(limits)[:, None], h, limits, _FLOW_SUBSTEPS)
            cur = [target_function(feet, v0, tol).min(0).reshape(shape) for v0 in v0s]
        else:
            coords = _foot_coords(flat, cfg, limits, h, prev_extent)
            cur = [_min_over_controls(_coefficients(p), coords).reshape(shape) for p in prev]
        if cfg.tube:
            cur = [np.minimum(c, target_function(states, v0, tol)) for c, v0 in zip(cur, v0s)]
        # Nothing farther than v_max*t + r reaches the target: a true lower bound on V, which also
        # removes the cubic undershoot that would otherwise grow the set's far tip by a fraction of a cell.
        bound = np.hypot(states[..., 0], states[..., 1]) - v_max * j * h - tol.radius
        cur = [np.maximum(c, bound) for c in cur]
        prev, prev_extent = cur, extent
        if j % cfg.substeps == 0:
            values.append(np.stack(cur))
            extents.append(extent)
        if bar is not None:
            bar.update(1)
    return np.stack(values, axis=1).astype(np.float32), np.array(extents)


def _min_over_controls(coeffs: np.ndarray, coords: np.ndarray) -> np.ndarray:
    # (9, 4, N) coordinates -> (N,) minimum over the controls of the cubic interpolant.
    out = None
    for c in coords:
        val = ndimage.map_coordinates(coeffs, c, order=3, mode="mirror", prefilter=False)
        out = val if out is None else np.minimum(out, val)
    return out


def to_float16(values: np.ndarray) -> np.ndarray:
    """float16 copy that keeps every node on its side of the boundary (V <= 0 is inside).

    A plain cast sends |V| below ~3e-8 to 0, and a tiny positive V would turn inside. Values within
    1e-4 m of 0 are snapped to -1e-4 (inside)
    or +1e-4 (outside), a shift far below any grid cell.
    """
    v = np.asarray(values, dtype=np.float32)
    near = np.abs(v) < _F16_SNAP
    v = np.where(near, np.where(v <= 0, -_F16_SNAP, _F16_SNAP), v)
    return v.astype(np.float16)


def build_cache(cfg: ReachConfig, dt: float, chunk_steps: int,
                progress: bool = True) -> dict[str, np.ndarray]:
    """Solve every v_max set; the dict that ``save_cache`` writes and ``ReachField`` reads.

    Keys: values (S, n_v0, K, nx, ny, nv, ntheta) float16 with K = chunk_steps and ny = nx//2+1;
    v_max (S,), extent (S, K), radius/speed_tol/across_tol_min/heading_tol_min (S,), and scalars as (1,)
    arrays: dt, a_max, omega_max, tube. All but values are float32.
    """
    sets = tuple(float(v) for v in cfg.v_max)
    if list(sets) != sorted(sets):
        raise ValueError("ReachConfig.v_max must be ascending")
    bar = tqdm(total=len(sets) * chunk_steps * cfg.substeps, desc="BRS", disable=not progress)
    solved = [solve_set(cfg, v_max, dt, chunk_steps, bar) for v_max in sets]
    bar.close()
    return assemble_cache(cfg, dt, solved)


def assemble_cache(cfg: ReachConfig, dt: float,
                   solved: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """The cache dict of ``build_cache`` from the (values, extents) of ``solve_set`` per v_max set."""
    sets = tuple(float(v) for v in cfg.v_max)
    tols = [tolerances(cfg, v) for v in sets]
    f32 = np.float32
    return {
        "values": to_float16(np.stack([v for v, _ in solved])),
        "v_max": np.array(sets, f32),
        "extent": np.stack([e for _, e in solved]).astype(f32),
        "radius": np.array([t.radius for t in tols], f32),
        "speed_tol": np.array([t.along for t in tols], f32),
        "across_tol_min": np.array([t.across_min for t in tols], f32),
        "heading_tol_min": np.array([t.heading_min for t in tols], f32),
        "dt": np.array([dt], f32),
        "a_max": np.array([cfg.a_max], f32),
        "omega_max": np.array([cfg.omega_max], f32),
        "tube": np.array([float(cfg.tube)], f32),
    }


def save_cache(path: str, cache: dict[str, np.ndarray]) -> None:
    """Write a cache with safetensors; the value grids as float16."""
    from safetensors.numpy import save_file

    out = {k: np.ascontiguousarray(v) for k, v in cache.items()}
    if out["values"].dtype != np.float16:
        out["values"] = to_float16(out["values"])
    save_file(out, str(path), metadata={"format": "reachcast-brs-v1"})


def load_cache(path: str) -> dict[str, np.ndarray]:
    """Read a cache written by ``save_cache`` (no pickle)."""
    from safetensors.numpy import load_file

    cache = load_file(str(path))
    missing = {"values", "v_max", "extent", "dt"} - set(cache)
    if missing:
        raise ValueError(f"{path}: not a reach cache, missing {sorted(missing)}")
    return cache
