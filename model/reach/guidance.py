"""The reachability check p_gamma(r | A) of the paper (Sec. IV-C) and its gradient for guidance.

1. Transitions. The forecast p_1..p_T (T = tau * C, C = chunk_steps) follows the history, whose last
   point is p_0. For token tau' = 1..tau the target is the state at p_t*, t* = (tau'-1)*C + 1 (the
   first point of chunk tau'); the C states before it, p_{t*-k} for k = 1..C, must each lie in the BRS
   with k*dt to go. States come from backward differences, so a history point needs a predecessor.
   A transition passes when all its checked states pass.
2. Deviation from the paper. Its p_gamma = 1/(tau-1) sum over chunk -> next-chunk transitions. Here
   tau' = 1 also checks history -> first chunk, so the mean runs over tau transitions and a single
   token has a defined feasibility.
3. Several v_max sets. Each agent is held to the smallest set whose v_max is not below its fastest
   history step plus ``speed_margin``; the largest set otherwise (``select_sets``). A walker who has
   shown 0.8 m/s is judged by a tighter set than one who has shown 2 m/s.
4. Soft version. The hard indicator 1[V <= 0] becomes sigmoid(-V / eps); log p is the mean over
   transitions of the sum over their states of log sigmoid(-V / eps), which keeps a useful gradient
   even when every transition fails (a log of the mean would only push the least bad one).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from model.reach.dynamics import states_from_positions, states_vjp
from model.reach.field import LookupRows, ReachField


def select_sets(field: ReachField, history: torch.Tensor, speed_margin: float,
                history_lengths: torch.Tensor | None = None) -> torch.Tensor:
    """The v_max set of each agent: history (B, H, 2) world points -> (B,) long.

    history_lengths (B,) optional: the number of valid points at the end of each row.
    """
    d = history[:, 1:] - history[:, :-1]
    speed = torch.linalg.vector_norm(d, dim=-1) / field.dt  # (B, H-1)
    if history_lengths is not None:
        h = history.shape[1]
        first_valid = (h - history_lengths.to(history.device)).unsqueeze(1)  # index of the first valid point
        steps = torch.arange(1, h, device=history.device).unsqueeze(0)
        speed = torch.where(steps > first_valid, speed, torch.zeros_like(speed))
    need = speed.amax(dim=1) + speed_margin if speed.shape[1] else speed.new_full(d.shape[:1], speed_margin)
    below = (field.v_max.unsqueeze(0) < need.unsqueeze(1)).sum(dim=1)
    return below.clamp(max=field.n_sets - 1).long()


def transition_values(field: ReachField, history: torch.Tensor, future: torch.Tensor,
                      set_index: torch.Tensor, chunk_steps: int,
                      history_lengths: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """BRS values of the checked states: history (B, H, 2), future (B, T, 2) world points.

    Returns values (B, tau, C) with tau = T // C (index [b, tau'-1, k-1] is the state k steps before
    token tau''s target) and valid (B, tau, C) bool (False for history states without a velocity).
    """
    b = history.shape[0]
    t = _Transitions.of(history, future.shape[1] // chunk_steps, chunk_steps, history_lengths)
    states = states_from_positions(t.points(history, future), field.dt)  # state j belongs to point j+1
    s, tgt = states[:, t.state_idx], states[:, t.target_idx]  # (B, tau*C, 4); invalid rows are masked later
    v = field.value(s.reshape(-1, 4), tgt.reshape(-1, 4), t.rows(set_index), t.steps_to_go.expand(b, -1).reshape(-1))
    return v.view(b, t.tau, chunk_steps), t.valid


@dataclass(frozen=True)
class _Transitions:
    """Which states the check reads: per token tau' and k = 1..C, the state k steps before its target."""

    tau: int
    state_idx: torch.Tensor  # (tau*C,) long into the states of [history, future]; clamped to >= 0
    target_idx: torch.Tensor  # (tau*C,) long
    steps_to_go: torch.Tensor  # (1, tau*C) long: k
    valid: torch.Tensor  # (B, tau, C) bool: False for history states without a velocity

    @staticmethod
    def of(history: torch.Tensor, tau: int, chunk_steps: int, history_lengths: torch.Tensor | None) -> _Transitions:
        b, h = history.shape[:2]
        dev = history.device
        tok = torch.arange(tau, device=dev).view(tau, 1)
        k = torch.arange(1, chunk_steps + 1, device=dev).view(1, chunk_steps)
        target_idx = (h - 2 + tok * chunk_steps + 1).expand(tau, chunk_steps)  # state of p_i is h-2+i
        state_idx = target_idx - k
        valid = (state_idx >= 0).unsqueeze(0).expand(b, tau, chunk_steps)
        if history_lengths is not None:  # point index of a state is state_idx+1; its predecessor must be valid
            first_valid = (h - history_lengths.to(dev)).view(b, 1, 1)
            valid = valid & (state_idx.unsqueeze(0) >= first_valid)
        return _Transitions(tau, state_idx.clamp_min(0).reshape(-1), target_idx.reshape(-1),
                            k.expand(tau, chunk_steps).reshape(1, -1), valid)

    def points(self, history: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
        """[history, the whole chunks of future] (B, H + tau*C, 2)."""
        return torch.cat([history, future[:, : self.state_idx.shape[0]]], dim=1)

    def rows(self, set_index: torch.Tensor) -> torch.Tensor:
        """A per-agent value (B,) repeated for each checked state: (B * tau * C,)."""
        return set_index.view(-1, 1).expand(-1, self.state_idx.shape[0]).reshape(-1)


def feasibility_hard(field: ReachField, history: torch.Tensor, future: torch.Tensor,
                     set_index: torch.Tensor, chunk_steps: int,
                     history_lengths: torch.Tensor | None = None) -> torch.Tensor:
    """Share of passing transitions, (B,) in [0, 1]; history (B, H, 2), future (B, tau*C, 2).

    Includes the history -> first chunk transition (see the module docstring, item 2). Points after
    the last whole chunk are not checked; with no whole chunk the result is 1. On the CPU the values come
    from the compiled kernel (``model.reach.feasibility_kernel``: ``transition_values``' to rounding, in a
    fraction of the time); elsewhere from ``transition_values``.
    """
    if future.shape[1] < chunk_steps:  # no whole token: nothing to check
        return history.new_ones(history.shape[0])
    with torch.no_grad():
        if history.device.type != "cpu":
            v, valid = transition_values(field, history, future, set_index, chunk_steps, history_lengths)
            return ((v <= 0) | ~valid).all(dim=2).float().mean(dim=1)
        tau = future.shape[1] // chunk_steps
        lengths = (torch.full((history.shape[0],), history.shape[1]) if history_lengths is None
                   else history_lengths)
        grids = (field.values.reshape(-1).numpy(), np.array(field.values.shape[3:], np.int64), field.v_max.numpy(),
                 field.speed_tol.numpy(), field.radius.numpy(), field.extent.numpy(), field.n_v0, field.slices,
                 field.dt)
        v, valid = _kernel().transition_values(history.float().numpy(), future.float().numpy(),
                                               lengths.long().numpy(), set_index.long().numpy(), tau, chunk_steps,
                                               *grids)
        passed = ((v <= 0) | ~valid).all(axis=2).sum(axis=1)
        # float32 as torch's mean of the passes: the shares served are the same numbers.
        return torch.from_numpy(passed.astype(np.float32) / np.float32(tau))


@functools.cache
def _kernel():
    """``model.reach.feasibility_kernel``: numba is imported, and the kernel compiled or read from its cache, on
    first use."""
    from model.reach import feasibility_kernel

    return feasibility_kernel


def soft_log_feasibility(field: ReachField, history: torch.Tensor, future: torch.Tensor,
                         set_index: torch.Tensor, chunk_steps: int, softness: float,
                         history_lengths: torch.Tensor | None = None) -> torch.Tensor:
    """Differentiable log p_gamma(r | A): (B,), mean over transitions of sum of log sigmoid(-V/eps).

    history (B, H, 2), future (B, tau*C, 2) world points; softness eps in the unit of V (m).
    """
    if future.shape[1] < chunk_steps:
        return future.sum(dim=(1, 2)) * 0.0  # log 1, still attached to the graph
    v, valid = transition_values(field, history, future, set_index, chunk_steps, history_lengths)
    logs = F.logsigmoid(-v / softness) * valid.to(v.dtype)
    return logs.sum(dim=2).mean(dim=1)


def feasibility_points_gradient(field: ReachField, softness: float, points: torch.Tensor, state_idx: torch.Tensor,
                                target_idx: torch.Tensor, rows: tuple[torch.Tensor, ...],
                                weight: torch.Tensor) -> torch.Tensor:
    """d sum_b log p_b / d points for the points [history, future] (B, P, 2) -> (B, P, 2).

    state_idx, target_idx (S,) long: the checked states and their targets (``_Transitions``, S = tau * C);
    rows: a ``LookupRows`` as the tuple of its fields (B * S,); weight (B, S, 1): d log p / d sigmoid term,
    0 for invalid states. No Python loop over tokens or rows, so one compiled graph serves every token count
    and batch size (``model.reach.compiled_gradient``).
    """
    b = points.shape[0]
    states = states_from_positions(points, field.dt)
    v, d_s, d_t = field.value_and_grad(states[:, state_idx].reshape(-1, 4), states[:, target_idx].reshape(-1, 4),
                                       LookupRows(*rows))
    g_v = torch.sigmoid(v / softness).view(b, -1, 1) * weight
    g_states = torch.zeros_like(states)
    g_states.index_add_(1, state_idx, g_v * d_s.view(b, -1, 4))
    g_states.index_add_(1, target_idx, g_v * d_t.view(b, -1, 4))
    return states_vjp(points, field.dt, g_states)


PointsGradient = Callable[..., torch.Tensor]  # feasibility_points_gradient's signature after (field, softness)


class SoftFeasibilityGradient:
    """``grad(future) = d sum_b soft_log_feasibility(...)_b / d future``, (B, T, 2), by hand instead of autograd.

    Built once per request from what ``soft_log_feasibility`` takes besides the future (history (B, H, 2),
    set_index (B,), ...); what depends only on those (which states are checked, the sets' and slices'
    constants) is made on the first call for each number of tokens and kept. The BRS lookup's and the
    states' derivatives are local (``ReachField.value_and_grad``, ``states_vjp``), so no graph is needed:
    a fraction of autograd's ops at guidance sizes, where the op count is the cost. Points after the last
    whole chunk get 0. points_gradient: ``feasibility_points_gradient`` bound to this field and softness, e.g.
    compiled (``CompiledFeasibilityGradient``); None: that function, eager.
    """

    def __init__(self, field: ReachField, history: torch.Tensor, set_index: torch.Tensor, chunk_steps: int,
                 softness: float, history_lengths: torch.Tensor | None = None,
                 points_gradient: PointsGradient | None = None):
        self.field, self.history, self.set_index = field, history, set_index
        self.chunk_steps, self.softness, self.history_lengths = chunk_steps, softness, history_lengths
        self.points_gradient = points_gradient or functools.partial(feasibility_points_gradient, field, softness)
        self._by_tau: dict[int, tuple[_Transitions, tuple[torch.Tensor, ...], torch.Tensor]] = {}

    def _prepared(self, tau: int) -> tuple[_Transitions, tuple[torch.Tensor, ...], torch.Tensor]:
        if tau not in self._by_tau:
            b = self.history.shape[0]
            t = _Transitions.of(self.history, tau, self.chunk_steps, self.history_lengths)
            rows = self.field.lookup_rows(t.rows(self.set_index), t.steps_to_go.expand(b, -1).reshape(-1))
            # d/dv of mean_tau sum_C log sigmoid(-v / eps) is -sigmoid(v / eps) / (eps tau); 0 for invalid states
            weight = t.valid.reshape(b, -1, 1).to(self.history.dtype) * (-1.0 / (self.softness * tau))
            self._by_tau[tau] = (t, tuple(getattr(rows, f.name) for f in dataclasses.fields(rows)), weight)
        return self._by_tau[tau]

    def __call__(self, future: torch.Tensor) -> torch.Tensor:
        b, tau = future.shape[0], future.shape[1] // self.chunk_steps
        if tau == 0:
            return torch.zeros_like(future)
        t, rows, weight = self._prepared(tau)
        g_points = self.points_gradient(t.points(self.history, future), t.state_idx, t.target_idx, rows,
                                        weight)[:, self.history.shape[1]:]
        if g_points.shape[1] == future.shape[1]:
            return g_points
        return torch.cat([g_points, future.new_zeros(b, future.shape[1] - g_points.shape[1], 2)], 1)


def make_guidance(field: ReachField, decode_soft: Callable[[torch.Tensor], torch.Tensor],
                  history_points: torch.Tensor, set_index: torch.Tensor, scale: float,
                  chunk_steps: int = 4, softness: float = 0.1,
                  history_lengths: torch.Tensor | None = None
                  ) -> Callable[[torch.Tensor, int], torch.Tensor]:
    """A guidance hook ``grad_log_p(A_k (B, tau, n_bits), k) -> scale * grad_A sum_b log p_b``.

    decode_soft maps analog bits (B, tau, n_bits) to the future points (B, tau*chunk_steps, 2),
    p_1..p_T in the world frame of history_points (B, H, 2), differentiably. The hook returns
    ``scale * g`` and NOT Sigma_k: the sampler applies mu~ = mu + Sigma_k * hook(A, k) (Algorithm 1,
    line 6). It works under ``torch.no_grad`` and ``torch.inference_mode`` and leaves no graph behind.
    """
    history = history_points.detach()
    sets = set_index.detach().long()
    lengths = None if history_lengths is None else history_lengths.detach()

    def grad_log_p(a_k: torch.Tensor, k: int) -> torch.Tensor:
        with torch.inference_mode(False), torch.enable_grad():
            a = a_k.detach().clone().requires_grad_(True)
            future = decode_soft(a)
            logp = soft_log_feasibility(field, history.clone(), future, sets.clone(), chunk_steps,
                                        softness, None if lengths is None else lengths.clone())
            (g,) = torch.autograd.grad(logp.sum(), a)
        return (scale * g).detach()

    return grad_log_p
