"""The history encoder of the baselines: the same features, normaliser and MLP as ``ActionPolicy``."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from model.policy import Normalizer, truncate_features


class HistoryEncoder(nn.Module):
    """Features ``(B, obs_steps, feat_dim)`` of ``model.policy.history_features`` -> encoding ``(B, d_model)``.

    The normaliser's fitted statistics are buffers, so they travel in the checkpoint; invalid
    (padded) steps are zeroed after normalising, exactly as ``ActionPolicy.encode_history`` does.
    """

    def __init__(self, obs_steps: int, feat_dim: int, hidden: int, d_model: int):
        super().__init__()
        self.normalizer = Normalizer(feat_dim)
        self.mlp = nn.Sequential(
            nn.Flatten(1), nn.Linear(obs_steps * feat_dim, hidden), nn.GELU(),
            nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, d_model))

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        valid = feats[..., -1:]
        return self.mlp(self.normalizer(feats) * valid)


def random_truncation(feats: np.ndarray, rng: np.random.Generator, share: float, min_history: int) -> np.ndarray:
    """Features ``(B, obs, F)`` with a ``share`` of the rows truncated to a random length >= min_history."""
    obs = feats.shape[1]
    keep = np.full(len(feats), obs)
    cut = rng.random(len(feats)) < share
    keep[cut] = rng.integers(min_history, obs + 1, int(cut.sum()))
    return truncate_features(feats, keep)
