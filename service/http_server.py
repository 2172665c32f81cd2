"""The HTTP server: uvicorn with its h11 protocol, plus the slow-client and connection bounds uvicorn lacks.

uvicorn cuts idle keep-alive connections (``timeout_keep_alive``) and caps a request head at 16 KiB, but it
sets no deadline on a head or body that trickles in, and its ``limit_concurrency`` answers plain text. So
``build_server`` runs uvicorn with ``ReachcastProtocol``, a small subclass of its ``H11Protocol``:

- Head deadline: from a connection's first moment (or the first byte of a later request on it) the whole
  request must arrive within ``client_timeout_s``. A head still incomplete then is answered 408 with a
  problem document and closed; a new connection that never sent a byte is closed. The deadline goes into
  ``scope["extensions"]`` and ``service.middleware.BodyLimitMiddleware`` holds the body to the same one.
- Connection bound: a connection accepted while ``max_connections`` are already open answers its request
  503 (problem document, Retry-After, Connection: close); the slow-client deadline bounds how long any
  connection can sit without a request.

``ReachcastServer`` stops accepting as soon as SIGTERM/SIGINT arrives (uvicorn notices the signal on its
next tick); requests in flight still finish within ``timeout_graceful_shutdown``.
"""

from __future__ import annotations

import asyncio
import functools
import socket
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.errors import problem_response
from service.middleware import DEADLINE_KEY
from service.settings import Settings


@dataclass
class ConnectionPolicy:
    """What ``ReachcastProtocol`` enforces, and where it reports (the app's metrics)."""

    client_timeout_s: float
    max_connections: int
    retry_after_s: int
    on_timeout: Callable[[str], None] = lambda _: None  # phase: "headers" or "idle"
    on_refused: Callable[[], None] = lambda: None
    over_limit_app: Any = field(init=False)

    def __post_init__(self) -> None:
        detail = f"{self.max_connections} connections are open (max_connections); retry later"
        headers = {"Retry-After": str(self.retry_after_s), "Connection": "close"}
        self.over_limit_app = problem_response(503, detail, headers=headers, kind="overloaded")

    def timeout_bytes(self) -> bytes:
        detail = f"the request did not arrive within client_timeout_s={self.client_timeout_s:g} s"
        return bytes(problem_response(408, detail, kind="request-timeout").body)


