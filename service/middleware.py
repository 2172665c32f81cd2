"""ASGI middleware around every HTTP request: the body limit and deadline, and the disconnect watch.

``BodyLimitMiddleware`` buffers the whole body (it is at most ``max_bytes``) before any parsing and replays
it to the app, so that an oversized body is refused with 413 whether or not it announced its length: a
Content-Length above the limit is refused before a byte is read, and a chunked body is counted as it
streams in. The body must also arrive by the request's deadline (``REACHCAST_CLIENT_TIMEOUT_S`` from the
first byte of the request, set by ``service.http_server``; from the start of the ASGI call when another
server runs the app); a trickled body is answered 408 and the connection is closed.

``DisconnectMiddleware`` gives each request a ``CancelToken`` (``request.state.cancel``) and, once the app
has read the whole body, watches the ASGI receive channel: ``http.disconnect`` before the answer cancels
the token with reason ``disconnected``, and the batcher drops the request's work if it has not started.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Annotated

from fastapi import Depends
from starlette.datastructures import Headers
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.batcher import CancelToken
from service.errors import problem_response

# scope["extensions"] key: the loop time by which the whole request (head and body) must have arrived.
DEADLINE_KEY = "reachcast.request_deadline"
CANCEL_STATE = "cancel"  # scope["state"] key of the request's CancelToken


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_bytes: int, client_timeout_s: float,
                 on_timeout: Callable[[str], None] = lambda _: None,
                 on_gone: Callable[[], None] = lambda: None) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.client_timeout_s = client_timeout_s
        self.on_timeout = on_timeout
        self.on_gone = on_gone  # the client left before its body was read: a request dropped uncomputed

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = Headers(scope=scope).get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                await problem_response(400, "invalid Content-Length header")(scope, receive, send)
                return
            if int(length) > self.max_bytes:
                await self._too_large(scope, receive, send)
                return
        loop = asyncio.get_running_loop()
        deadline = scope.get("extensions", {}).get(DEADLINE_KEY) or loop.time() + self.client_timeout_s
        try:
            async with asyncio.timeout_at(deadline):
                body = await self._read(receive)
        except TimeoutError:
            self.on_timeout("body")
            await self._too_slow(scope, receive, send)
            return
        except _TooLarge:
            await self._too_large(scope, receive, send)
            return
        if body is None:  # the client left; nobody is there to answer
            self.on_gone()
            return
        await self.app(scope, _replay(body, receive), send)

    async def _read(self, receive: Receive) -> bytes | None:
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                raise _TooLarge
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send) -> None:
        detail = f"request body is larger than max_body_bytes={self.max_bytes}"
        await problem_response(413, detail, kind="body-too-large")(scope, receive, send)

    async def _too_slow(self, scope: Scope, receive: Receive, send: Send) -> None:
        detail = f"the request did not arrive within client_timeout_s={self.client_timeout_s:g} s"
        # Connection: close, since the rest of the body may still be on its way.
        await problem_response(408, detail, headers={"Connection": "close"}, kind="request-timeout")(
            scope, receive, send)


class _TooLarge(Exception):
    pass


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()  # later calls wait for the disconnect, as the original would

    return replay


class DisconnectMiddleware:
    """Cancels the request's ``CancelToken`` when its client disconnects before the answer is complete."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        token = CancelToken()
        scope.setdefault("state", {})[CANCEL_STATE] = token
        gone = asyncio.Event()
        watcher: asyncio.Task | None = None

        async def watch() -> None:
            # The app has its whole body: the next message on the channel can only be the disconnect.
            while (await receive())["type"] != "http.disconnect":
                pass
            gone.set()
            token.cancel("disconnected")

        async def app_receive() -> Message:
            nonlocal watcher
            if watcher is not None:  # the watcher owns the channel now; the app hears the disconnect from it
                await gone.wait()
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request" and not message.get("more_body", False):
                watcher = asyncio.create_task(watch(), name="reachcast-disconnect-watch")
            return message

        async def app_send(message: Message) -> None:
            if message["type"] == "http.response.start" and watcher is not None:
                watcher.cancel()  # answering now: a later disconnect is an ordinary close
            await send(message)

        try:
            await self.app(scope, app_receive, app_send)
        finally:
            if watcher is not None:
                watcher.cancel()


# async: FastAPI runs a plain-def dependency on its thread pool, two thread hops per request (service.deps).
async def cancel_token(request: Request) -> CancelToken | None:
    """The request's ``CancelToken`` (None when the app runs without ``DisconnectMiddleware``)."""
    return getattr(request.state, CANCEL_STATE, None)


RequestCancel = Annotated[CancelToken | None, Depends(cancel_token)]  # for route signatures
