"""Short histories in training: features as if only the last few points had been seen.

Trackers send short tracks (a person who just appeared), so a share of the training windows is cut to a
random length; the features are cut in place rather than recomputed, which the feature layout allows.
"""

from __future__ import annotations

import numpy as np


def truncate_features(feats: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Features as if only the last ``keep[i]`` points of history i were seen; (B, obs, F) -> same.

    Positions are relative to the last point and velocities are backward differences, so dropping
    older steps only needs zeroing them and the first kept step's velocity.
    """
    out = feats.copy()
    obs = feats.shape[1]
    steps = np.arange(obs)[None]
    first = obs - keep[:, None]
    out[steps < first] = 0.0
    rows = np.arange(len(keep))
    out[rows, obs - keep, 2:4] = 0.0
    return out


def random_truncation(feats: np.ndarray, rng: np.random.Generator, share: float, min_history: int) -> np.ndarray:
    """Features ``(B, obs, F)`` with a ``share`` of the rows truncated to a random length >= min_history."""
    obs = feats.shape[1]
    keep = np.full(len(feats), obs)
    cut = rng.random(len(feats)) < share
    keep[cut] = rng.integers(min_history, obs + 1, int(cut.sum()))
    return truncate_features(feats, keep)
