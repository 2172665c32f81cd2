"""Sync and async clients of the reachcast gRPC API, with the HTTP client's typed results and retries.

The methods, arguments and results are those of ``clients.client`` (``ForecastResult``, ``AgentForecast``,
``EncodeOutcome``, numpy arrays), so code can switch protocol by switching the class. A call that fails with
UNAVAILABLE (no connection, shutting down) or RESOURCE_EXHAUSTED carrying RetryInfo (the server's queue is
full) is retried up to ``retries`` times, waiting what the RetryInfo says (capped by ``max_retry_wait_s``) or
an exponential backoff without one. Every other failure raises ``GrpcApiError``, an ``ApiError`` whose
``status`` and ``problem`` are what the HTTP API would have answered, so ``errors[i]["loc"]`` are the same.
"""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Mapping, Sequence
from http import HTTPStatus
from typing import Any, TypeVar

import grpc
import numpy as np
from google.protobuf import json_format
from google.protobuf.message import Message
from google.rpc import error_details_pb2, status_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc

from clients.client import AgentForecast, ApiError, EncodeOutcome, ForecastOptions, ForecastResult, Json
from clients.proto import reachcast_pb2 as pb
from clients.proto import reachcast_pb2_grpc as pb_grpc

T = TypeVar("T", bound=Message)
STATUS_DETAILS_KEY = "grpc-status-details-bin"
MAX_MESSAGE_BYTES = 256 * 1024 * 1024  # 64 agents x 64 samples x a long horizon exceeds gRPC's 4 MB default
HTTP_EQUIVALENT = {grpc.StatusCode.INVALID_ARGUMENT: 422, grpc.StatusCode.UNAUTHENTICATED: 401,
                   grpc.StatusCode.RESOURCE_EXHAUSTED: 503, grpc.StatusCode.UNAVAILABLE: 503,
                   grpc.StatusCode.DEADLINE_EXCEEDED: 504, grpc.StatusCode.NOT_FOUND: 404,
                   grpc.StatusCode.UNIMPLEMENTED: 501}
_SEGMENT = re.compile(r"([A-Za-z_]\w*)((?:\[\d+\])*)")


def field_loc(path: str) -> list[str | int]:
    """``"agents[0].history[3].x"`` -> ``["body", "agents", 0, "history", 3, 0]``: the HTTP API's ``loc``."""
    loc: list[str | int] = ["body"]
    if path == "request":
        return loc
    for segment in path.split("."):
        match = _SEGMENT.fullmatch(segment)
        if match is None:
            return ["body", path]
        name, indices = match.group(1), [int(i) for i in re.findall(r"\d+", match.group(2))]
        after_index = len(loc) > 1 and isinstance(loc[-1], int)
        if after_index and name in ("x", "y") and not indices:
            loc.append(0 if name == "x" else 1)  # a Point's coordinate is an index into [x, y] over HTTP
        elif after_index and name == "values":
            loc.extend(indices)  # a Vector's values are the inner list over HTTP
        else:
            loc.extend([name, *indices])
    return loc


class GrpcApiError(ApiError):
    """A failed call: ``code`` and ``details`` as gRPC has them, ``status``/``problem`` as HTTP would."""

    def __init__(self, code: grpc.StatusCode, message: str, problem: Json, retry_after_s: float | None) -> None:
        Exception.__init__(self, f"gRPC {code.name}: {message}")
        self.code = code
        self.message = message
        self.status = int(problem["status"])
        self.problem = problem
        self.retry_after_s = retry_after_s

    @property
    def retryable(self) -> bool:
        # RESOURCE_EXHAUSTED without RetryInfo is gRPC's own "message too large": retrying cannot help.
        return self.code == grpc.StatusCode.UNAVAILABLE or (
            self.code == grpc.StatusCode.RESOURCE_EXHAUSTED and self.retry_after_s is not None)

    def delay(self, attempt: int, cap_s: float) -> float:
        return min(0.25 * 2**attempt if self.retry_after_s is None else self.retry_after_s, cap_s)

    @classmethod
    def from_rpc(cls, err: grpc.RpcError) -> GrpcApiError:
        code, message = err.code(), err.details() or ""  # type: ignore[attr-defined]
        status = _rich_status(err.trailing_metadata())  # type: ignore[attr-defined]
        http, kind, errors, retry = HTTP_EQUIVALENT.get(code, 500), None, [], None
        for detail in status.details if status is not None else ():
            if (info := _unpack(detail, error_details_pb2.ErrorInfo)) is not None:
                http, kind = int(info.metadata.get("http_status", http)), info.metadata.get("type")
            elif (bad := _unpack(detail, error_details_pb2.BadRequest)) is not None:
                errors = [{"loc": field_loc(v.field), "field": v.field, "msg": v.description}
                          for v in bad.field_violations]
            elif (wait := _unpack(detail, error_details_pb2.RetryInfo)) is not None:
                retry = wait.retry_delay.ToTimedelta().total_seconds()
        if code == grpc.StatusCode.RESOURCE_EXHAUSTED and retry is None and kind is None:
            http = 413  # gRPC's own refusal of a message over the server's limit, not our full queue
        problem: Json = {"type": kind or "about:blank", "title": _title(http), "status": http, "detail": message}
        if errors:
            problem["errors"] = errors
        return cls(code, message, problem, retry)


