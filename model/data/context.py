"""Social context per step, from the other pedestrians present at that same step (nothing of the future).

Two kinds (``DataConfig.context_kind``):

- "sectors": feature ``s`` of a step is ``max(0, 1 - d_s / radius)`` where ``d_s`` is the distance to the
  nearest other pedestrian whose bearing, relative to the agent's heading at that step, falls in sector ``s``.
- "tracks": the ``k`` nearest others within ``radius``, nearest first, each as its offset and its velocity
  relative to the agent's (both in the agent's heading frame at that step, metres and metres per step) and a
  presence flag; an empty slot is all zeros. A neighbour seen for the first time at a step has no velocity
  yet and counts as moving with the agent there.
"""

from __future__ import annotations

import numpy as np


def sector_nearness(rel: np.ndarray, heading: np.ndarray, n_sectors: int,
                    radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Sector (...,) int64 and nearness (...,) in [0, 1] of others at offsets ``rel (..., 2)`` from an agent.

    heading broadcasts against ``rel[..., 0]``. Absent others (NaN offsets) and the agent itself (zero
    offset) get nearness 0, in sector 0 or wherever: they never count.
    """
    dist = np.hypot(rel[..., 0], rel[..., 1])
    present = np.isfinite(dist) & (dist > 1e-6)
    bearing = np.where(present, np.arctan2(rel[..., 1], rel[..., 0]) - heading, 0.0)
    sector = np.floor(((bearing + np.pi) % (2 * np.pi)) / (2 * np.pi) * n_sectors).astype(np.int64)
    sector = np.clip(sector, 0, n_sectors - 1)
    near = np.where(present, np.clip(1.0 - dist / radius, 0.0, 1.0), 0.0)
    return sector, near


def sector_context(
    positions: np.ndarray, heading: np.ndarray, others: np.ndarray, n_sectors: int, radius: float
) -> np.ndarray:
    """Context ``(T, n_sectors)`` for one agent.

    positions: (T, 2) the agent; heading: (T,) its heading; others: (T, M, 2) other pedestrians at the
    same steps, NaN where absent.
    """
    out = np.zeros((positions.shape[0], n_sectors))
    if n_sectors == 0:  # a model without social context
        return out
    sector, near = sector_nearness(others - positions[:, None, :], heading[:, None], n_sectors, radius)
    t_idx = np.broadcast_to(np.arange(positions.shape[0])[:, None], sector.shape)
    np.maximum.at(out, (t_idx, sector), near)
    return out


def track_slots(rel: np.ndarray, rel_vel: np.ndarray, heading: np.ndarray, k: int, radius: float) -> np.ndarray:
    """The "tracks" features ``(..., k * TRACK_FEATURES)`` of others at offsets ``rel (..., M, 2)``.

    rel_vel: (..., M, 2) the others' velocities minus the agent's, NaN where unknown (then zero);
    heading: (...,) the agent's heading. Absent others (NaN offsets), the agent itself (zero offset) and
    anyone beyond ``radius`` fill no slot.
    """
    lead, m = rel.shape[:-2], rel.shape[-2]
    if m < k:  # fewer others than slots: pad with absent ones
        pad = np.full((*lead, k - m, 2), np.nan)
        rel, rel_vel = np.concatenate([rel, pad], -2), np.concatenate([rel_vel, pad], -2)
    dist = np.hypot(rel[..., 0], rel[..., 1])
    seen = np.isfinite(dist) & (dist > 1e-6) & (dist <= radius)
    order = np.argsort(np.where(seen, dist, np.inf), axis=-1, kind="stable")[..., :k]
    seen = np.take_along_axis(seen, order, -1)
    picked = [np.take_along_axis(a, order[..., None], -2) for a in (rel, rel_vel)]
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]

    def local(v):  # R(heading)^T v, per slot
        return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)

    feats = np.concatenate([local(picked[0]), local(np.nan_to_num(picked[1])), np.ones((*seen.shape, 1))], -1)
    feats = np.where(seen[..., None], feats, 0.0)
    return feats.reshape(*lead, k * feats.shape[-1])


def backward_velocity(points: np.ndarray) -> np.ndarray:
    """Backward differences ``(..., T, 2)`` of ``points (..., T, 2)``; NaN at the first step and after a gap."""
    vel = np.full(points.shape, np.nan)
    vel[..., 1:, :] = np.diff(points, axis=-2)
    return vel


def tracks_context(positions: np.ndarray, heading: np.ndarray, others: np.ndarray, others_before: np.ndarray,
                   k: int, radius: float) -> np.ndarray:
    """"tracks" context ``(T, k * TRACK_FEATURES)`` for one agent.

    positions: (T, 2) the agent; heading: (T,); others: (T, M, 2) at the same steps, NaN where absent;
    others_before: (M, 2) the others one step before the first, NaN where absent (their first velocity).
    """
    own = np.nan_to_num(backward_velocity(positions))  # the agent's first step: at rest, as a history's is
    vel = np.diff(np.concatenate([others_before[None], others], 0), axis=0)
    return track_slots(others - positions[:, None, :], vel - own[:, None, :], heading, k, radius)
