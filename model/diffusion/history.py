"""What every forecaster conditions on: history features and the encoder that reads them.

Features per observed step, in the agent frame (origin at the last point, x along its heading):
position (2), backward velocity (2), social context (``context_dim``) and a validity flag (1), so
``feature_dim(context_dim)`` wide. Histories shorter than ``obs_steps`` are left-padded with zeros and
flagged invalid; training truncates a share of the histories at random (down to ``min_history``) so
that a model learns to use the flag. Our policy and both baselines use these features and this encoder.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from model.config import DataConfig
from model.data.windows import Windows
from model.frames import agent_frame, to_frame

_MOTION_DIM = 4  # position and backward velocity, 2 each


def feature_dim(context_dim: int) -> int:
    """Width of one step's features: position, velocity, ``context_dim`` context values, validity flag."""
    return _MOTION_DIM + context_dim + 1


def history_features(history: np.ndarray, context: np.ndarray | None, obs_steps: int, context_dim: int,
                     min_step: float) -> np.ndarray:
    """Features ``(B, obs_steps, feature_dim(context_dim))`` of equal-length histories ``(B, T, 2)``, T >= 2.

    context: (B, T, context_dim) or None (zeros). Only the last ``obs_steps`` points are used.
    """
    b, t = history.shape[:2]
    origin, heading = agent_frame(history, min_step)
    local = to_frame(history, origin, heading)[:, -obs_steps:]
    n = local.shape[1]
    vel = np.zeros_like(local)
    vel[:, 1:] = np.diff(local, axis=1)
    feats = np.zeros((b, obs_steps, feature_dim(context_dim)))
    feats[:, obs_steps - n:, 0:2] = local
    feats[:, obs_steps - n:, 2:4] = vel
    if context is not None and context_dim:
        feats[:, obs_steps - n:, _MOTION_DIM:_MOTION_DIM + context_dim] = context[:, -obs_steps:]
    feats[:, obs_steps - n:, -1] = 1.0
    return feats


def window_features(windows: Windows, dc: DataConfig) -> np.ndarray:
    """Features ``(N, obs_steps, feature_dim)`` of training windows, with the recordings' own context."""
    return history_features(windows.history, windows.context[:, :dc.obs_steps], dc.obs_steps, dc.context_dim,
                            dc.stationary_speed * dc.dt)


class Normalizer(nn.Module):
    """Per-feature affine normaliser; its fitted statistics travel inside the checkpoint."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, x: torch.Tensor) -> None:
        flat = x.reshape(-1, x.shape[-1])
        self.mean.copy_(flat.mean(0))
        self.std.copy_(flat.std(0).clamp(min=1e-3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class HistoryEncoder(nn.Module):
    """Features ``(B, obs_steps, feature_dim(context_dim))`` -> encoding ``(B, d_model)``.

    Normalise, zero the invalid (padded) steps, then an MLP over the flattened steps. The
    normaliser's fitted statistics are buffers, so they travel in the checkpoint.
    """

    def __init__(self, obs_steps: int, context_dim: int, hidden: int, d_model: int):
        super().__init__()
        dim = feature_dim(context_dim)
        self.normalizer = Normalizer(dim)
        self.mlp = nn.Sequential(
            nn.Flatten(1), nn.Linear(obs_steps * dim, hidden), nn.GELU(),
            nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, d_model))

    def masked_input(self, feats: torch.Tensor) -> torch.Tensor:
        """The MLP's input ``(B, obs_steps, F)``: normalised features with the invalid steps zeroed."""
        return self.normalizer(feats) * feats[..., -1:]

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.masked_input(feats))
