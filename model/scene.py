"""Scene helpers for callers that send several agents at once: social context from one another.

The agents of one request are one scene and their histories end at the same instant, so history
step ``-1`` of every agent is the same moment; a shorter history simply starts later.
"""

from __future__ import annotations

import numpy as np

from model.data.context import sector_context
from model.frames import headings


def aligned_others(histories: list[np.ndarray], i: int) -> np.ndarray:
    """Positions of the other agents at agent i's history steps: (T_i, M, 2), NaN where unknown."""
    t_i = len(histories[i])
    others = [h for j, h in enumerate(histories) if j != i]
    out = np.full((t_i, len(others), 2), np.nan)
    for m, h in enumerate(others):
        n = min(len(h), t_i)
        out[t_i - n:, m] = h[len(h) - n:]
    return out


def neighbor_context(histories: list[np.ndarray], n_sectors: int, radius: float, min_step: float) -> list[np.ndarray]:
    """Social context (T_i, n_sectors) of every agent, from the other agents of the same scene."""
    return [sector_context(h, headings(h, min_step), aligned_others(histories, i), n_sectors, radius)
            for i, h in enumerate(histories)]
