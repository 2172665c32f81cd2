"""Protobuf messages to and from the HTTP API's models, so that gRPC reuses the HTTP validation as it is.

A request message becomes the same plain dict a JSON body would be and goes through the same pydantic model
(``service.schemas``) and the same model-dependent checks (``service.convert``); their errors carry HTTP-style
locations (``["body", "agents", 0, "history", 3, 0]``), which ``field_path`` spells as protobuf field paths
(``agents[0].history[3].x``). Responses are flat packed arrays (see ``clients/proto/reachcast.proto``):
one ``extend`` per array instead of one message per point is what makes them cheap to build and parse.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ValidationError

from clients.proto import reachcast_pb2 as pb
from model.forecaster import SceneForecast
from model.info import ModelInfo
from service.batcher import Timing
from service.errors import Loc, field_error, invalid
from service.schemas import DecodeRequest, EncodeRequest, ForecastRequest, ModelInfoOut

M = TypeVar("M", bound=BaseModel)
POINT_FIELDS = frozenset({"history", "future"})  # repeated Point: index 0/1 below them is .x/.y
VECTOR_FIELDS = frozenset({"context"})  # repeated Vector: an index below them is .values[i]
# The request's options beside its agents: the fields with presence, so an unset one takes the HTTP default.
OPTIONAL_FORECAST_FIELDS = tuple(f.name for f in pb.ForecastRequest.DESCRIPTOR.fields if f.has_presence)


def field_path(loc: Loc) -> str:
    """``["body", "agents", 0, "history", 3, 0]`` -> ``"agents[0].history[3].x"`` (``"request"`` for the body)."""
    parts = list(loc[1:] if loc and loc[0] == "body" else loc)
    out: list[str] = []
    for k, part in enumerate(parts):
        owner = parts[k - 2] if k >= 2 and isinstance(parts[k - 1], int) else None
        if isinstance(part, str):
            out.append(("." if out else "") + part)
        elif owner in POINT_FIELDS:
            out.append(".x" if part == 0 else ".y")
        elif owner in VECTOR_FIELDS:
            out.append(f".values[{part}]")
        else:
            out.append(f"[{part}]")
    return "".join(out) or "request"


def _validated(model: type[M], body: dict[str, Any]) -> M:
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        # The same entries FastAPI would report for this body as JSON, under the same "body" root.
        raise invalid([field_error(["body", *e["loc"]], e["msg"]) for e in exc.errors()]) from None


def _track(points: Any) -> list[list[float]]:
    return [[p.x, p.y] for p in points]


def _vectors(rows: Any) -> list[list[float]]:
    return [list(r.values) for r in rows]


def _agent(agent: pb.Agent) -> dict[str, Any]:
    out: dict[str, Any] = {"id": agent.id, "history": _track(agent.history)}
    # Proto3 has no presence for repeated fields: empty means "not given", as the proto file says.
    if agent.timestamps:
        out["timestamps"] = list(agent.timestamps)
    if agent.context:
        out["context"] = _vectors(agent.context)
    return out


def forecast_request(msg: pb.ForecastRequest) -> ForecastRequest:
    """The HTTP request model of ``msg``; raises the same 422 ``ProblemError`` as HTTP."""
    body: dict[str, Any] = {"agents": [_agent(a) for a in msg.agents]}
    for name in OPTIONAL_FORECAST_FIELDS:
        if msg.HasField(name):
            body[name] = getattr(msg, name)
    return _validated(ForecastRequest, body)


def _encode_item(item: pb.EncodeItem) -> dict[str, Any]:
    out: dict[str, Any] = {"history": _track(item.history), "future": _track(item.future)}
    if item.context:
        out["context"] = _vectors(item.context)
    if item.neighbors:
        out["neighbors"] = [{"history": _track(n.history), "future": _track(n.future)} for n in item.neighbors]
    return out


def encode_request(msg: pb.EncodeRequest) -> EncodeRequest:
    return _validated(EncodeRequest, {"items": [_encode_item(i) for i in msg.items]})


def decode_request(msg: pb.DecodeRequest) -> DecodeRequest:
    items = [{"history": _track(i.history), "tokens": list(i.tokens)} for i in msg.items]
    return _validated(DecodeRequest, {"items": items})


def _flat(array: np.ndarray) -> list:
    return np.ascontiguousarray(array).ravel().tolist()


def forecast_response(result: SceneForecast, body: ForecastRequest, *, seed: int, spec: ModelInfo,
                      timing: Timing) -> pb.ForecastResponse:
    out = pb.ForecastResponse(model_version=spec.version, dt=spec.dt, seed=seed,
                              timing=pb.Timing(queue_ms=timing.queue_ms, compute_ms=timing.compute_ms))
    for a, agent in enumerate(body.agents):
        traj, tokens = result.trajectories[a], result.tokens[a]
        # Without reachable sets there is no feasibility: empty, as HTTP's null.
        feasibility = _flat(result.feasibility[a]) if spec.has_reach else []
        item = out.forecasts.add(id=agent.id, num_samples=traj.shape[0], horizon=traj.shape[1],
                                 num_tokens=tokens.shape[1], trajectories=_flat(traj), feasibility=feasibility,
                                 weights=_flat(result.weights[a]))
        if body.return_tokens:
            item.tokens.extend(_flat(tokens))
    return out


def encode_response(results: list[Any]) -> pb.EncodeResponse:
    items = [pb.EncodedItem(tokens=_flat(r.tokens), reconstruction=_flat(r.reconstruction), ade=float(r.ade),
                            fde=float(r.fde)) for r in results]
    return pb.EncodeResponse(items=items)


def decode_response(trajectories: list[np.ndarray]) -> pb.DecodeResponse:
    return pb.DecodeResponse(items=[pb.DecodedItem(trajectory=_flat(t)) for t in trajectories])


def model_info_response(info: ModelInfoOut) -> pb.ModelInfoResponse:
    """The message of the same fields as the HTTP body; a field the proto lacks is an error (a test checks)."""
    values = info.model_dump()
    special = {"reachable_sets", "limits", "metrics"}
    msg = pb.ModelInfoResponse(**{k: v for k, v in values.items() if k not in special})
    msg.reachable_sets.extend(pb.ReachableSet(**r) for r in values["reachable_sets"])
    msg.limits.CopyFrom(pb.Limits(**values["limits"]))
    msg.metrics.update(values["metrics"])
    return msg

