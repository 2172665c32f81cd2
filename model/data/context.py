"""Social context: per step, the nearness of other pedestrians in each angular sector of the agent frame.

Feature ``s`` of a step is ``max(0, 1 - d_s / radius)`` where ``d_s`` is the distance to the nearest
other pedestrian whose bearing, relative to the agent's heading at that step, falls in sector ``s``.
Only pedestrians present at that same step are used, so nothing of the future leaks in.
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
