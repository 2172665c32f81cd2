"""The app factory. Nothing is built at import time: ``create_app(settings)`` makes a fresh app, and its
lifespan loads the checkpoint, starts the batcher and warms the model up in the background.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI

from service.deps import bearer_auth
from service.errors import install_handlers
from service.metrics import Metrics, MetricsMiddleware
from service.middleware import BodyLimitMiddleware
from service.model_service import ModelService
from service.openapi import build_openapi
from service.routes import health, v1
from service.settings import Settings

logger = logging.getLogger("reachcast.service")
API_VERSION = "1"


def _lifespan(svc: ModelService):  # noqa: ANN202
    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        try:
            await svc.start()
        except Exception as exc:
            # A missing, corrupt or tampered checkpoint stops the server here, with the reason.
            logger.error("cannot start: %s", exc)
            raise
        warm = asyncio.create_task(_warm_up(svc), name="reachcast-warmup")
        try:
            yield
        finally:
            # uvicorn has finished the requests in flight by now; drain the queue, then stop the thread.
            await warm
            await svc.stop()

    return lifespan


async def _warm_up(svc: ModelService) -> None:
    try:
        await svc.warm_up()
    except Exception:
        logger.exception("warm-up failed; /readyz stays 503")


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new app serving ``settings`` (default: from the environment)."""
    settings = settings or Settings.from_env()
    metrics = Metrics()
    svc = ModelService(settings, metrics)
    auth = [Depends(bearer_auth(settings.api_key))] if settings.api_key else []
    app = FastAPI(title="reachcast", version=API_VERSION, lifespan=_lifespan(svc),
                  description="Human-trajectory forecasting: HAQ tokens, diffusion, reachability guidance.")
    app.state.service = svc
    app.include_router(health)
    app.include_router(v1, dependencies=auth)
    install_handlers(app)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    # Added last, so it runs first: oversized bodies never reach routing or parsing.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.openapi = lambda: build_openapi(app)  # type: ignore[method-assign]
    return app
