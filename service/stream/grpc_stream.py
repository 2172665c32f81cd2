"""The gRPC transport of a stream session: ``rpc Stream(stream StreamMessage) returns (stream StreamMessage)``.

Each ``StreamMessage.json`` is one WebSocket message, so both transports run the same ``Session``. Where the
WebSocket closes with a code, the call ends with a status: 1008 -> UNAUTHENTICATED, 1009 -> RESOURCE_EXHAUSTED,
1013 -> UNAVAILABLE with ``retry-after`` metadata, 1001 (shutdown, after the last forecasts) -> UNAVAILABLE.
A client that half-closes its side still gets the forecasts of the frames it sent, then the call ends OK.
"""

from __future__ import annotations

import asyncio
import logging
import re
from typing import Any

import grpc

from clients.proto import reachcast_pb2 as pb
from service.stream.hub import StreamHub
from service.stream.protocol import encode
from service.stream.session import Close, Session
from service.stream.ws import bearer_key

logger = logging.getLogger("reachcast.stream")
_CODES = {1008: grpc.StatusCode.UNAUTHENTICATED, 1009: grpc.StatusCode.RESOURCE_EXHAUSTED,
          1013: grpc.StatusCode.UNAVAILABLE, 1001: grpc.StatusCode.UNAVAILABLE}


class _Transport:
    """Writes (one at a time, as grpc.aio requires) and the session's end."""

    def __init__(self, context: grpc.aio.ServicerContext) -> None:
        self.context = context
        self._lock = asyncio.Lock()
        self.closed: Close | None = None
        self.done = asyncio.Event()

    async def send(self, message: dict[str, Any]) -> None:
        async with self._lock:
            if self.closed is not None:
                return
            try:
                await self.context.write(pb.StreamMessage(json=encode(message)))
            except (grpc.aio.AioRpcError, RuntimeError, asyncio.InvalidStateError):
                self.close_now(Close(1001, "the peer is gone"))

    def close_now(self, close: Close) -> None:
        if self.closed is None:
            self.closed = close
        self.done.set()

    async def close(self, close: Close) -> None:
        async with self._lock:  # after a write in progress
            self.close_now(close)


def _header_key(context: grpc.aio.ServicerContext) -> str | None:
    value = next((v for k, v in context.invocation_metadata() or () if k == "authorization"), None)
    return bearer_key(value if isinstance(value, str) else None)


async def _end(context: grpc.aio.ServicerContext, close: Close) -> None:
    metadata: tuple[tuple[str, str], ...] = ()
    retry = re.match(r"Retry-After: (\d+)", close.reason)
    if retry:
        metadata = (("retry-after", retry.group(1)),)
    await context.abort(_CODES.get(close.code, grpc.StatusCode.UNAVAILABLE), close.reason,
                        trailing_metadata=metadata)


async def _read(session: Session, context: grpc.aio.ServicerContext, transport: _Transport) -> None:
    while True:
        message = await context.read()
        if message is grpc.aio.EOF:
            await session.drain()  # the client is done sending: answer what it sent, then end OK
            transport.close_now(Close(1000, "the client closed its side"))
            return
        close = await session.receive(message.json)
        if close is not None:
            await transport.close(close)
            return


async def run_stream(hub: StreamHub, context: grpc.aio.ServicerContext) -> None:
    """Serve one Stream call until either side ends it."""
    refusal = hub.refusal()
    if refusal is not None:
        await _end(context, refusal)
        return
    transport = _Transport(context)
    session = hub.open(transport.send, transport.close, _header_key(context))
    reader = asyncio.create_task(_read(session, context, transport))
    ended = asyncio.create_task(transport.done.wait())
    try:
        await asyncio.wait({reader, ended}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (reader, ended):
            task.cancel()
        results = await asyncio.gather(reader, ended, return_exceptions=True)
        await hub.release(session)
    if isinstance(results[0], grpc.aio.AioRpcError | ConnectionError):
        return  # the client went away
    if transport.closed is not None and transport.closed.code != 1000:
        await _end(context, transport.closed)
