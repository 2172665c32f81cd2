"""Forecast metrics: minADE/minFDE@K (minimum over samples taken separately, as Social-GAN does),
multimodality, feasibility rates and codec round-trip error."""

from __future__ import annotations

import numpy as np


def ade_fde(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-trajectory ADE and FDE ``(...,)`` of ``pred (..., T, 2)`` against ``truth (..., T, 2)``."""
    dist = np.linalg.norm(pred - truth, axis=-1)
    return dist.mean(-1), dist[..., -1]


def min_ade_fde(samples: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """minADE@K and minFDE@K: samples (N, K, T, 2), truth (N, T, 2); each minimum taken separately."""
    ade, fde = ade_fde(samples, truth[:, None])
    return float(ade.min(1).mean()), float(fde.min(1).mean())


def multimodality(samples: np.ndarray, rng: np.random.Generator, pairs: int = 20) -> float:
    """Mean l2 distance (averaged over steps) between ``pairs`` random sample pairs of the same input.

    samples: (N, K, T, 2) with K >= 2.
    """
    n, k = samples.shape[:2]
    if k < 2:
        return 0.0
    i = rng.integers(0, k, (n, pairs))
    j = (i + rng.integers(1, k, (n, pairs))) % k  # never the same sample twice
    rows = np.arange(n)[:, None]
    return float(np.linalg.norm(samples[rows, i] - samples[rows, j], axis=-1).mean())


def constant_velocity(history: np.ndarray, steps: int) -> np.ndarray:
    """CV baseline: the last backward displacement repeated. history (N, T, 2) -> (N, steps, 2)."""
    v = history[:, -1] - history[:, -2]
    return history[:, -1, None] + v[:, None] * np.arange(1, steps + 1)[None, :, None]


def constant_velocity_sampled(
    history: np.ndarray, steps: int, samples: int, rng: np.random.Generator, sigma_deg: float = 25.0
) -> np.ndarray:
    """CV-S (Schöller et al. 2020): CV with Gaussian heading noise. Returns (N, samples, steps, 2)."""
    v = history[:, -1] - history[:, -2]
    angle = np.deg2rad(rng.normal(0.0, sigma_deg, (history.shape[0], samples)))
    c, s = np.cos(angle), np.sin(angle)
    vx = c * v[:, None, 0] - s * v[:, None, 1]
    vy = s * v[:, None, 0] + c * v[:, None, 1]
    vel = np.stack([vx, vy], -1)
    return history[:, None, -1, None] + vel[:, :, None] * np.arange(1, steps + 1)[None, None, :, None]
