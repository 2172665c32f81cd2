"""Reachable sets at serving time: feasibility of forecasts and the guidance hook of the sampler.

Glue between the engines (variable-length histories, tokens, the codec's table) and ``model.reach``
(fixed-shape tensors). Histories are left-padded to a common length and their real lengths passed
on, so padding never counts as motion.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from model.codec.chunking import decode_soft, decode_soft_and_vjp, unique_objects
from model.codec.table import CodeTable
from model.config import DataConfig, ReachConfig
from model.diffusion.bits import code_log_probs, code_probs_vjp
from model.diffusion.sampler import GuidanceHook
from model.reach.field import ReachField
from model.reach.guidance import SoftFeasibilityGradient, feasibility_hard, make_guidance, select_sets

if TYPE_CHECKING:
    from model.reach.compiled_gradient import CompiledFeasibilityGradient


def pad_histories(histories: list[np.ndarray], keep: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The last ``keep`` points of each history, left-padded with its first point: (B, keep, 2), lengths (B,).

    A history object listed several times (one per sample) is padded once.
    """
    uniq, inverse = unique_objects(histories)
    out = np.empty((len(uniq), keep, 2))
    lengths = np.empty(len(uniq), np.int64)
    for i, h in enumerate(uniq):
        tail = h[-keep:]
        out[i, keep - len(tail):] = tail
        out[i, :keep - len(tail)] = tail[0]
        lengths[i] = len(tail)
    return torch.as_tensor(out[inverse], dtype=torch.float32), torch.as_tensor(lengths[inverse])


@dataclass(frozen=True)
class HistoryRows:
    """Histories as the reachability checks read them, one row per sample."""

    points: torch.Tensor  # (B, keep, 2) world points, left-padded (see pad_histories)
    lengths: torch.Tensor  # (B,) real points at the end of each row
    sets: torch.Tensor  # (B,) the v_max set each row is held to

    def select(self, rows: torch.Tensor) -> HistoryRows:
        return HistoryRows(self.points[rows], self.lengths[rows], self.sets[rows])


