"""The gRPC front end (``reachcast.v1.Reachcast`` plus ``grpc.health.v1.Health``), beside the HTTP one.

It runs as a ``grpc.aio`` server in the HTTP app's event loop and calls the same ``ModelService``, so both
protocols share one Forecaster and one micro-batcher: a gRPC and an HTTP forecast that arrive together are
merged into one model call. Validation is the HTTP code (``service.grpc_convert``); every ``ProblemError`` the
HTTP API would answer becomes a gRPC status with google.rpc details (``status_of``):

    422 -> INVALID_ARGUMENT + BadRequest (one FieldViolation per bad field, protobuf field paths)
    401 -> UNAUTHENTICATED                 503 full queue -> RESOURCE_EXHAUSTED + RetryInfo + retry-after
    503 deadline -> DEADLINE_EXCEEDED      503 other (loading, shutting down) -> UNAVAILABLE + RetryInfo
    499 (the caller cancelled) -> CANCELLED anything else -> INTERNAL, with the traceback in the log only.

A call that its client cancels, or whose deadline passes, is dropped before the model computes it: each call
gets a ``CancelToken`` that its done-callback cancels (reason ``grpc_cancelled``), and the caller's deadline
caps the batcher's (reason ``deadline``); both are counted in ``reachcast_cancelled_total``. Slow and
excess connections are bounded by the HTTP port's settings, through grpc core (``connection_options``).
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import grpc
from google.protobuf import duration_pb2
from google.rpc import error_details_pb2, status_pb2
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from prometheus_client import Counter, Histogram

from clients.proto import reachcast_pb2 as pb
from clients.proto import reachcast_pb2_grpc as pb_grpc
from service.batcher import CancelToken
from service.convert import decode_inputs, encode_inputs, forecast_input
from service.errors import TYPE_BASE, ProblemError
from service.grpc_convert import (
    decode_request,
    decode_response,
    encode_request,
    encode_response,
    field_path,
    forecast_request,
    forecast_response,
    model_info_response,
)
from service.metrics import LATENCY_BUCKETS
from service.model_service import ModelService, draw_seed
from service.settings import Settings

logger = logging.getLogger("reachcast.grpc")
T = TypeVar("T")
SERVICE_NAME = "reachcast.v1.Reachcast"
GRACE_S = 30.0  # on shutdown, calls in flight get this long to finish (as HTTP's graceful shutdown)
DEADLINE_SLACK_S = 0.1  # a call cancelled this close to its deadline is counted as expired
STATUS_DETAILS_KEY = "grpc-status-details-bin"  # where gRPC carries a serialised google.rpc.Status
ERROR_DOMAIN = "reachcast.dev"
# The status details travel base64-encoded in one trailing header, and gRPC clients refuse metadata over 8 KiB
# by default: the field violations get at most this many bytes (about 50 typical ones, the HTTP cap too).
DETAILS_BUDGET = 4000
# A message can quote the caller's bad value (an unknown engine name, say): cut it so that the status message
# and each violation fit those headers, however long the value was.
MAX_TEXT_CHARS = 1000
Metadata = tuple[tuple[str, str | bytes], ...]


def _code(exc: ProblemError) -> grpc.StatusCode:
    if exc.status == 422:
        return grpc.StatusCode.INVALID_ARGUMENT
    if exc.status == 401:
        return grpc.StatusCode.UNAUTHENTICATED
    if exc.status == 499:
        return grpc.StatusCode.CANCELLED
    if exc.status == 503 and exc.kind == "deadline-exceeded":
        return grpc.StatusCode.DEADLINE_EXCEEDED
    if exc.status == 503:
        # Only a full queue ("overloaded") is RESOURCE_EXHAUSTED; loading or shutting down is UNAVAILABLE.
        return grpc.StatusCode.RESOURCE_EXHAUSTED if exc.kind == "overloaded" else grpc.StatusCode.UNAVAILABLE
    return grpc.StatusCode.INTERNAL


def _clip(text: str) -> str:
    return text if len(text) <= MAX_TEXT_CHARS else text[:MAX_TEXT_CHARS - 1] + "…"


def _message(exc: ProblemError) -> str:
    if not exc.errors:
        return _clip(exc.detail)
    # The HTTP detail names the first field HTTP-style; say it with the protobuf path instead.
    first = exc.errors[0]
    return f"{field_path(first['loc'])}: {_clip(first['msg'])}{exc.more()}"


def _violations(errors: list[dict[str, Any]]) -> list[Any]:
    """FieldViolations for the errors, as many as fit ``DETAILS_BUDGET`` bytes (always the first one)."""
    out, size = [], 0
    for e in errors:
        v = error_details_pb2.BadRequest.FieldViolation(field=field_path(e["loc"]), description=_clip(e["msg"]))
        size += v.ByteSize() + 3  # + the field's tag and length
        if out and size > DETAILS_BUDGET:
            break
        out.append(v)
    return out


def status_of(exc: ProblemError) -> tuple[grpc.StatusCode, str, Metadata]:
    """The gRPC code, message and trailing metadata (rich status details included) of a problem."""
    code, message = _code(exc), _message(exc)
    kind = exc.kind or "error"
    details: list[Any] = [error_details_pb2.ErrorInfo(
        reason=kind.upper().replace("-", "_"), domain=ERROR_DOMAIN,
        metadata={"http_status": str(exc.status), "type": TYPE_BASE + kind})]
    metadata: list[tuple[str, str | bytes]] = []
    if exc.errors:
        details.append(error_details_pb2.BadRequest(field_violations=_violations(exc.errors)))
        metadata.append(("reachcast-field", field_path(exc.errors[0]["loc"])))
    retry = exc.headers.get("Retry-After")
    if retry is not None:
        details.append(error_details_pb2.RetryInfo(retry_delay=duration_pb2.Duration(seconds=int(retry))))
        metadata.append(("retry-after", retry))
    if code == grpc.StatusCode.UNAUTHENTICATED:
        metadata.append(("www-authenticate", "Bearer"))
    status = status_pb2.Status(code=code.value[0], message=message)
    for d in details:
        status.details.add().Pack(d)
    metadata.append((STATUS_DETAILS_KEY, status.SerializeToString()))
    return code, message, tuple(metadata)


class _CallMetrics:
    """gRPC call counts and latencies, in the app's own registry so that /metrics shows both protocols."""

    def __init__(self, svc: ModelService) -> None:
        r = svc.metrics.registry
        self.calls = Counter("reachcast_grpc_requests", "gRPC calls answered", ["method", "code"], registry=r)
        self.latency = Histogram("reachcast_grpc_request_duration_seconds", "gRPC call latency", ["method"],
                                 buckets=LATENCY_BUCKETS, registry=r)

    def observe(self, method: str, code: grpc.StatusCode, seconds: float) -> None:
        self.calls.labels(method, code.name).inc()
        self.latency.labels(method).observe(seconds)


