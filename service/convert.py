"""Model-dependent validation, and conversion of API models into the Forecaster's inputs.

Everything API.md lists as bad input is caught here or in ``service.schemas`` and becomes a 422 naming
the field, so that the Forecaster only ever sees input it can handle. Errors are collected over the
whole request so that a client learns about all of its mistakes at once.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from model.info import ModelInfo
from model.requests import SceneRequest
from service.errors import Loc, field_error, invalid
from service.resample import ResampleError, resample_track
from service.schemas import AgentIn, DecodeRequest, EncodeRequest, ForecastRequest

SEED_MODULUS = 2**63  # the Forecaster takes non-negative 63-bit seeds; API seeds are any 64-bit int


@dataclass(frozen=True)
class Spec(ModelInfo):
    """What validation checks a request against: the model's info plus the service's limits."""

    max_agents: int
    max_samples: int
    max_draw: int
    max_encode_tokens: int

    @classmethod
    def build(cls, info: ModelInfo, *, max_agents: int, max_samples: int, max_draw: int,
              max_encode_tokens: int) -> Spec:
        known = {f.name: getattr(info, f.name) for f in fields(ModelInfo)}
        return cls(**known, max_agents=max_agents, max_samples=max_samples, max_draw=max_draw,
                   max_encode_tokens=max_encode_tokens)


class _Errors(list):
    def add(self, loc: Loc, msg: str) -> None:
        self.append(field_error(loc, msg))

    def raise_any(self) -> None:
        if self:
            raise invalid(list(self))


def _points(track: list[list[float]]) -> np.ndarray:
    return np.asarray(track, dtype=np.float64).reshape(-1, 2)


def _keep(spec: Spec) -> int:
    return max(spec.obs_steps, spec.min_history)


def _recent(history: np.ndarray, spec: Spec, context: np.ndarray | None = None):
    """The last ``_keep`` points (and context rows). API.md: only the last obs_steps are used; cutting
    here makes forecast, encode and decode see the same history, and bounds the work a long one costs."""
    k = _keep(spec)
    return history[-k:], None if context is None else context[-k:]


def _check_history(errs: _Errors, loc: Loc, n: int, spec: Spec) -> None:
    if n < spec.min_history:
        errs.add(loc, f"has {n} points; at least min_history={spec.min_history} are needed")


def _context_array(errs: _Errors, loc: Loc, rows: list[list[float]] | None, n: int, spec: Spec,
                   what: str) -> np.ndarray | None:
    """The (n, context_dim) context array, or None after recording why it is unusable."""
    if spec.context_source != "caller":
        if rows is not None:
            errs.add(loc, f'is accepted only when context_source is "caller" (it is "{spec.context_source}")')
        return None
    if rows is None:
        errs.add(loc, f'is required: context_source is "caller" (one vector per {what} point)')
        return None
    if len(rows) != n:
        errs.add(loc, f"has {len(rows)} vectors; expected one per {what} point ({n})")
        return None
    bad = [j for j, row in enumerate(rows) if len(row) != spec.context_dim]
    for j in bad[:5]:
        errs.add([*loc, j], f"has {len(rows[j])} values; expected context_dim={spec.context_dim}")
    return None if bad else np.asarray(rows, dtype=np.float64).reshape(n, spec.context_dim)


def _agent(errs: _Errors, i: int, agent: AgentIn, spec: Spec) -> tuple[np.ndarray, np.ndarray | None]:
    loc = ["body", "agents", i]
    history = _points(agent.history)
    context = _context_array(errs, [*loc, "context"], agent.context, len(history), spec, "history")
    if agent.timestamps is None:
        _check_history(errs, [*loc, "history"], len(history), spec)
        return _recent(history, spec, context)
    try:
        times = np.asarray(agent.timestamps, np.float64)
        history, context = resample_track(history, times, spec.dt, _keep(spec), context)
    except ResampleError as exc:
        errs.add([*loc, "timestamps"], str(exc))
        return history, context
    if len(history) < spec.min_history:
        errs.add([*loc, "timestamps"], f"span {len(history)} point(s) at dt={spec.dt:g} s; "
                 f"at least min_history={spec.min_history} are needed")
    return history, context


def _engine(errs: _Errors, req: ForecastRequest, spec: Spec, guidance: float) -> str:
    """The engine that answers ``req`` (``ModelInfo.resolve_engine``), or "" after recording why there is none."""
    # Guidance on a model without reachable sets is already the guidance_scale's error, not the engine's.
    try:
        return spec.resolve_engine(req.engine, guidance if spec.has_reach else 0.0)
    except ValueError as exc:
        errs.add(["body", "engine"], str(exc))
        return ""


def forecast_input(req: ForecastRequest, spec: Spec, seed: int) -> SceneRequest:
    """The model's request for a forecast request, validated against the model; raises a 422 ``ProblemError``.

    ``seed``: the request's seed, or the one the service drew for it; the engine is the one that answers it.
    """
    errs = _Errors()
    if len(req.agents) > spec.max_agents:
        errs.add(["body", "agents"], f"has {len(req.agents)} agents; at most max_agents={spec.max_agents}")
    if req.num_samples > spec.max_samples:
        errs.add(["body", "num_samples"], f"must be <= max_samples={spec.max_samples}")
    draw = max(req.num_samples, spec.default_draw) if req.draw is None else req.draw
    if req.draw is not None and not req.num_samples <= draw <= spec.max_draw:
        errs.add(["body", "draw"], f"must be in [num_samples={req.num_samples}, max_draw={spec.max_draw}]")
    if req.guidance_scale and not spec.has_reach:
        errs.add(["body", "guidance_scale"], "must be 0 or null: this model has no reachable sets to guide with")
    guidance = float(spec.default_guidance_scale if req.guidance_scale is None else req.guidance_scale)
    engine = _engine(errs, req, spec, guidance)
    num_tokens = spec.default_tokens if req.num_tokens is None else req.num_tokens
    if num_tokens > spec.max_tokens:
        errs.add(["body", "num_tokens"], f"must be <= max_tokens={spec.max_tokens}")
    seen: dict[str, int] = {}
    for i, agent in enumerate(req.agents):
        if agent.id in seen:
            errs.add(["body", "agents", i, "id"], f"duplicates the id of agents[{seen[agent.id]}]")
        seen.setdefault(agent.id, i)
    errs.raise_any()  # the per-agent work below is bounded only once max_agents holds
    pairs = [_agent(errs, i, a, spec) for i, a in enumerate(req.agents)]
    errs.raise_any()
    contexts = [c for _, c in pairs] if spec.context_source == "caller" else None
    return SceneRequest(histories=[h for h, _ in pairs], num_samples=req.num_samples, num_tokens=num_tokens,
                        guidance_scale=guidance, seed=seed % SEED_MODULUS, contexts=contexts, draw=draw,
                        engine=engine)


def _count(errs: _Errors, items: list, spec: Spec) -> None:
    if len(items) > spec.max_agents:
        errs.add(["body", "items"], f"has {len(items)} items; at most max_agents={spec.max_agents}")
        errs.raise_any()


def _future_steps(errs: _Errors, loc: Loc, n: int, spec: Spec) -> None:
    c = spec.chunk_steps
    if n % c:
        errs.add(loc, f"has {n} points, not a multiple of chunk_steps={c}")
    elif n // c > spec.max_encode_tokens:
        errs.add(loc, f"has {n // c} chunks; at most {spec.max_encode_tokens}")


def encode_inputs(req: EncodeRequest, spec: Spec) -> list[dict[str, Any]]:
    """Validated keyword arguments of one ``EncodeItem`` per request item."""
    errs = _Errors()
    _count(errs, req.items, spec)
    out = []
    for i, item in enumerate(req.items):
        loc = ["body", "items", i]
        history, future = _points(item.history), _points(item.future)
        _check_history(errs, [*loc, "history"], len(history), spec)
        _future_steps(errs, [*loc, "future"], len(future), spec)
        out.append({"history": _recent(history, spec)[0], "future": future})
    errs.raise_any()
    return out


def decode_inputs(req: DecodeRequest, spec: Spec) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Validated histories and token arrays."""
    errs = _Errors()
    _count(errs, req.items, spec)
    histories, tokens = [], []
    for i, item in enumerate(req.items):
        loc = ["body", "items", i]
        _check_history(errs, [*loc, "history"], len(item.history), spec)
        if len(item.tokens) > spec.max_encode_tokens:
            errs.add([*loc, "tokens"], f"has {len(item.tokens)} tokens; at most {spec.max_encode_tokens}")
            continue
        bad = [j for j, tok in enumerate(item.tokens) if tok >= spec.codebook_size]
        for j in bad:
            errs.add([*loc, "tokens", j], f"must be in [0, codebook_size={spec.codebook_size})")
        if bad:
            continue  # an out-of-range token may not even fit an int64
        histories.append(_recent(_points(item.history), spec)[0])
        tokens.append(np.asarray(item.tokens, dtype=np.int64))
    errs.raise_any()
    return histories, tokens
