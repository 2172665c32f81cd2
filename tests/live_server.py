"""TEST-ONLY: the app in uvicorn on a background thread, real sockets on 127.0.0.1, for the tests.

- ``LiveServer(settings)``: bound to a free port chosen by the OS (no race between picking and binding); with
  ``grpc_port`` (0: any free port) the same app also serves gRPC. Every JSON response it sends is checked
  against the app's own ``/openapi.json`` (``SchemaCheck``): one that does not match becomes a 500 naming the
  mismatch, so the test that got it fails.

    with LiveServer(Settings(checkpoint=path), grpc_port=0) as server:
        httpx.get(server.url + "/readyz"); grpc.insecure_channel(server.grpc_target)
"""

from __future__ import annotations

import json
import socket
import threading
from typing import Any

from fastapi import FastAPI
from starlette.types import Message, Receive, Scope, Send

from service.app import create_app
from service.errors import PROBLEM_JSON
from service.http_server import build_server
from service.metrics import route_template
from service.settings import Settings
from tests.serve_process import wait_ready

JSON_TYPES = ("application/json", PROBLEM_JSON)


class SchemaCheck:
    """ASGI wrapper: a JSON response must match the OpenAPI schema of its operation, status and media type.

    Responses of paths the document does not describe (``/openapi.json``) are checked only when they are
    problem documents. ``violations`` keeps every mismatch seen.
    """

    def __init__(self, app: FastAPI) -> None:
        self.app = app
        self.state = app.state  # what build_server looks up on the app it runs (metrics, stream hub)
        self.violations: list[str] = []
        self._validators: dict[tuple, Any] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start: dict[str, Any] = {}
        body = bytearray()

        async def checked_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                start.update(message)
                return
            if message["type"] != "http.response.body":
                await send(message)
                return
            body.extend(message.get("body", b""))
            if message.get("more_body"):
                return
            problem = self._mismatch(scope, start["status"], dict(start.get("headers", [])), bytes(body))
            if problem is None:
                await send(start)
                await send({"type": "http.response.body", "body": bytes(body)})
                return
            self.violations.append(problem)
            payload = json.dumps({"type": "about:blank", "title": "Internal Server Error", "status": 500,
                                  "detail": f"SchemaCheck: {problem}"}).encode()
            await send({"type": "http.response.start", "status": 500,
                        "headers": [(b"content-type", PROBLEM_JSON.encode())]})
            await send({"type": "http.response.body", "body": payload})

        await self.app(scope, receive, checked_send)

    def _mismatch(self, scope: Scope, status: int, headers: dict[bytes, bytes], body: bytes) -> str | None:
        media = headers.get(b"content-type", b"").decode().split(";")[0].strip()
        if media not in JSON_TYPES or not body:
            return None
        where = f"{scope['method']} {scope['path']} -> {status}"
        validator = self._validator(route_template(scope), scope["method"].lower(), str(status), media)
        if isinstance(validator, str):
            return f"{where}: {validator}"
        if validator is None:
            return None
        error = next(iter(validator.iter_errors(json.loads(body))), None)
        if error is None:
            return None
        return f"{where}: at {list(error.absolute_path)}: {error.message[:300]}"

    def _validator(self, path: str | None, method: str, status: str, media: str) -> Any:
        """A jsonschema validator, None (nothing to check) or a string saying what is undocumented."""
        key = (path, method, status, media)
        if key not in self._validators:
            self._validators[key] = self._build(*key)
        return self._validators[key]

    def _build(self, path: str | None, method: str, status: str, media: str) -> Any:
        from jsonschema import Draft202012Validator  # a dev dependency: imported only when checking

        doc = self.app.openapi()
        op = doc["paths"].get(path, {}).get(method) if path else None
        if op is None:
            schema: Any = {"$ref": "#/components/schemas/Problem"} if media == PROBLEM_JSON else None
        else:
            response = op["responses"].get(status) or op["responses"].get("default")
            if response is None:
                return f"status {status} is not documented"
            if media not in response.get("content", {}):
                return f"{media} is not documented for status {status}"
            schema = response["content"][media].get("schema", {})
        if schema is None:
            return None
        return Draft202012Validator({**schema, "components": doc.get("components", {})})


class LiveServer:
    def __init__(self, settings: Settings, *, grpc_port: int | None = None, ready_timeout_s: float = 120.0,
                 graceful_s: float = 10.0) -> None:
        self.settings = settings
        self.ready_timeout_s = ready_timeout_s
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.bind(("127.0.0.1", 0))
        self.port = self._sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.app = create_app(settings, grpc_port=grpc_port, grpc_host="127.0.0.1")
        self.schema_check = SchemaCheck(self.app)
        self.server = build_server(self.schema_check, settings, log_level="warning",
                                   timeout_graceful_shutdown=graceful_s, lifespan="on")
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self._sock]},
                                        name=f"reachcast-live-{self.port}", daemon=True)

    @property
    def grpc_port(self) -> int:
        port = self.app.state.grpc_port
        if port is None:
            raise RuntimeError("the gRPC server is not started (give grpc_port)")
        return port

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def start(self) -> LiveServer:
        self._thread.start()
        try:
            wait_ready(self.url, self.ready_timeout_s, self._thread.is_alive,
                        "the server stopped during startup (see its log)")
        except TimeoutError:
            self.stop()
            raise
        return self

    def stop(self, timeout_s: float = 30.0) -> None:
        """Like SIGTERM: stop accepting, let requests in flight finish, run the lifespan shutdown."""
        self.server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self._sock.close()

    def __enter__(self) -> LiveServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
