"""The app factory. Nothing is built at import time: ``create_app(settings)`` makes a fresh app, and its
lifespan loads the checkpoint, starts the batcher and warms the model up in the background.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI

from service.demo import router as demo_router
from service.deps import bearer_auth
from service.docs_pages import DocsPolicyMiddleware, docs_app
from service.errors import install_handlers
from service.metrics import Metrics, MetricsMiddleware
from service.middleware import BodyLimitMiddleware, DisconnectMiddleware
from service.model_service import ModelService
from service.openapi import build_openapi
from service.routes import health, v1
from service.settings import Settings
from service.stream.hub import StreamHub
from service.stream.ws import router as stream_router

logger = logging.getLogger("reachcast.service")
API_VERSION = "1"


def _lifespan(svc: ModelService, grpc_host: str, grpc_port: int | None):  # noqa: ANN202
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            await svc.start()
            frontend = await _start_grpc(svc, grpc_host, grpc_port, app.state.streams)
        except Exception as exc:
            # A missing, corrupt or tampered checkpoint (or a gRPC port in use) stops the server here.
            logger.error("cannot start: %s", exc)
            await svc.stop()
            raise
        app.state.grpc_port = None if frontend is None else frontend.port
        app.state.grpc_frontend = frontend  # the serve runner stops it accepting on SIGTERM
        warm = asyncio.create_task(_warm_up(svc), name="reachcast-warmup")
        if frontend is not None:
            frontend.follow(warm)
        try:
            yield
        finally:
            # uvicorn has finished the HTTP requests in flight by now; gRPC's get their grace period, and
            # only then is the queue drained and the model thread stopped (both protocols use them).
            try:
                if frontend is not None:
                    await frontend.stop()
            finally:
                await warm
                await svc.stop()

    return lifespan


async def _start_grpc(svc: ModelService, host: str, port: int | None, streams: StreamHub):  # noqa: ANN202
    if port is None:
        return None
    from service.grpc_server import GrpcFrontend  # imported here: HTTP-only serving never loads grpc

    return await GrpcFrontend.start(svc, host, port, streams)


async def _warm_up(svc: ModelService) -> None:
    try:
        await svc.warm_up()
    except Exception:
        logger.exception("warm-up failed; /readyz stays 503")


def create_app(settings: Settings | None = None, *, grpc_port: int | None = None,
               grpc_host: str = "127.0.0.1") -> FastAPI:
    """A new app serving ``settings`` (default: from the environment). With ``grpc_port`` (0: any free port,
    found in ``app.state.grpc_port`` once started) its lifespan also serves the gRPC API on the same
    ModelService, so both protocols share one Forecaster and one micro-batcher."""
    settings = settings or Settings.from_env()
    metrics = Metrics()
    svc = ModelService(settings, metrics)
    auth = [Depends(bearer_auth(settings.api_key))] if settings.api_key else []
    app = docs_app(title="reachcast", version=API_VERSION, lifespan=_lifespan(svc, grpc_host, grpc_port),
                   description="Human-trajectory forecasting: HAQ tokens, diffusion, reachability guidance.")
    app.state.service = svc
    app.state.grpc_port = None
    app.state.grpc_frontend = None
    app.include_router(health)
    app.include_router(v1, dependencies=auth)
    app.include_router(stream_router)  # checks its key itself: in the header or in hello
    app.include_router(demo_router)  # open, like /docs: the page asks for the key when the service has one
    app.state.streams = StreamHub(svc)
    install_handlers(app)
    app.add_middleware(DisconnectMiddleware)  # innermost: it watches the channel once the body is read
    app.add_middleware(DocsPolicyMiddleware)  # /docs and /redoc load nothing from elsewhere
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    # Added last, so it runs first: oversized or slow bodies never reach routing or parsing.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes,
                       client_timeout_s=settings.client_timeout_s,
                       on_timeout=lambda phase: metrics.client_timeouts.labels(phase).inc(),
                       on_gone=metrics.cancelled.labels("disconnected").inc)
    app.openapi = lambda: build_openapi(app)  # type: ignore[method-assign]
    return app
