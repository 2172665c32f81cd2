"""Resampling of timestamped tracks onto the model's time grid.

The grid ends at the last timestamp and steps back by ``dt``; points between samples are linearly
interpolated (positions and context features alike). Only the last ``keep`` grid points are built:
the model conditions on the last obs_steps points, and the cap keeps a long time span (say, Unix times
years apart) from allocating a huge array.
"""

from __future__ import annotations

import numpy as np


class ResampleError(ValueError):
    """Timestamps that cannot be resampled; the message says why (the caller adds the field)."""


def check_timestamps(timestamps: np.ndarray, n_points: int) -> None:
    """Raise ``ResampleError`` unless there is one strictly increasing timestamp per point."""
    if timestamps.shape != (n_points,):
        raise ResampleError(f"expected {n_points} timestamps (one per history point), got {timestamps.size}")
    if n_points > 1 and not np.all(np.diff(timestamps) > 0):
        raise ResampleError("timestamps must be strictly increasing")


def grid(timestamps: np.ndarray, dt: float, keep: int) -> np.ndarray:
    """The resampling instants: at most ``keep`` of them, ``dt`` apart, ending at the last timestamp."""
    span = float(timestamps[-1] - timestamps[0])
    # The tolerance keeps a span of exactly n*dt (up to float error) from losing its first point.
    n = int(np.floor(span / dt + 1e-6)) + 1
    n = min(n, keep)
    return timestamps[-1] - dt * np.arange(n - 1, -1, -1, dtype=np.float64)


def resample(values: np.ndarray, timestamps: np.ndarray, instants: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values (T, D)`` sampled at ``timestamps (T,)`` at ``instants (N,)``."""
    if values.shape[0] == 1:
        return np.repeat(values, instants.size, axis=0)
    cols = [np.interp(instants, timestamps, values[:, d]) for d in range(values.shape[1])]
    return np.stack(cols, axis=1) if cols else np.zeros((instants.size, 0))


def resample_track(points: np.ndarray, timestamps: np.ndarray, dt: float, keep: int,
                   context: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Resample a history (T, 2) and, when given, its context (T, C) to ``dt``; see the module doc."""
    check_timestamps(timestamps, points.shape[0])
    instants = grid(timestamps, dt, keep)
    ctx = None if context is None else resample(context, timestamps, instants)
    return resample(points, timestamps, instants), ctx
