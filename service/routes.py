"""Thin route handlers: validate (``service.convert``), call the model service, render the response."""

from __future__ import annotations

from typing import Any

import orjson
from fastapi import APIRouter, Response

from service.batcher import CancelToken
from service.convert import decode_inputs, encode_inputs, forecast_input
from service.deps import JsonBody, LoadedService, Service
from service.forecast_json import forecast_body
from service.middleware import RequestCancel
from service.model_service import ModelService, draw_seed
from service.schemas import (
    DecodeItemOut,
    DecodeRequest,
    DecodeResponse,
    EncodeItemOut,
    EncodeRequest,
    EncodeResponse,
    ErrorM,
    ForecastRequest,
    ForecastResponse,
    ModelInfoOut,
    StatusOut,
)

health = APIRouter(tags=["health"])
v1 = APIRouter(prefix="/v1", tags=["v1"])


@health.get("/livez", response_model=StatusOut)
async def livez() -> StatusOut:
    return StatusOut(status="ok")


@health.get("/readyz", response_model=StatusOut)
async def readyz(svc: Service) -> StatusOut:
    if not svc.ready:
        raise svc.not_ready("the model is loading or warming up")
    return StatusOut(status="ready")


@health.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}})
async def metrics(svc: Service) -> Response:
    body, content_type = svc.metrics.render()
    return Response(body, media_type=content_type)


@v1.get("/model", response_model=ModelInfoOut)
async def model_info(svc: LoadedService) -> ModelInfoOut:
    return svc.info()


@v1.post("/forecast", response_model=ForecastResponse, dependencies=[JsonBody])
async def forecast(body: ForecastRequest, svc: LoadedService, cancel: RequestCancel) -> Response:
    return Response(await forecast_json(body, svc, cancel), media_type="application/json")


async def forecast_json(body: ForecastRequest, svc: ModelService, cancel: CancelToken | None = None) -> bytes:
    """The JSON body of ``POST /v1/forecast``, serialised straight from the model's arrays (service.forecast_json).
    ``cancel``: the request is dropped, not computed, once it is cancelled (its client went away)."""
    assert svc.spec is not None
    seed = draw_seed() if body.seed is None else body.seed
    result, timing = await svc.forecast(forecast_input(body, svc.spec, seed), cancel)
    spec = svc.spec
    # Every response the live-server tests get is checked against the OpenAPI schema (SchemaCheck in tests/).
    return forecast_body(model_version=spec.version, dt=spec.dt, seed=seed,
                         ids=[agent.id for agent in body.agents], result=result, return_tokens=body.return_tokens,
                         has_feasibility=spec.has_reach, queue_ms=timing.queue_ms, compute_ms=timing.compute_ms)


async def forecast_answer(body: ForecastRequest, svc: ModelService,
                          cancel: CancelToken | None = None) -> dict[str, Any]:
    """The response body of ``POST /v1/forecast`` as a dict; ``/v1/stream`` answers its ticks with this."""
    return orjson.loads(await forecast_json(body, svc, cancel))


@v1.post("/encode", response_model=EncodeResponse, dependencies=[JsonBody])
async def encode(body: EncodeRequest, svc: LoadedService, cancel: RequestCancel) -> EncodeResponse:
    assert svc.spec is not None
    results = await svc.encode(encode_inputs(body, svc.spec), cancel)
    return EncodeResponse(items=[
        EncodeItemOut(tokens=r.tokens.tolist(), reconstruction=r.reconstruction.tolist(),
                      error_m=ErrorM(ade=r.ade, fde=r.fde)) for r in results])


@v1.post("/decode", response_model=DecodeResponse, dependencies=[JsonBody])
async def decode(body: DecodeRequest, svc: LoadedService, cancel: RequestCancel) -> DecodeResponse:
    assert svc.spec is not None
    histories, tokens = decode_inputs(body, svc.spec)
    trajectories = await svc.decode(histories, tokens, cancel)
    return DecodeResponse(items=[DecodeItemOut(trajectory=t.tolist()) for t in trajectories])
