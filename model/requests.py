"""What a forecaster is asked and what it answers: ``SceneRequest``, ``SceneForecast``, ``EncodeItem``,
``EncodeResult``, and the checks every request passes before any engine sees it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class SceneRequest:
    histories: list[np.ndarray]  # per agent (T_i, 2) world frame, spaced dt, T_i >= min_history
    num_samples: int
    num_tokens: int
    guidance_scale: float
    seed: int
    contexts: list[np.ndarray] | None = None  # per agent (T_i, context_dim), context_source "caller" only
    draw: int = 0  # samples drawn per agent, of which num_samples representatives are kept; 0: num_samples
    engine: str | None = None  # what draws the samples (ModelInfo.engines); None: ModelInfo.resolve_engine's choice

    @property
    def drawn(self) -> int:
        """Samples actually drawn per agent (M >= num_samples)."""
        return max(self.draw, self.num_samples)

    def generator(self) -> torch.Generator:
        """A fresh generator for this request's noise, seeded by its seed (torch takes seeds below 2**63)."""
        return torch.Generator().manual_seed(int(self.seed) % (2 ** 63))


@dataclass(frozen=True)
class SceneForecast:
    trajectories: np.ndarray  # (A, S, num_tokens * chunk_steps, 2) world frame, future only
    tokens: np.ndarray  # (A, S, num_tokens) int64; -1 for an engine that draws no tokens
    feasibility: np.ndarray | None  # (A, S) in [0, 1]; None when the model has no reachable sets
    weights: np.ndarray  # (A, S) share of the drawn samples each stands for; rows sum to 1, decreasing


@dataclass(frozen=True)
class EncodeItem:
    history: np.ndarray  # (T, 2)
    future: np.ndarray  # (k * chunk_steps, 2)
    context: np.ndarray | None = None
    neighbors: list[tuple[np.ndarray, np.ndarray]] | None = None


@dataclass(frozen=True)
class EncodeResult:
    tokens: np.ndarray  # (k,) int64
    reconstruction: np.ndarray  # (k * chunk_steps, 2)
    ade: float
    fde: float


def with_default_draw(req: SceneRequest, default_draw: int) -> SceneRequest:
    """The request with the bundle's ``default_draw`` when it names no draw of its own."""
    return req if req.draw or not default_draw else dataclasses.replace(req, draw=default_draw)


def check_request(req: SceneRequest, max_tokens: int, min_history: int) -> None:
    """ValueError for a request no engine can answer: its sizes, its histories. The engine's own rules
    (guidance) are ``ModelInfo.resolve_engine``'s."""
    if not 1 <= req.num_tokens <= max_tokens:
        raise ValueError(f"num_tokens must be in [1, {max_tokens}]")
    if req.num_samples < 1 or req.guidance_scale < 0 or not req.histories:
        raise ValueError("num_samples must be >= 1, guidance_scale >= 0, and there must be agents")
    if req.draw and req.draw < req.num_samples:
        raise ValueError(f"draw must be 0 or >= num_samples={req.num_samples}, got {req.draw}")
    for h in req.histories:
        if h.ndim != 2 or h.shape[1] != 2 or len(h) < min_history or not np.isfinite(h).all():
            raise ValueError(f"each history must be (T >= {min_history}, 2) finite points")
