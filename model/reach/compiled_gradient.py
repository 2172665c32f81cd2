"""Guidance's feasibility gradient through ``torch.compile``: the bundle setting ``compile_guidance``.

At one agent the eager by-hand gradient is hundreds of small ops per guided step, and the BRS lookup with
its derivatives (``feasibility_points_gradient``) is most of the step's time.
That part has no Python loop over tokens or rows, so inductor fuses it into one graph, with dynamic shapes,
that serves every token count and batch size: it is compiled once per runtime, when the Forecaster loads
(before ``/readyz``), never on a request. The chunk chain and the bits <-> codes relaxation around it loop
over tokens and stay eager.

The fused kernels reorder the arithmetic, so values agree to float rounding. The gradient of a state that
lies on its target's heading line (``ly`` = 0 up to rounding, every k = 1 state of a straight walk) sits on
the mirrored grid's kink, where either side is a valid subgradient and rounding picks one; the sampled
tokens agree with eager's all but rarely (tests/model/test_compiled_gradient.py).
"""

from __future__ import annotations

import torch

from model.reach.field import ReachField
from model.reach.guidance import SoftFeasibilityGradient, feasibility_points_gradient


class CompiledFeasibilityGradient:
    """``feasibility_points_gradient(field, softness, ...)`` compiled; call it as that function after those two."""

    def __init__(self, field: ReachField, softness: float):
        self.field, self.softness = field, softness

        def points_gradient(points, state_idx, target_idx, rows, weight):
            return feasibility_points_gradient(field, softness, points, state_idx, target_idx, rows, weight)

        self._compiled = torch.compile(points_gradient, dynamic=True)

    def __call__(self, points: torch.Tensor, state_idx: torch.Tensor, target_idx: torch.Tensor,
                 rows: tuple[torch.Tensor, ...], weight: torch.Tensor) -> torch.Tensor:
        # The graph is kept for contiguous inputs: an expanded index (one token: stride 0) would recompile.
        state_idx, target_idx = state_idx.contiguous(), target_idx.contiguous()
        rows = tuple(r.contiguous() for r in rows)
        # Graphs are kept per grad mode too: the sampler calls guidance under enable_grad (for autograd's hooks);
        # this gradient needs none, so it always runs without.
        with torch.no_grad():
            if points.shape[0] == 1:
                # The compiler gives size 1 a graph of its own; two copies of the row share the general one.
                return self._compiled(torch.cat([points, points]), state_idx, target_idx,
                                      tuple(torch.cat([r, r]) for r in rows), torch.cat([weight, weight]))[:1]
            return self._compiled(points.contiguous(), state_idx, target_idx, rows, weight.contiguous())

    def warm_up(self, history_keep: int, chunk_steps: int) -> None:
        """Compile the graph now, under inference mode as the Forecaster's requests run: a batch of synthetic
        walkers whose sizes match no constant of the graph (a coincidence would be specialised), then one of
        other sizes, which must reuse it."""
        with torch.inference_mode():
            for rows, tau in ((5, 3), (7, 2)):
                line = torch.linspace(-1.0, 0.0, history_keep)[:, None] * torch.tensor([1.2, 0.3])
                history = line.expand(rows, history_keep, 2).contiguous()
                ahead = torch.linspace(0.1, 2.0, tau * chunk_steps)[:, None] * torch.tensor([1.2, 0.1])
                future = history[:, -1:] + ahead
                SoftFeasibilityGradient(self.field, history, torch.zeros(rows, dtype=torch.long), chunk_steps,
                                        self.softness, torch.full((rows,), history_keep), self)(future)
