"""The Forecaster: the one object the service and the scripts call, over a checkpoint of any kind.

It holds the engines that draw samples (``model.engines``), the codec's decoded table and the reachable sets
in memory, and runs one pipeline: check -> features -> engine -> representatives -> encode/decode ->
feasibility. Requests passed together are batched per engine; each request draws its noise from its own
seeded generator, so its result does not depend on the others. Where the model has a codec, trajectories are
always ``decode(history, tokens)`` of the returned tokens.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from model.codec.chunking import start_frames
from model.engines.base import DrawBatch, Draws, Engine
from model.engines.policy import DEFAULT_OPTIONS, PolicyOptions
from model.engines.registry import Loaded, build_parts, load_checkpoint
from model.info import ModelInfo, bundle_info
from model.representatives import choose, method_named, select
from model.requests import (
    EncodeItem,
    EncodeResult,
    SceneForecast,
    SceneRequest,
    check_request,
    with_default_draw,
)
from model.scene import scene_features

__all__ = ["DEFAULT_CHECKPOINT", "EncodeItem", "EncodeResult", "Forecaster", "SceneForecast", "SceneRequest",
           "load_forecaster"]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "default"


def scene_forecast(traj: np.ndarray, tokens: np.ndarray, feas: np.ndarray | None, req: SceneRequest,
                   representatives: str, weights: np.ndarray | None = None) -> SceneForecast:
    """The forecast of one request from its agent-major rows: (R, H, 2), (R, tau), (R,) or None.

    With M > num_samples drawn rows per agent the representatives are chosen here (model.representatives);
    ``weights`` (A, num_samples): the rows are representatives already chosen, with these weights.
    """
    drawn = req.drawn if weights is None else req.num_samples
    shape = (len(req.histories), drawn)
    traj, tokens = traj.reshape(*shape, *traj.shape[1:]), tokens.reshape(*shape, -1)
    feas = None if feas is None else feas.reshape(shape)
    if weights is not None:
        return SceneForecast(traj, tokens, feas, weights)
    if req.drawn == req.num_samples:
        return SceneForecast(traj, tokens, feas, np.full(shape, 1.0 / req.num_samples))
    return SceneForecast(*select(traj, tokens, feas, req.num_samples, representatives))


def kept_draws(draws: np.ndarray, histories: list[np.ndarray], num_samples: int, feasibility,
               representatives: str) -> tuple[np.ndarray, np.ndarray]:
    """The draws ``(A, K, H, 2)`` a request returns of its ``(A, M, H, 2)`` world draws, and their weights (A, K).

    Continuous draws have their representatives chosen before they are encoded, so that only the K kept pay
    for the closed-loop search. ``feasibility(histories, futures (B, H, 2))`` -> (B,) or None scores the draws
    for the "-feasible" methods. With M == K every draw is kept, with weight 1/K.
    """
    a, m = draws.shape[:2]
    if m == num_samples:
        return draws, np.full((a, m), 1.0 / m)
    feas = feasibility([h for h in histories for _ in range(m)], draws.reshape(a * m, *draws.shape[2:]))
    idx, weights = choose(draws, None if feas is None else feas.reshape(a, m), num_samples, representatives)
    return draws[np.arange(a)[:, None], idx], weights


class Forecaster:
    """Forecasts, encodes and decodes with one loaded checkpoint (``load``); immutable once built."""

    def __init__(self, loaded: Loaded, inference=None, options: PolicyOptions = DEFAULT_OPTIONS):
        self.loaded, self.options = loaded, options
        self.inference = loaded.inference if inference is None else inference  # model.config.InferenceConfig
        parts = build_parts(loaded, self.inference, options)
        self.engines: dict[str, Engine] = parts.engines
        self.code_table, self.reach, self.geo = parts.code_table, parts.reach, parts.geo
        self.data_cfg = loaded.data_cfg
        self.checkpoint_sha256 = loaded.identity  # the bundle's identity: its manifest and every file
        self.representatives = method_named(self.inference.selection)
        self.info = self._info()

    @classmethod
    def load(cls, path: str | Path | None = None, options: PolicyOptions = DEFAULT_OPTIONS,
             **inference_changes) -> Forecaster:
        """Load a checkpoint of any kind (default: the shipped one); raises CheckpointError when it is bad.

        ``inference_changes`` override fields of the bundle's inference config (checked as the config checks
        them); ``options`` choose how the policy engine is built. Both serve benchmarks and tests.
        """
        loaded = load_checkpoint(DEFAULT_CHECKPOINT if path is None else path)
        inference = dataclasses.replace(loaded.inference, **inference_changes) if inference_changes else None
        return cls(loaded, inference, options)

    def with_inference(self, **changes) -> Forecaster:
        """The same weights served with these inference settings (a new Forecaster; this one is unchanged)."""
        return Forecaster(self.loaded, dataclasses.replace(self.inference, **changes), self.options)

    def with_options(self, options: PolicyOptions) -> Forecaster:
        """The same weights and settings with the policy engine built with ``options``."""
        return Forecaster(self.loaded, self.inference, options)

    def _info(self) -> ModelInfo:
        own = next(iter(self.engines.values()))  # the kind's own engine
        described = {k: v for e in reversed(self.engines.values()) for k, v in e.describe().items()}
        return bundle_info(
            self.loaded.manifest, self.data_cfg, self.inference, kind=self.loaded.kind,
            checkpoint_sha256=self.checkpoint_sha256, chunk_steps=self.geo.chunk_steps, max_tokens=own.max_tokens,
            reach=self.reach, codebook_size=0 if self.code_table is None else self.code_table.codebook_size,
            engines=tuple(self.engines), guidable_engines=tuple(n for n, e in self.engines.items() if e.can_guide),
            **described)

    # -- what callers read --------------------------------------------------------------------------
    @property
    def context_source(self) -> str:
        return self.inference.context_source

    @property
    def precision(self) -> str:
        """The arithmetic the network runs at here (``ModelInfo.precision``)."""
        return self.info.precision

    @property
    def codec(self):
        return None if self.code_table is None else self.code_table.codec

    @property
    def table(self) -> np.ndarray | None:
        """The decoded code table (codebook_size, chunk_steps, 2), or None for a model without a codec."""
        return None if self.code_table is None else self.code_table.table

    @property
    def policy(self):
        """Our bundle's token policy (``ActionPolicy``), or None for a baseline's checkpoint."""
        engine = self.engines.get("policy")
        return None if engine is None else engine.policy

    @property
    def set_generators(self) -> tuple:
        """The set generators of the "set" engine (the members of its ensemble); () without one."""
        engine = self.engines.get("set")
        return () if engine is None else engine.members

    # -- forecasting --------------------------------------------------------------------------------
    def features(self, req: SceneRequest) -> torch.Tensor:
        """History features (A, obs_steps, F) of a request's agents, the context as the inference config says."""
        feats = scene_features(req.histories, req.contexts, self.context_source, self.data_cfg, self.geo.min_step)
        return torch.as_tensor(feats, dtype=torch.float32)

    def engine_of(self, req: SceneRequest) -> str:
        """The engine that answers ``req``; ValueError for a request this model cannot answer."""
        check_request(req, self.info.max_tokens, self.data_cfg.min_history)
        name = self.info.resolve_engine(req.engine, req.guidance_scale)
        if req.num_tokens > self.engines[name].max_tokens:
            raise ValueError(f"num_tokens must be in [1, {self.engines[name].max_tokens}] with engine {name!r}")
        return name

    def forecast(self, requests: list[SceneRequest]) -> list[SceneForecast]:
        """Forecast several scenes at once; requests with the same num_tokens and engine share one batch."""
        requests = [with_default_draw(r, self.inference.default_draw) for r in requests]
        groups: dict[tuple[int, str], list[int]] = {}
        for i, req in enumerate(requests):
            groups.setdefault((req.num_tokens, self.engine_of(req)), []).append(i)
        results: list[SceneForecast | None] = [None] * len(requests)
        for (tau, name), idx in groups.items():
            engine = self.engines[name]
            batch = DrawBatch([requests[i] for i in idx], tau, self.features, self.geo, self.reach)
            with torch.no_grad() if engine.autograd else torch.inference_mode():
                answers = self._answer(batch, engine.draw(batch))
            for i, res in zip(idx, answers):
                results[i] = res
        return results  # type: ignore[return-value]

    def _answer(self, batch: DrawBatch, draws: Draws) -> list[SceneForecast]:
        if draws.tokens is not None:
            traj = self.code_table.decode_rows(batch.rows, draws.tokens, batch.frame)
            return self._split(batch.requests, batch.reach_rows, traj, draws.tokens, None)
        kept, weights = zip(*(kept_draws(f, r.histories, r.num_samples, self.feasibility, self.representatives)
                              for r, f in zip(batch.requests, draws.futures)))
        rows = [h for r in batch.requests for h in r.histories for _ in range(r.num_samples)]
        reach_rows = None if self.reach is None else self.reach.history_rows(rows)
        if self.code_table is None:  # a model without a codec answers with its draws and no tokens (-1)
            traj = np.concatenate([k.reshape(-1, *k.shape[2:]) for k in kept])
            return self._split(batch.requests, reach_rows, traj, np.full((len(rows), batch.num_tokens), -1), weights)
        tokens = np.concatenate([self.code_table.encode_draws(k, r.histories, self.inference.set_beam)
                                 for r, k in zip(batch.requests, kept)])
        traj = self.code_table.decode_rows(rows, tokens, start_frames(rows, self.geo))
        return self._split(batch.requests, reach_rows, traj, tokens, weights)

    def _split(self, reqs: list[SceneRequest], reach_rows, traj: np.ndarray, tokens: np.ndarray,
               weights) -> list[SceneForecast]:
        """Score every row's feasibility and split rows (R, H, 2), tokens (R, tau) into per-request answers.

        weights: per request (A, num_samples) when its rows are representatives already chosen.
        """
        feas = None if reach_rows is None else self.reach.feasibility(reach_rows, traj)
        out, start = [], 0
        for i, req in enumerate(reqs):
            n = len(req.histories) * (req.drawn if weights is None else req.num_samples)
            part = None if feas is None else feas[start:start + n]
            out.append(scene_forecast(traj[start:start + n], tokens[start:start + n], part, req, self.representatives,
                                      None if weights is None else weights[i]))
            start += n
        return out

    def feasibility(self, histories: list[np.ndarray], futures: np.ndarray) -> np.ndarray | None:
        """Hard reachability feasibility (B,) of futures (B, H, 2); None when the model has no reachable sets."""
        return None if self.reach is None else self.reach.feasibility(histories, futures)

    # -- the codec ----------------------------------------------------------------------------------
    def _code_table(self):
        if self.code_table is None:
            raise ValueError(f"this model ({self.info.kind}) has no codec: it cannot encode or decode tokens")
        return self.code_table

    def decode(self, histories: list[np.ndarray], tokens: list[np.ndarray]) -> list[np.ndarray]:
        """World-frame futures (k_i * chunk_steps, 2) of token sequences (k_i,) after each history."""
        table, out = self._code_table(), []
        for h, t in zip(histories, tokens):
            t = np.asarray(t, dtype=np.int64)
            if t.ndim != 1 or (t.size and (t.min() < 0 or t.max() >= table.codebook_size)):
                raise ValueError(f"tokens must be integers in [0, {table.codebook_size})")
            out.append(table.decode_rows([h], t[None])[0])
        return out

    def encode(self, items: list[EncodeItem]) -> list[EncodeResult]:
        """Tokens of true futures (closed-loop search encoding), their reconstruction and its error."""
        table, out = self._code_table(), []
        c = self.geo.chunk_steps
        for it in items:
            if len(it.future) % c:
                raise ValueError(f"future length must be a multiple of chunk_steps={c}")
            tok = table.encode_rows(it.history[None], it.future[None], self.inference.encode_beam)[0]
            rec = self.decode([it.history], [tok])[0]
            dist = np.linalg.norm(rec - it.future, axis=-1)
            out.append(EncodeResult(tok, rec, float(dist.mean()) if dist.size else 0.0,
                                    float(dist[-1]) if dist.size else 0.0))
        return out


def load_forecaster(path: str | Path | None = None, options: PolicyOptions = DEFAULT_OPTIONS,
                    **inference_changes) -> Forecaster:
    """``Forecaster.load``: a checkpoint directory of any kind, ours or a baseline's (default: the shipped one)."""
    return Forecaster.load(path, options, **inference_changes)
