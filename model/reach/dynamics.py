"""Extended Dubins car, the human model of the paper's eq. (1).

    x' = v cos(theta),  y' = v sin(theta),  v' = u1,  theta' = u2
    |u1| <= a_max,  |u2| <= omega_max,  0 <= v <= v_max

State vectors are ``(x, y, v, theta)``; controls are ``(u1, u2)``. The numpy functions serve the
offline solver and the tests; ``states_from_positions`` is torch because guidance differentiates it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.frames import wrap_angle

# Displacements shorter than this (meters) count as "no motion": heading 0, zero heading gradient.
_STILL_EPS = 1e-6


@dataclass(frozen=True)
class DubinsLimits:
    v_max: float  # m/s, top speed; the speed is saturated to [0, v_max]
    a_max: float  # m/s^2, bound on |u1|
    omega_max: float  # rad/s, bound on |u2|


def extreme_controls(limits: DubinsLimits) -> np.ndarray:
    """The 9 bang-bang controls {-a, 0, +a} x {-w, 0, +w}, shape (9, 2)."""
    a = np.array([-limits.a_max, 0.0, limits.a_max])
    w = np.array([-limits.omega_max, 0.0, limits.omega_max])
    return np.stack(np.meshgrid(a, w, indexing="ij"), axis=-1).reshape(9, 2)


def step(states: np.ndarray, controls: np.ndarray, dt: float, limits: DubinsLimits,
         substeps: int = 4) -> np.ndarray:
    """Advance states by ``dt`` (negative: backward in time) under constant controls.

    states (..., 4), controls (..., 2) broadcastable -> (..., 4). Controls are clipped to the limits
    and the speed saturates in [0, v_max]. Position uses the midpoint rule: v and theta are linear in
    time under a constant control, so the same rule run backward inverts the forward step exactly
    (as long as the speed does not saturate).
    """
    s = np.array(states, dtype=np.float64, copy=True)
    u1 = np.clip(controls[..., 0], -limits.a_max, limits.a_max)
    u2 = np.clip(controls[..., 1], -limits.omega_max, limits.omega_max)
    x, y, v, th = (np.broadcast_to(s[..., i], np.broadcast_shapes(s.shape[:-1], u1.shape)).copy()
                   for i in range(4))
    h = dt / substeps
    for _ in range(substeps):
        v_mid = np.clip(v + 0.5 * h * u1, 0.0, limits.v_max)
        th_mid = th + 0.5 * h * u2
        x = x + h * v_mid * np.cos(th_mid)
        y = y + h * v_mid * np.sin(th_mid)
        v = np.clip(v + h * u1, 0.0, limits.v_max)
        th = th + h * u2
    return np.stack([x, y, v, wrap_angle(th)], axis=-1)


def rollout(state0: np.ndarray, controls: np.ndarray, dt: float, limits: DubinsLimits,
            substeps: int = 4) -> np.ndarray:
    """States along a control sequence: state0 (..., 4), controls (..., T, 2) -> (..., T+1, 4).

    ``dt < 0`` rolls backward in time (controls[..., t] acts over the t-th step back).
    """
    out = [np.asarray(state0, dtype=np.float64)]
    for t in range(controls.shape[-2]):
        out.append(step(out[-1], controls[..., t, :], dt, limits, substeps))
    return np.stack(out, axis=-2)


def _safe_norm(d: torch.Tensor) -> torch.Tensor:
    # The epsilon keeps d|d|/dd finite (zero) where d = 0.
    return torch.sqrt((d * d).sum(-1) + _STILL_EPS**2)


def _safe_atan2(dy: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    # Double-where: a still point gets heading 0 and a zero gradient instead of 0/0 = NaN.
    still = dx * dx + dy * dy < _STILL_EPS**2
    dx_s = torch.where(still, torch.ones_like(dx), dx)
    dy_s = torch.where(still, torch.zeros_like(dy), dy)
    return torch.atan2(dy_s, dx_s)


def states_from_positions(points: torch.Tensor, dt: float) -> torch.Tensor:
    """Dubins states from positions by backward differences (no look-ahead), differentiably.

    points (..., T, 2) -> (..., T-1, 4): for each point after the first, (x, y, v, theta) with
    v = |p_t - p_{t-1}| / dt and theta = atan2 of that displacement. Gradients are finite everywhere,
    also for stationary points.
    """
    d = points[..., 1:, :] - points[..., :-1, :]
    v = _safe_norm(d) / dt
    theta = _safe_atan2(d[..., 1], d[..., 0])
    p = points[..., 1:, :]
    return torch.stack([p[..., 0], p[..., 1], v, theta], dim=-1)


def states_vjp(points: torch.Tensor, dt: float, grad_states: torch.Tensor) -> torch.Tensor:
    """The gradient of ``(grad_states * states_from_positions(points, dt)).sum()`` w.r.t. points, by hand.

    points (..., T, 2), grad_states (..., T-1, 4) -> (..., T, 2); autograd's derivatives (0 for the
    heading of a still point), without building a graph (guidance calls it on every guided step).
    """
    d = points[..., 1:, :] - points[..., :-1, :]
    dx, dy = d[..., 0], d[..., 1]
    r2 = dx * dx + dy * dy
    still = r2 < _STILL_EPS**2
    inv_r2 = torch.where(still, torch.zeros_like(r2), 1.0 / torch.where(still, torch.ones_like(r2), r2))
    g_speed = grad_states[..., 2] / (_safe_norm(d) * dt)  # d|d|/dd = d / |d|
    g_heading = grad_states[..., 3] * inv_r2  # d atan2(dy, dx) = (-dy, dx) / |d|^2
    g_d = torch.stack([g_speed * dx - g_heading * dy, g_speed * dy + g_heading * dx], -1)
    after = torch.nn.functional.pad(grad_states[..., :2] + g_d, [0, 0, 1, 0])  # state t is point t+1's
    return after - torch.nn.functional.pad(g_d, [0, 0, 0, 1])  # and minus its predecessor's
