"""World <-> agent <-> chunk frames: translate, then rotate so that x points along the heading.

A frame is an origin ``(..., 2)`` and a heading angle ``(...,)``. The heading of a walker comes from its
last *backward* displacement. A stationary walker has no heading of its own: below the stationary
step length we keep the heading of the last step that moved, and 0 (the world x-axis) when no step
ever moved. This is deliberate, so a standing person gets a stable frame instead of a noisy one.
"""

from __future__ import annotations

import numpy as np


def rotation(angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 2, 2)`` for angles ``(...,)``."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_frame(points: np.ndarray, origin: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """World points ``(..., T, 2)`` into the frame (origin ``(..., 2)``, angle ``(...,)``)."""
    rel = points - origin[..., None, :]
    # R^T applied to each point, written out: the (..., 2, 2) matrices and einsum cost more than the products.
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    x, y = rel[..., 0], rel[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], -1)


def from_frame(points: np.ndarray, origin: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Frame points ``(..., T, 2)`` back into the world; the inverse of ``to_frame``."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x + -s * y, s * x + c * y], -1) + origin[..., None, :]


def headings(points: np.ndarray, min_step: float) -> np.ndarray:
    """Heading at every point ``(..., T)`` of ``points (..., T, 2)`` from backward displacements only.

    The first point has no backward displacement and takes 0; any step shorter than ``min_step``
    keeps the previous heading.
    """
    disp = np.diff(points, axis=-2)
    raw = np.arctan2(disp[..., 1], disp[..., 0])
    moving = np.hypot(disp[..., 0], disp[..., 1]) >= min_step
    out = np.zeros(points.shape[:-1])
    current = np.zeros(points.shape[:-2])
    for t in range(disp.shape[-2]):
        current = np.where(moving[..., t], raw[..., t], current)
        out[..., t + 1] = current
    return out


def agent_frame(history: np.ndarray, min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """The agent frame of histories ``(..., T, 2)``: origin at the last point, x along its heading."""
    return history[..., -1, :].copy(), headings(history, min_step)[..., -1]


def last_step_length(points: np.ndarray) -> np.ndarray:
    """Length ``(...,)`` of the last displacement of ``points (..., T, 2)`` (0 when T < 2)."""
    if points.shape[-2] < 2:
        return np.zeros(points.shape[:-2])
    d = points[..., -1, :] - points[..., -2, :]
    return np.hypot(d[..., 0], d[..., 1])


def wrap_angle(angle):
    """Angles into [-pi, pi); any shape, numpy arrays, floats or torch tensors (``%`` is a floor modulo)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi
