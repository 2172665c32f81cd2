"""Clients of ``/v1/stream``: send tracker frames, get typed forecasts back.

    async with ReachcastStream("http://127.0.0.1:8000", seed=0) as stream:
        await stream.send(0.0, {"p1": (1.0, 2.0), "p2": (3.0, 1.5)})
        forecast = await stream.recv()          # StreamForecast; raises StreamError for an error message

    with SyncReachcastStream("http://127.0.0.1:8000") as stream:   # the same, blocking
        stream.send(0.0, [("p1", 1.0, 2.0)])
        for forecast in stream: ...

An ``error`` message (a bad frame, a full queue) raises ``StreamError`` from ``recv`` and the session stays
open; the server closing the session raises ``StreamClosed`` with its code (1013 carries ``retry_after_s``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as aconnect
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection as SyncConnection
from websockets.sync.client import connect as sconnect

from clients.client import AgentForecast, ForecastOptions, parse_agent_forecasts

Json = dict[str, Any]
Agents = Mapping[str, Sequence[float]] | Sequence[tuple[str, float, float]]


class StreamError(Exception):
    """An in-band ``error`` message; the session is still open."""

    def __init__(self, message: Json) -> None:
        self.status = int(message.get("status", 0))
        self.message = message
        self.t = message.get("t")
        super().__init__(f"stream error {self.status}: {message.get('detail', 'error')}")

    @property
    def errors(self) -> list[Json]:
        return list(self.message.get("errors") or [])


class StreamClosed(Exception):
    """The server ended the session: 1008 (key), 1009 (message too big), 1013 (try later), 1001 (shutdown)."""

    def __init__(self, code: int | None, reason: str) -> None:
        self.code = code
        self.reason = reason
        found = re.match(r"Retry-After: (\d+)", reason or "")
        self.retry_after_s = int(found.group(1)) if found else None
        super().__init__(f"stream closed by the server ({code}): {reason or 'no reason given'}")


@dataclass(frozen=True)
class StreamForecast:
    t: float  # the frame this answers
    forecasts: list[AgentForecast]  # the agents of that frame with enough history
    waiting: list[str]  # the agents of that frame still gathering history
    skipped: int  # frames dropped since the previous forecast (a newer one replaced them)
    timing_ms: dict[str, float]  # queue, compute (the model call) and tick (frame in to forecast out)
    raw: Json


def ws_url(base_url: str) -> str:
    """``http(s)://host[:port]`` (or ``ws(s)://``) to the stream endpoint's URL."""
    base = base_url.rstrip("/")
    for http, ws in (("https://", "wss://"), ("http://", "ws://")):
        if base.startswith(http):
            base = ws + base[len(http):]
    return base if base.endswith("/v1/stream") else base + "/v1/stream"


def frame_message(t: float, agents: Agents) -> Json:
    items = agents.items() if isinstance(agents, Mapping) else ((i, (x, y)) for i, x, y in agents)
    return {"type": "frame", "t": float(t),
            "agents": [{"id": str(i), "x": float(p[0]), "y": float(p[1])} for i, p in items]}


def hello_message(track_timeout_s: float | None = None, **options: Any) -> Json:
    """A session's ``hello``: ``options`` are its forecast options, those of ``ForecastOptions`` (engine
    included; TypeError for another), and ``track_timeout_s`` the seconds a track may go unseen before it is
    dropped. None leaves a choice to the service."""
    hello: Json = {"type": "hello", **ForecastOptions(**options).given()}
    if track_timeout_s is not None:
        hello["track_timeout_s"] = track_timeout_s
    return hello


def parse_message(text: str | bytes) -> StreamForecast:
    """A ``forecast`` message as a ``StreamForecast``; raises ``StreamError`` for an ``error`` message."""
    message = json.loads(text)
    if message.get("type") == "error":
        raise StreamError(message)
    if message.get("type") != "forecast":
        raise StreamError({"status": 0, "detail": f"unexpected message type {message.get('type')!r}"})
    return StreamForecast(float(message["t"]), parse_agent_forecasts(message["forecasts"]),
                          list(message["waiting"]), int(message["skipped"]), dict(message["timing_ms"]), message)