class ReachRuntime:
    def __init__(self, field: ReachField, cfg: ReachConfig, chunk_steps: int, history_keep: int):
        self.field, self.cfg, self.chunk_steps = field, cfg, chunk_steps
        self.history_keep = max(history_keep, chunk_steps + 1)  # a transition needs C states + 1 point
        self._compiled_gradient: CompiledFeasibilityGradient | None = None

    @classmethod
    def from_tensors(cls, cfg: ReachConfig, tensors: dict[str, torch.Tensor], data_cfg: DataConfig,
                     chunk_steps: int) -> ReachRuntime:
        field = ReachField(tensors)
        if abs(field.dt - data_cfg.dt) > 1e-6:
            raise ValueError(f"reachable sets were built for dt={field.dt}, the model uses dt={data_cfg.dt}")
        return cls(field, cfg, chunk_steps, data_cfg.history_keep)

    def describe(self) -> list[dict[str, float]]:
        return self.field.describe()

    def history_rows(self, histories: list[np.ndarray]) -> HistoryRows:
        """The padded histories, their lengths and their v_max sets; per history object, once."""
        points, lengths = pad_histories(histories, self.history_keep)
        return HistoryRows(points, lengths, select_sets(self.field, points, self.cfg.speed_margin, lengths))

    def feasibility(self, histories: list[np.ndarray] | HistoryRows, futures: np.ndarray) -> np.ndarray:
        """Hard feasibility (B,) in [0, 1] of world futures (B, H, 2) after each history."""
        rows = histories if isinstance(histories, HistoryRows) else self.history_rows(histories)
        fut = torch.as_tensor(futures, dtype=torch.float32)
        return feasibility_hard(self.field, rows.points, fut, rows.sets, self.chunk_steps,
                                rows.lengths).double().numpy()

    def compiled_gradient(self) -> CompiledFeasibilityGradient:
        """The feasibility gradient through torch.compile, made and compiled on the first call (about a minute
        on 2 cores; the Forecaster calls this at load when its inference config says ``compile_guidance``)."""
        if self._compiled_gradient is None:
            from model.reach.compiled_gradient import CompiledFeasibilityGradient  # imports torch's compiler

            compiled = CompiledFeasibilityGradient(self.field, self.cfg.softness)
            compiled.warm_up(self.history_keep, self.chunk_steps)
            self._compiled_gradient = compiled
        return self._compiled_gradient

    def guidance_hook(self, code_table: CodeTable, rows: HistoryRows, frame: tuple[np.ndarray, np.ndarray, np.ndarray],
                      *, bit_temperature: float, soft_decode: str, closed_form: bool = True,
                      compiled: bool = False) -> GuidanceHook:
        """grad_log_p(A (B_g, tau, n_bits), k) -> (B_g, tau, n_bits) for these rows (unscaled).

        rows: ``history_rows`` of the guided samples; frame: their ``start_frames`` (the caller has both
        already, for the final feasibility and the decoding). The relaxation of the bits: ``bit_temperature``
        and ``soft_decode`` ("table": E[decoded chunk] over ``code_table``; "code_vector": the codec's decoder of
        E[code vector], the paper's). With the table decoding the gradient is computed by hand
        (``closed_form``: the same derivatives as autograd, to float rounding, in a fraction of the ops), its
        BRS lookup through ``compiled_gradient`` where ``compiled``; otherwise autograd.
        """
        if soft_decode == "table":
            # E_p[decoder(code)]: one matmul with the decoded chunk table; equals the hard decoding
            # exactly once the code probabilities are one-hot.
            table = code_table.table_tensor.flatten(1)  # (n_codes, C * 2)
            if closed_form:
                grad = self.compiled_gradient() if compiled else None
                return self._table_hook(table, bit_temperature, code_table.geo, rows, frame, grad)

            def relative_chunks(probs: torch.Tensor) -> torch.Tensor:
                return (probs @ table).unflatten(-1, (self.chunk_steps, 2))
        else:
            # decoder(E_p[code vector]): the relaxation as the paper describes it.
            codec = code_table.codec
            codebook = codec.code_vectors().detach()

            def relative_chunks(probs: torch.Tensor) -> torch.Tensor:
                return codec.decode_vectors(probs @ codebook)

        def decode_bits(bits: torch.Tensor) -> torch.Tensor:
            # bits -> code probabilities -> expected chunk -> chained world points
            probs = code_log_probs(bits, bit_temperature).exp()
            return decode_soft(frame, relative_chunks(probs), code_table.geo)

        return self.hook(decode_bits, rows)

    def _table_hook(self, table: torch.Tensor, temperature: float, geo, rows: HistoryRows,
                    frame: tuple[np.ndarray, np.ndarray, np.ndarray],
                    compiled: CompiledFeasibilityGradient | None = None) -> GuidanceHook:
        """The table decoding's hook with the gradient by hand: each stage's vector-Jacobian product, last first."""
        feasibility_grad = SoftFeasibilityGradient(self.field, rows.points, rows.sets, self.chunk_steps,
                                                   self.cfg.softness, rows.lengths, compiled)

        def grad_log_p(bits: torch.Tensor, k: int) -> torch.Tensor:
            probs = code_log_probs(bits, temperature).exp()
            future, chain_vjp = decode_soft_and_vjp(frame, (probs @ table).unflatten(-1, (self.chunk_steps, 2)), geo)
            return code_probs_vjp(bits, temperature, probs, chain_vjp(feasibility_grad(future)).flatten(-2) @ table.T)

        return grad_log_p

    def hook(self, decode: Callable[[torch.Tensor], torch.Tensor], rows: HistoryRows) -> GuidanceHook:
        """grad_log_p(x, k) -> grad_x log p(feasible | decode(x)) for these rows (unscaled); any model's samples.

        decode maps the sampler's x (B_g, ...) to world future points (B_g, T, 2), differentiably.
        """
        return make_guidance(self.field, decode, rows.points, rows.sets, 1.0, self.chunk_steps, self.cfg.softness,
                             rows.lengths)