class _CallToken(CancelToken):
    """A call's token: grpc.aio cancels the call's task when its client cancels it or its deadline passes, and
    the batcher then asks this token why (``deadline`` once the call's time is up, else ``grpc_cancelled``)."""

    def __init__(self, context: grpc.aio.ServicerContext) -> None:
        super().__init__("grpc_cancelled")
        self._context = context

    @property  # type: ignore[override]
    def task_cancelled_reason(self) -> str:
        remaining = self._context.time_remaining()
        # A client ends the call when its own clock reaches the deadline: the server's may show a few ms left.
        return "deadline" if remaining is not None and remaining < DEADLINE_SLACK_S else "grpc_cancelled"

    @task_cancelled_reason.setter
    def task_cancelled_reason(self, _value: str) -> None:
        pass  # fixed by the property above


class _CallScope:
    """One call's ``CancelToken`` (cancelled when the client cancels it) and its remaining deadline."""

    def __init__(self, cancel: CancelToken, timeout_s: float | None) -> None:
        self.cancel = cancel
        self.timeout_s = timeout_s

    @classmethod
    def of(cls, context: grpc.aio.ServicerContext) -> _CallScope:
        token = _CallToken(context)

        def done(ctx: Any) -> None:  # for a call whose task was not cancelled
            if ctx.cancelled():
                token.cancel(token.task_cancelled_reason)

        context.add_done_callback(done)
        return cls(token, context.time_remaining())


