"""The Engine protocol: it draws M samples per agent for a group of requests, as tokens or as futures.

An engine answers in one of two ways (``Draws``): codec tokens for every drawn row (the token policy, the
autoregressive baseline), or continuous world-frame futures (the set generator, Diffusion-BC). The
Forecaster turns either into the answer: representatives, encoding into tokens where there is a codec,
decoding, feasibility. Each request's noise comes from its own seeded generator, so its draws never
depend on the other requests of the group.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
import torch

from model.codec.chunking import ChunkGeometry, start_frames
from model.requests import SceneRequest


@dataclass
class DrawBatch:
    """A group of requests with one ``num_tokens``, sent to one engine, and what is computed once for it.

    ``featurize`` maps a request to its agents' history features (A, obs_steps, F); engines that draw in a
    mirrored world call it with the mirrored histories. The per-row values (``rows``: one history per drawn
    sample, agent-major) are made on first use and shared by the engine and the Forecaster.
    """

    requests: list[SceneRequest]
    num_tokens: int
    featurize: Callable[[SceneRequest], torch.Tensor]
    geo: ChunkGeometry
    reach: object | None  # model.reach.runtime.ReachRuntime, or None without reachable sets

    @cached_property
    def features(self) -> list[torch.Tensor]:
        """Each request's history features (A_i, obs_steps, F)."""
        return [self.featurize(r) for r in self.requests]

    @cached_property
    def rows(self) -> list[np.ndarray]:
        """One history per drawn sample, agent-major, request after request: sum_i A_i * M_i of (T, 2)."""
        return [h for r in self.requests for h in r.histories for _ in range(r.drawn)]

    @cached_property
    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``start_frames`` of ``rows``: where each row's first chunk starts and how it is turned."""
        return start_frames(self.rows, self.geo)

    @cached_property
    def reach_rows(self):
        """``ReachRuntime.history_rows`` of ``rows``, or None without reachable sets."""
        return None if self.reach is None else self.reach.history_rows(self.rows)


@dataclass(frozen=True)
class Draws:
    """What an engine drew for a ``DrawBatch``: exactly one of the two is set."""

    tokens: np.ndarray | None = None  # (sum_i A_i * M_i, num_tokens) int64, rows as DrawBatch.rows
    futures: list[np.ndarray] | None = None  # per request (A_i, M_i, num_tokens * chunk_steps, 2), world frame


class Engine(Protocol):
    """Draws samples. ``name`` is what a request's ``engine`` says; ``can_guide``: it takes guidance_scale > 0
    (with reachable sets); ``max_tokens``: the longest forecast it draws; ``autograd``: it must draw outside
    inference mode (its guidance differentiates through tensors it makes); ``describe()``: the ``ModelInfo``
    fields it knows (denoiser, diffusion_steps, precision)."""

    name: str
    can_guide: bool
    max_tokens: int
    autograd: bool

    def draw(self, batch: DrawBatch) -> Draws:
        """The M = request.drawn samples of every agent of every request in ``batch``."""
        ...

    def describe(self) -> dict[str, object]:
        ...