def _ready(text: str | bytes) -> Json:
    message = json.loads(text)
    if message.get("type") == "error":
        raise StreamError(message)
    return message


def _headers(api_key: str | None) -> dict[str, str] | None:
    return {"Authorization": f"Bearer {api_key}"} if api_key else None


def _closed(exc: ConnectionClosed) -> StreamClosed:
    rcvd = exc.rcvd
    return StreamClosed(None if rcvd is None else rcvd.code, "" if rcvd is None else rcvd.reason)


class _Options:
    def __init__(self, base_url: str, *, api_key: str | None = None, open_timeout_s: float = 30.0,
                 track_timeout_s: float | None = None, **options: Any) -> None:
        self.url = ws_url(base_url)
        self.api_key = api_key
        self.open_timeout_s = open_timeout_s
        self.hello = hello_message(track_timeout_s, **options)
        self.ready: Json = {}
        self._ws = None


class ReachcastStream(_Options):
    """One async stream session. ``options``: the session's forecast options, those of ``ForecastOptions``
    (num_samples, num_tokens, guidance_scale, draw, engine, seed, return_tokens), sent in its hello with
    ``track_timeout_s``; ``engine="set"``, say, has the set generator draw every forecast of the session.
    ``ready`` holds the server's ready message once entered."""

    _ws: ClientConnection | None

    async def __aenter__(self) -> ReachcastStream:
        self._ws = await aconnect(self.url, additional_headers=_headers(self.api_key),
                                  open_timeout=self.open_timeout_s, max_size=None)
        try:
            await self._ws.send(json.dumps(self.hello))
            self.ready = _ready(await self._ws.recv())
        except ConnectionClosed as exc:
            await self._ws.close()
            raise _closed(exc) from None
        except BaseException:
            await self._ws.close()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        if self._ws is not None:
            await self._ws.close()

    async def send(self, t: float, agents: Agents) -> None:
        """One frame: every agent seen at time ``t`` (seconds, greater than the previous frame's)."""
        try:
            await self._conn().send(json.dumps(frame_message(t, agents)))
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    async def recv(self) -> StreamForecast:
        try:
            return parse_message(await self._conn().recv())
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    def __aiter__(self) -> ReachcastStream:
        return self

    async def __anext__(self) -> StreamForecast:
        try:
            return await self.recv()
        except StreamClosed as exc:
            if exc.code in (1000, 1001):
                raise StopAsyncIteration from None
            raise

    def _conn(self) -> ClientConnection:
        if self._ws is None:
            raise RuntimeError("use ReachcastStream as an async context manager")
        return self._ws


class SyncReachcastStream(_Options):
    """The same session, blocking (websockets' threaded client): ``send``, ``recv`` and iteration."""

    _ws: SyncConnection | None

    def __enter__(self) -> SyncReachcastStream:
        self._ws = sconnect(self.url, additional_headers=_headers(self.api_key),
                            open_timeout=self.open_timeout_s, max_size=None, legacy=True)
        try:
            self._ws.send(json.dumps(self.hello))
            self.ready = _ready(self._ws.recv())
        except ConnectionClosed as exc:
            self._ws.close()
            raise _closed(exc) from None
        except BaseException:
            self._ws.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()

    def send(self, t: float, agents: Agents) -> None:
        try:
            self._conn().send(json.dumps(frame_message(t, agents)))
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    def recv(self, timeout_s: float | None = None) -> StreamForecast:
        try:
            return parse_message(self._conn().recv(timeout=timeout_s))
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    def __iter__(self) -> Iterator[StreamForecast]:
        while True:
            try:
                yield self.recv()
            except StreamClosed as exc:
                if exc.code in (1000, 1001):
                    return
                raise

    def _conn(self) -> SyncConnection:
        if self._ws is None:
            raise RuntimeError("use SyncReachcastStream as a context manager")
        return self._ws