def _unpack(detail: Any, cls: type[T]) -> T | None:
    if not detail.Is(cls.DESCRIPTOR):
        return None
    out = cls()
    detail.Unpack(out)
    return out


def _rich_status(metadata: Any) -> status_pb2.Status | None:
    for key, value in metadata or ():
        if key == STATUS_DETAILS_KEY:
            return status_pb2.Status.FromString(value)
    return None


def _title(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def _points(track: Any) -> list[pb.Point]:
    arr = np.asarray(track, dtype=np.float64)
    if arr.size == 0:
        return []  # the server names the empty field
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"a track must be a list of [x, y] points, got shape {arr.shape}")
    return [pb.Point(x=x, y=y) for x, y in arr.tolist()]


def _vectors(rows: Any) -> list[pb.Vector]:
    return [pb.Vector(values=np.asarray(r, dtype=np.float64).ravel().tolist()) for r in rows or ()]


def agent_message(agent: Mapping[str, Any]) -> pb.Agent:
    stamps = agent.get("timestamps")
    return pb.Agent(id=agent["id"], history=_points(agent["history"]), context=_vectors(agent.get("context")),
                    timestamps=[] if stamps is None else np.asarray(stamps, dtype=np.float64).tolist())


def forecast_message(agents: Sequence[Mapping[str, Any]], **options: Any) -> pb.ForecastRequest:
    """The request of ``forecast``; ``options``: the fields of ``ForecastOptions``, as the HTTP client's
    ``forecast_body`` takes them (TypeError for another). An option left None stays unset in the message, so
    the server applies its default."""
    return pb.ForecastRequest(agents=[agent_message(a) for a in agents], **ForecastOptions(**options).given())


def encode_message(items: Sequence[Mapping[str, Any]]) -> pb.EncodeRequest:
    out = pb.EncodeRequest()
    for item in items:
        neighbors = [pb.Neighbor(history=_points(n["history"]), future=_points(n["future"]))
                     for n in item.get("neighbors") or ()]
        out.items.add(history=_points(item["history"]), future=_points(item["future"]),
                      context=_vectors(item.get("context")), neighbors=neighbors)
    return out


def decode_message(histories: Sequence[Any], tokens: Sequence[Any]) -> pb.DecodeRequest:
    items = [pb.DecodeItem(history=_points(h), tokens=np.asarray(t, dtype=np.int64).ravel().tolist())
             for h, t in zip(histories, tokens, strict=True)]
    return pb.DecodeRequest(items=items)


def parse_forecast(msg: pb.ForecastResponse) -> ForecastResult:
    """``raw`` holds the response message itself (the HTTP client keeps the JSON body there)."""
    forecasts = [AgentForecast(
        id=f.id, trajectories=np.asarray(f.trajectories, dtype=np.float64).reshape(f.num_samples, f.horizon, 2),
        # Empty for a model without reachable sets (HTTP's null); otherwise one value per sample.
        feasibility=np.asarray(f.feasibility, dtype=np.float64) if f.feasibility else None,
        tokens=np.asarray(f.tokens, dtype=np.int64).reshape(f.num_samples, f.num_tokens) if f.tokens else None,
        weights=np.asarray(f.weights, dtype=np.float64))
        for f in msg.forecasts]
    timing = {"queue": msg.timing.queue_ms, "compute": msg.timing.compute_ms}
    return ForecastResult(msg.model_version, msg.dt, msg.seed, forecasts, timing, msg)  # type: ignore[arg-type]


def parse_encode(msg: pb.EncodeResponse) -> list[EncodeOutcome]:
    return [EncodeOutcome(np.asarray(i.tokens, dtype=np.int64),
                          np.asarray(i.reconstruction, dtype=np.float64).reshape(-1, 2), i.ade, i.fde)
            for i in msg.items]


def parse_decode(msg: pb.DecodeResponse) -> list[np.ndarray]:
    return [np.asarray(i.trajectory, dtype=np.float64).reshape(-1, 2) for i in msg.items]


def parse_model(msg: pb.ModelInfoResponse) -> Json:
    """The same dict as the HTTP ``GET /v1/model`` body."""
    return json_format.MessageToDict(msg, preserving_proto_field_name=True,
                                     always_print_fields_with_no_presence=True)


class _Base:
    def __init__(self, *, api_key: str | None, timeout_s: float, retries: int, max_retry_wait_s: float) -> None:
        self.timeout_s = timeout_s
        self.retries = retries
        self.max_retry_wait_s = max_retry_wait_s
        self.metadata: tuple[tuple[str, str], ...] = (("authorization", f"Bearer {api_key}"),) if api_key else ()

    @staticmethod
    def _options(options: Sequence[tuple[str, Any]]) -> list[tuple[str, Any]]:
        return [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES), *options]