class ReachcastServicer(pb_grpc.ReachcastServicer):
    def __init__(self, svc: ModelService, metrics: _CallMetrics, streams: Any = None) -> None:
        self._svc = svc
        self._metrics = metrics
        self._streams = streams  # the app's StreamHub: gRPC and WebSocket sessions share its limits

    async def _answer(self, method: str, context: grpc.aio.ServicerContext, work: Awaitable[T]) -> T:
        start = time.perf_counter()
        try:
            reply = await work
        except asyncio.CancelledError:  # the client cancelled the call; nobody reads an answer
            self._metrics.observe(method, grpc.StatusCode.CANCELLED, time.perf_counter() - start)
            raise
        except ProblemError as exc:
            problem = exc
        except Exception:
            logger.exception("unhandled error in gRPC %s", method)
            problem = ProblemError(500, "internal error; the incident was logged", kind="internal-error")
        else:
            self._metrics.observe(method, grpc.StatusCode.OK, time.perf_counter() - start)
            return reply
        code, message, metadata = status_of(problem)
        self._metrics.observe(method, code, time.perf_counter() - start)
        await context.abort(code, message, trailing_metadata=metadata)
        raise AssertionError("unreachable: abort raises")

    async def Forecast(self, request: pb.ForecastRequest, context: grpc.aio.ServicerContext) -> Any:  # noqa: N802
        return await self._answer("Forecast", context, self._forecast(request, _CallScope.of(context)))

    async def Encode(self, request: pb.EncodeRequest, context: grpc.aio.ServicerContext) -> Any:  # noqa: N802
        return await self._answer("Encode", context, self._encode(request, _CallScope.of(context)))

    async def Decode(self, request: pb.DecodeRequest, context: grpc.aio.ServicerContext) -> Any:  # noqa: N802
        return await self._answer("Decode", context, self._decode(request, _CallScope.of(context)))

    async def ModelInfo(self, request: pb.ModelInfoRequest, context: grpc.aio.ServicerContext) -> Any:  # noqa: N802
        return await self._answer("ModelInfo", context, self._model_info())

    async def Stream(self, request_iterator: Any, context: grpc.aio.ServicerContext) -> None:  # noqa: N802
        if self._streams is None:
            await context.abort(grpc.StatusCode.UNIMPLEMENTED, "this server has no stream sessions")
        from service.stream.grpc_stream import run_stream

        await run_stream(self._streams, context)

    async def _forecast(self, request: pb.ForecastRequest, call: _CallScope) -> pb.ForecastResponse:
        svc, spec = self._svc, self._spec()
        body = forecast_request(request)
        seed = draw_seed() if body.seed is None else body.seed  # as the HTTP route does
        result, timing = await svc.forecast(forecast_input(body, spec, seed), call.cancel, call.timeout_s)
        return forecast_response(result, body, seed=seed, spec=spec, timing=timing)

    async def _encode(self, request: pb.EncodeRequest, call: _CallScope) -> pb.EncodeResponse:
        items = encode_inputs(encode_request(request), self._spec())
        return encode_response(await self._svc.encode(items, call.cancel, call.timeout_s))

    async def _decode(self, request: pb.DecodeRequest, call: _CallScope) -> pb.DecodeResponse:
        histories, tokens = decode_inputs(decode_request(request), self._spec())
        return decode_response(await self._svc.decode(histories, tokens, call.cancel, call.timeout_s))

    async def _model_info(self) -> pb.ModelInfoResponse:
        self._spec()
        return model_info_response(self._svc.info())

    def _spec(self) -> Any:
        if self._svc.spec is None:  # the frontend starts after loading, so this is only a safety net
            raise self._svc.not_ready("the model is still loading")
        return self._svc.spec


class BearerAuth(grpc.aio.ServerInterceptor):
    """Every Reachcast call needs metadata ``authorization: Bearer <key>``; health checks stay open."""

    def __init__(self, api_key: str, metrics: _CallMetrics) -> None:
        self._expected = api_key.encode("utf-8")
        self._metrics = metrics
        self._deny = grpc.unary_unary_rpc_method_handler(self._refuse)

    def _allowed(self, metadata: Any) -> bool:
        value = next((v for k, v in metadata or () if k == "authorization"), "")
        scheme, _, given = (value if isinstance(value, str) else "").partition(" ")
        # compare_digest on bytes even when the scheme is wrong: the timing says nothing about the key.
        match = hmac.compare_digest(given.encode("utf-8"), self._expected)
        return scheme.lower() == "bearer" and match

    async def intercept_service(self, continuation: Callable, details: grpc.HandlerCallDetails) -> Any:
        # Stream checks the key itself, as the WebSocket does: in the metadata or in its hello message.
        open_call = not details.method.startswith(f"/{SERVICE_NAME}/") or details.method == f"/{SERVICE_NAME}/Stream"
        if open_call or self._allowed(details.invocation_metadata):
            return await continuation(details)
        return self._deny

    async def _refuse(self, _request: Any, context: grpc.aio.ServicerContext) -> None:
        problem = ProblemError(401, "missing or wrong bearer token", kind="unauthorized")
        code, message, metadata = status_of(problem)
        self._metrics.observe("unauthenticated", code, 0.0)
        await context.abort(code, message, trailing_metadata=metadata)