class ReachcastProtocol(H11Protocol):
    """uvicorn's h11 protocol with a request-head deadline and a bound on open connections."""

    def __init__(self, *args: Any, policy: ConnectionPolicy, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._policy = policy
        self._awaiting_head = True  # between requests: the next bytes start a new request head
        self._head_bytes = False  # a byte of the awaited head has arrived
        self._deadline: float | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._seen_scope: Any = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self._policy.max_connections:
            self.app = self._over_limit  # decided at accept: the first max_connections are served
        self._arm()  # also covers a connection that never sends anything

    def data_received(self, data: bytes) -> None:
        if self._awaiting_head and data:
            self._head_bytes = True
            if self._timer is None:
                self._arm()
        super().data_received(data)

    def handle_events(self) -> None:
        super().handle_events()
        if self.scope is not None and self.scope is not self._seen_scope:  # a new head was parsed
            self._seen_scope = self.scope
            self.scope.setdefault("extensions", {})[DEADLINE_KEY] = self._deadline or self._new_deadline()
            self._awaiting_head = self._head_bytes = False
            self._disarm()

    def on_response_complete(self) -> None:
        # Before super(): it may parse a pipelined head at once, and that head must not be re-armed.
        self._awaiting_head, self._head_bytes = True, False
        self._disarm()
        super().on_response_complete()  # arms uvicorn's keep-alive timer for the idle wait

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    async def _over_limit(self, scope: Any, receive: Any, send: Any) -> None:
        self._policy.on_refused()
        await self._policy.over_limit_app(scope, receive, send)

    def _new_deadline(self) -> float:
        return self.loop.time() + self._policy.client_timeout_s

    def _arm(self) -> None:
        self._disarm()
        self._deadline = self._new_deadline()
        self._timer = self.loop.call_at(self._deadline, self._head_timeout)

    def _disarm(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer, self._deadline = None, None

    def _head_timeout(self) -> None:
        self._timer = None
        if self.transport.is_closing() or not self._awaiting_head:
            return
        if not self._head_bytes:
            self._policy.on_timeout("idle")  # a connection that never sent a byte: just close it
        else:
            self._policy.on_timeout("headers")
            self._send_408()
        self.transport.close()

    def _send_408(self) -> None:
        body = self._policy.timeout_bytes()
        headers = [(b"content-type", b"application/problem+json"), (b"content-length", str(len(body)).encode()),
                   (b"connection", b"close")]
        try:
            for event in (h11.Response(status_code=408, headers=headers, reason=b"Request Timeout"),
                          h11.Data(data=body), h11.EndOfMessage()):
                self.transport.write(self.conn.send(event))
        except h11.LocalProtocolError:
            pass  # h11 cannot answer in this state (a broken head): closing is all that is left


class ReachcastServer(uvicorn.Server):
    """``uvicorn.Server`` that closes its listening sockets the moment a stop signal arrives."""

    def __init__(self, config: uvicorn.Config) -> None:
        super().__init__(config)
        self._loop: asyncio.AbstractEventLoop | None = None
        self.on_stop_accepting: list[Callable[[], None]] = []  # more front ends to stop (gRPC)
        # Awaited before uvicorn's own shutdown, which would close every WebSocket at once with 1012:
        # the app's stream sessions answer their frames in flight and close with 1001 first.
        self.before_shutdown: list[Callable[[], Awaitable[None]]] = []

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        self._loop = asyncio.get_running_loop()
        await super().startup(sockets=sockets)

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        for hook in self.before_shutdown:
            await hook()
        await super().shutdown(sockets=sockets)

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        super().handle_exit(sig, frame)
        if self._loop is not None and not self._loop.is_closed():
            # The signal handler runs between two bytecodes of the loop's thread: schedule, do not act here.
            self._loop.call_soon_threadsafe(self.stop_accepting)

    def stop_accepting(self) -> None:
        """Close the listening sockets now (uvicorn's shutdown would do it on its next tick)."""
        for server in getattr(self, "servers", []):
            server.close()
        for hook in self.on_stop_accepting:
            hook()


def build_server(app: Any, settings: Settings, **uvicorn_options: Any) -> ReachcastServer:
    """A server for ``app`` with the slow-client and connection bounds of ``settings``; ``uvicorn_options``
    go to ``uvicorn.Config`` (host, port, log_level, timeout_graceful_shutdown, ...). Timeouts and refused
    connections are counted in the metrics of the app the server runs (``config.app``, looked up when they
    happen, since a caller may swap the app before the server starts)."""
    policy = ConnectionPolicy(settings.client_timeout_s, settings.max_connections, settings.retry_after_s)
    protocol = functools.partial(ReachcastProtocol, policy=policy)
    config = uvicorn.Config(app, http=protocol, access_log=False, **uvicorn_options)  # type: ignore[arg-type]

    def state(name: str) -> Any:  # looked up when used: a caller may swap config.app before the server starts
        return getattr(getattr(config.app, "state", None), name, None)

    def on_timeout(phase: str) -> None:
        if (service := state("service")) is not None:
            service.metrics.client_timeouts.labels(phase).inc()

    def on_refused() -> None:
        if (service := state("service")) is not None:
            service.metrics.connections_refused.inc()

    async def close_streams() -> None:
        if (streams := state("streams")) is not None:  # service.stream.hub.StreamHub
            await streams.close_all()

    policy.on_timeout, policy.on_refused = on_timeout, on_refused
    server = ReachcastServer(config)
    server.before_shutdown.append(close_streams)
    return server
