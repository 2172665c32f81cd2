"""Calibration of forecast draws in the walker's own frame: along its heading, and across it.

Best-of-K scores say how close the nearest draw came, not whether the draws are spread like the truth. This
module asks the second question, per horizon step, in the agent frame (origin at the last observed point, x
along the heading): where the truth ranks among the M draws along the heading (a probability integral
transform: uniform with mean 0.5 when the draws are calibrated there), how far the draws' mean runs ahead of
the truth, and how wide the draws are across the heading against the truth's own sideways offset. Only walkers
that moved in their last observed step count: a standing walker has no heading to measure against.
"""

from __future__ import annotations

import numpy as np

from model.frames import agent_frame, to_frame

PIT_BINS = 5  # histogram bins of the along-heading rank


def heading_calibration(draws: np.ndarray, truth: np.ndarray, history: np.ndarray, min_step: float,
                        min_speed_step: float) -> dict:
    """Calibration of draws ``(N, M, T, 2)`` against truths ``(N, T, 2)`` after histories ``(N, H, 2)`` (world).

    ``min_step``: the frames' stationary step length; ``min_speed_step``: the last observed step (m) a walker
    must have moved to count. Returns ``walkers`` (how many counted) and, per step t (lists of length T):
    ``along_pit`` (mean share of draws behind the truth along the heading), ``along_pit_hist`` (T, PIT_BINS)
    counts, ``along_bias`` (m, the draws' mean minus the truth, along), ``cross_width`` (the draws' mean
    |offset| across the heading over the truth's) and ``cross_rank`` (mean share of draws nearer the heading
    line than the truth: below 0.5 when the draws are too wide).
    """
    m, t = draws.shape[1:3]
    last = history[:, -1] - history[:, -2]
    moving = np.hypot(last[:, 0], last[:, 1]) >= min_speed_step
    origin, heading = agent_frame(history[moving], min_step)
    local = to_frame(draws[moving].reshape(-1, m * t, 2), origin, heading).reshape(-1, m, t, 2)
    true = to_frame(truth[moving], origin, heading)
    behind = (local[..., 0] < true[:, None, :, 0]).mean(1)  # (W, T)
    nearer = (np.abs(local[..., 1]) < np.abs(true[:, None, :, 1])).mean(1)
    hist = np.stack([np.histogram(behind[:, s], bins=PIT_BINS, range=(0.0, 1.0))[0] for s in range(t)])
    truth_cross = np.abs(true[..., 1]).mean(0)
    return {
        "walkers": int(moving.sum()),
        "along_pit": behind.mean(0).tolist(),
        "along_pit_hist": hist.tolist(),
        "along_bias": (local[..., 0].mean(1) - true[..., 0]).mean(0).tolist(),
        "cross_width": (np.abs(local[..., 1]).mean((0, 1)) / np.maximum(truth_cross, 1e-9)).tolist(),
        "cross_rank": nearer.mean(0).tolist(),
    }
