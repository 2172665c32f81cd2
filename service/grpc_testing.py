"""A live HTTP + gRPC server for tests and benchmarks: ``LiveServer`` whose app also serves gRPC.

    with LiveDualServer(Settings(checkpoint=path)) as server:
        httpx.get(server.url + "/readyz"); grpc.insecure_channel(server.grpc_target)

HTTP binds as ``LiveServer`` does; gRPC binds 127.0.0.1 on ``grpc_port`` (default 0: a free port chosen by the
OS), known once the server is ready.
"""

from __future__ import annotations

from service.app import create_app
from service.settings import Settings
from service.testing import LiveServer


class LiveDualServer(LiveServer):
    def __init__(self, settings: Settings, *, grpc_port: int = 0, **kwargs: float) -> None:
        super().__init__(settings, **kwargs)
        # Swap in an app that also serves gRPC; uvicorn only loads ``config.app`` when the server starts.
        self.app = create_app(settings, grpc_port=grpc_port, grpc_host="127.0.0.1")
        self.server.config.app = self.app

    @property
    def grpc_port(self) -> int:
        port = self.app.state.grpc_port
        if port is None:
            raise RuntimeError("the gRPC server is not started")
        return port

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"