class GrpcClient(_Base):
    """Blocking client on ``target`` (``host:port``). Use as a context manager, or call ``close()``."""

    def __init__(self, target: str, *, api_key: str | None = None, timeout_s: float = 60.0, retries: int = 3,
                 max_retry_wait_s: float = 30.0, credentials: grpc.ChannelCredentials | None = None,
                 options: Sequence[tuple[str, Any]] = ()) -> None:
        super().__init__(api_key=api_key, timeout_s=timeout_s, retries=retries, max_retry_wait_s=max_retry_wait_s)
        opts = self._options(options)
        self._channel = (grpc.insecure_channel(target, options=opts) if credentials is None
                         else grpc.secure_channel(target, credentials, options=opts))
        self._stub = pb_grpc.ReachcastStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    def __enter__(self) -> GrpcClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._channel.close()

    def call(self, method: str, request: Any) -> Any:
        """``method`` of the Reachcast service with retries; raises ``GrpcApiError``."""
        for attempt in range(self.retries + 1):
            try:
                return getattr(self._stub, method)(request, timeout=self.timeout_s, metadata=self.metadata)
            except grpc.RpcError as exc:
                err = GrpcApiError.from_rpc(exc)
                if attempt == self.retries or not err.retryable:
                    raise err from None
                time.sleep(err.delay(attempt, self.max_retry_wait_s))
        raise AssertionError("unreachable")

    def ready(self) -> bool:
        try:
            reply = self._health.Check(health_pb2.HealthCheckRequest(), timeout=self.timeout_s)
        except grpc.RpcError:
            return False
        return reply.status == health_pb2.HealthCheckResponse.SERVING

    def model(self) -> Json:
        return parse_model(self.call("ModelInfo", pb.ModelInfoRequest()))

    def forecast(self, agents: Sequence[Mapping[str, Any]], **options: Any) -> ForecastResult:
        """As ``ReachcastClient.forecast``; ``options`` are those of ``ForecastOptions``: num_samples,
        num_tokens, guidance_scale, draw, engine, seed, return_tokens (``engine`` one of ``model()["engines"]``;
        an unknown one, or guidance with an engine that cannot be guided, is INVALID_ARGUMENT naming it)."""
        return parse_forecast(self.call("Forecast", forecast_message(agents, **options)))

    def encode(self, items: Sequence[Mapping[str, Any]]) -> list[EncodeOutcome]:
        return parse_encode(self.call("Encode", encode_message(items)))

    def decode(self, histories: Sequence[Any], tokens: Sequence[Any]) -> list[np.ndarray]:
        return parse_decode(self.call("Decode", decode_message(histories, tokens)))


class AsyncGrpcClient(_Base):
    """The same API with ``await`` (grpc.aio). Use as an async context manager, or call ``aclose()``."""

    def __init__(self, target: str, *, api_key: str | None = None, timeout_s: float = 60.0, retries: int = 3,
                 max_retry_wait_s: float = 30.0, credentials: grpc.ChannelCredentials | None = None,
                 options: Sequence[tuple[str, Any]] = ()) -> None:
        super().__init__(api_key=api_key, timeout_s=timeout_s, retries=retries, max_retry_wait_s=max_retry_wait_s)
        opts = self._options(options)
        self._channel = (grpc.aio.insecure_channel(target, options=opts) if credentials is None
                         else grpc.aio.secure_channel(target, credentials, options=opts))
        self._stub = pb_grpc.ReachcastStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    async def __aenter__(self) -> AsyncGrpcClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._channel.close()

    async def call(self, method: str, request: Any) -> Any:
        for attempt in range(self.retries + 1):
            try:
                return await getattr(self._stub, method)(request, timeout=self.timeout_s, metadata=self.metadata)
            except grpc.RpcError as exc:
                err = GrpcApiError.from_rpc(exc)
                if attempt == self.retries or not err.retryable:
                    raise err from None
                await asyncio.sleep(err.delay(attempt, self.max_retry_wait_s))
        raise AssertionError("unreachable")

    async def ready(self) -> bool:
        try:
            reply = await self._health.Check(health_pb2.HealthCheckRequest(), timeout=self.timeout_s)
        except grpc.RpcError:
            return False
        return reply.status == health_pb2.HealthCheckResponse.SERVING

    async def model(self) -> Json:
        return parse_model(await self.call("ModelInfo", pb.ModelInfoRequest()))

    async def forecast(self, agents: Sequence[Mapping[str, Any]], **options: Any) -> ForecastResult:
        """As ``GrpcClient.forecast``: ``options`` are those of ``ForecastOptions`` (engine included)."""
        return parse_forecast(await self.call("Forecast", forecast_message(agents, **options)))

    async def encode(self, items: Sequence[Mapping[str, Any]]) -> list[EncodeOutcome]:
        return parse_encode(await self.call("Encode", encode_message(items)))

    async def decode(self, histories: Sequence[Any], tokens: Sequence[Any]) -> list[np.ndarray]:
        return parse_decode(await self.call("Decode", decode_message(histories, tokens)))