def _address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"


def connection_options(s: Settings) -> list[tuple[str, int]]:
    """grpc core's counterparts of the HTTP port's slow-client bounds, from the same settings.

    The HTTP port answers 408 / 503 itself (``service.http_server``); here grpc core enforces them on the
    HTTP/2 connection, with GOAWAY or a closed socket, and nothing is counted in the metrics.
    """
    timeout_ms = round(s.client_timeout_s * 1000)
    return [
        # a connection must send its HTTP/2 preface and SETTINGS within client_timeout_s, as an HTTP head must
        ("grpc.server_handshake_timeout_ms", timeout_ms),
        # one with no call open for client_timeout_s gets GOAWAY (a client reconnects for its next call)
        ("grpc.max_connection_idle_ms", timeout_ms),
        # one with calls open is pinged every client_timeout_s; a peer that does not answer a ping within
        # client_timeout_s (gone, or not reading its socket) is cut, and its calls cancelled
        ("grpc.keepalive_time_ms", timeout_ms),
        ("grpc.http2.ping_timeout_ms", timeout_ms),  # the wait for the ack that grpc core 1.86 honours
        ("grpc.keepalive_timeout_ms", timeout_ms),  # the documented name of that wait (1.86 ignores it here)
        ("grpc.http2.max_pings_without_data", 0),  # keep pinging a quiet Stream session (0: no limit)
        # a connection accepted while max_connections are open on this port is closed at once
        ("grpc.max_allowed_incoming_connections", s.max_connections),
        # calls one connection may have open at once: what the queue and the stream sessions can hold
        ("grpc.max_concurrent_streams", s.max_queue + s.max_streams),
    ]


class GrpcFrontend:
    """A started gRPC server on ``port``; ``follow(warm_up_task)`` turns health SERVING once warm-up is done."""

    def __init__(self, svc: ModelService, server: grpc.aio.Server, health_servicer: Any, port: int) -> None:
        self.svc = svc
        self.server = server
        self.health = health_servicer
        self.port = port
        self._follower: asyncio.Task | None = None
        self._stopping: asyncio.Task | None = None

    @classmethod
    async def start(cls, svc: ModelService, host: str, port: int, streams: Any = None) -> GrpcFrontend:
        """Bind ``host:port`` (0: a free port) and start serving; raises ``RuntimeError`` if it cannot bind."""
        s = svc.settings
        metrics = _CallMetrics(svc)
        options = [("grpc.max_receive_message_length", s.max_body_bytes),  # the gRPC side of the 413
                   ("grpc.so_reuseport", 0),  # a port already taken must fail, not be silently shared
                   *connection_options(s)]
        server = grpc.aio.server(interceptors=[BearerAuth(s.api_key, metrics)] if s.api_key else [],
                                 options=options)
        pb_grpc.add_ReachcastServicer_to_server(ReachcastServicer(svc, metrics, streams), server)
        checker = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(checker, server)
        for name in ("", SERVICE_NAME):  # NOT_SERVING until warm-up, like /readyz
            await checker.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        address = _address(host, port)
        try:
            bound = server.add_insecure_port(address)
        except RuntimeError as exc:
            raise RuntimeError(f"cannot listen for gRPC on {address}: {exc}") from None
        if bound == 0:
            raise RuntimeError(f"cannot listen for gRPC on {address}")
        await server.start()
        logger.info("gRPC listening on %s", _address(host, bound))
        return cls(svc, server, checker, bound)

    def follow(self, warm_up: asyncio.Task) -> None:
        self._follower = asyncio.create_task(self._serve_when_ready(warm_up), name="reachcast-grpc-health")

    async def _serve_when_ready(self, warm_up: asyncio.Task) -> None:
        await asyncio.wait([warm_up])  # wait, not await: a failed warm-up is logged by its owner
        if self.svc.ready:
            for name in ("", SERVICE_NAME):
                await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)

    def begin_stop(self, grace_s: float = GRACE_S) -> asyncio.Task:
        """Start ``stop`` now (on SIGTERM, together with HTTP's listening sockets); later calls share it."""
        if self._stopping is None:
            self._stopping = asyncio.ensure_future(self._stop(grace_s))
        return self._stopping

    async def stop(self, grace_s: float = GRACE_S) -> None:
        """NOT_SERVING, refuse new calls, give those in flight ``grace_s`` to finish."""
        await self.begin_stop(grace_s)

    async def _stop(self, grace_s: float) -> None:
        if self._follower is not None:
            self._follower.cancel()
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)

