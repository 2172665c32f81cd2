"""``engine`` over gRPC with the shipped bundle (engines "policy" and "set"): ModelInfo lists them, Forecast and
the Stream's hello choose one and get what HTTP gets, and a bad choice is INVALID_ARGUMENT naming ``engine``."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import grpc
import httpx
import numpy as np
import pytest
from google.rpc import error_details_pb2, status_pb2

from clients.client import ReachcastClient
from clients.grpc_client import AsyncGrpcClient, GrpcApiError, GrpcClient, forecast_message
from clients.proto import reachcast_pb2_grpc as pb_grpc
from model.forecaster import DEFAULT_CHECKPOINT
from service.grpc_server import MAX_TEXT_CHARS, _clip
from service.settings import Settings
from tests.grpc.test_grpc_stream import GrpcSession
from tests.live_server import LiveServer

OPTIONS = {"num_samples": 3, "num_tokens": 2, "seed": 7}


@pytest.fixture(scope="module")
def shipped():
    """The live server (HTTP and gRPC) with the shipped bundle, a client of each protocol, and its model info."""
    settings = Settings(checkpoint=str(DEFAULT_CHECKPOINT), max_wait_ms=5)
    with LiveServer(settings, grpc_port=0) as server, ReachcastClient(server.url, retries=0) as http, \
            GrpcClient(server.grpc_target, retries=0) as rpc:
        yield SimpleNamespace(server=server, http=http, rpc=rpc, info=http.model())


def walk(i: int, n: int = 8) -> list[list[float]]:
    return [[1.2 * 0.4 * k + i, 0.3 * i * 0.4 * k] for k in range(n)]


AGENTS = [{"id": "a", "history": walk(0)}, {"id": "b", "history": walk(2, 6)}]


def tokens(result) -> list:
    return [f.tokens.tolist() for f in result.forecasts]


def test_model_info_lists_the_engines_as_http_does(shipped):
    got, info = shipped.rpc.model(), shipped.info
    assert {k: got[k] for k in ("engines", "default_engine", "guidable_engines")} == {
        "engines": ["policy", "set"], "default_engine": "set", "guidable_engines": ["policy"]}
    assert {k: info[k] for k in ("engines", "default_engine", "guidable_engines")} == {
        k: got[k] for k in ("engines", "default_engine", "guidable_engines")}


def test_each_engine_over_grpc_gives_what_http_gives(shipped):
    rpc, http, info = shipped.rpc, shipped.http, shipped.info
    answers = {}
    for engine in [*info["engines"], None]:
        over_grpc = rpc.forecast(AGENTS, engine=engine, **OPTIONS)
        over_http = http.forecast(AGENTS, engine=engine, **OPTIONS)
        assert tokens(over_grpc) == tokens(over_http), engine
        for g, h in zip(over_grpc.forecasts, over_http.forecasts, strict=True):
            np.testing.assert_allclose(g.trajectories, h.trajectories, atol=1e-9)
            np.testing.assert_allclose(g.weights, h.weights, atol=1e-12)
        answers[engine] = tokens(over_grpc)
    assert answers[None] == answers[info["default_engine"]]  # no engine: the default one
    assert answers["policy"] != answers["set"]  # the engine really is another model


def test_a_guided_request_naming_no_engine_goes_to_a_guidable_one(shipped):
    rpc, info = shipped.rpc, shipped.info
    guided = {**OPTIONS, "guidance_scale": 1.0}
    assert info["default_engine"] not in info["guidable_engines"]
    chosen = rpc.forecast(AGENTS, **guided)
    assert tokens(chosen) == tokens(rpc.forecast(AGENTS, engine=info["guidable_engines"][0], **guided))


def test_the_async_client_takes_engine(shipped):
    async def run():
        async with AsyncGrpcClient(shipped.server.grpc_target, retries=0) as client:
            return await asyncio.gather(*(client.forecast(AGENTS, engine=e, **OPTIONS) for e in ("policy", "set")))

    policy, generated = asyncio.run(asyncio.wait_for(run(), 120))
    assert tokens(policy) == tokens(shipped.rpc.forecast(AGENTS, engine="policy", **OPTIONS))
    assert tokens(generated) == tokens(shipped.rpc.forecast(AGENTS, engine="set", **OPTIONS)) != tokens(policy)


BAD_ENGINES = {"unknown engine": {"engine": "nope"}, "empty engine": {"engine": ""},
               "guidance on an engine that cannot guide": {"engine": "set", "guidance_scale": 0.5}}


@pytest.mark.parametrize("name", BAD_ENGINES)
def test_a_bad_engine_is_invalid_argument_naming_engine_as_http_does(shipped, name):
    options = {**OPTIONS, **BAD_ENGINES[name]}
    with pytest.raises(GrpcApiError) as caught:
        shipped.rpc.forecast(AGENTS, **options)
    err = caught.value
    assert err.code == grpc.StatusCode.INVALID_ARGUMENT and err.status == 422
    assert [e["field"] for e in err.errors] == ["engine"] and err.message.startswith("engine: ")
    body = {"agents": AGENTS, **options}
    answer = httpx.post(shipped.server.url + "/v1/forecast", json=body, timeout=60)
    assert answer.status_code == 422, answer.text
    assert [(e["loc"], e["msg"]) for e in answer.json()["errors"]] == [(e["loc"], e["msg"]) for e in err.errors]
    assert err.errors[0]["loc"] == ["body", "engine"]


def test_a_long_unknown_engine_is_refused_without_being_quoted_whole(shipped):
    # Quoted whole, 20 000 characters would overflow gRPC's metadata limit and reach the client as another error.
    with pytest.raises(GrpcApiError) as caught:
        shipped.rpc.forecast(AGENTS, engine="x" * 20_000, **OPTIONS)
    err = caught.value
    assert err.code == grpc.StatusCode.INVALID_ARGUMENT and [e["field"] for e in err.errors] == ["engine"]
    assert "64 characters" in err.errors[0]["msg"] and len(err.message) < MAX_TEXT_CHARS


def test_status_texts_are_cut_to_fit_the_metadata():
    assert _clip("y" * 5) == "y" * 5
    cut = _clip("y" * 20_000)
    assert len(cut) == MAX_TEXT_CHARS and cut.endswith("\u2026")


def test_the_wire_names_engine_in_the_bad_request_details(shipped):
    """As a client in another language sees it, with a bare stub."""
    with grpc.insecure_channel(shipped.server.grpc_target) as channel:
        with pytest.raises(grpc.RpcError) as caught:
            pb_grpc.ReachcastStub(channel).Forecast(forecast_message(AGENTS, engine="nope", num_samples=2),
                                                    timeout=60)
    err = caught.value
    metadata = dict(err.trailing_metadata())
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and metadata["reachcast-field"] == "engine"
    status = status_pb2.Status.FromString(metadata["grpc-status-details-bin"])
    bad = error_details_pb2.BadRequest()
    assert any(d.Unpack(bad) for d in status.details if d.Is(bad.DESCRIPTOR))
    assert [v.field for v in bad.field_violations] == ["engine"]
    assert "policy" in bad.field_violations[0].description  # it says which engines there are


def stream_last_forecast(target: str, hello: dict, frames: list[tuple[float, dict]]) -> dict:
    """Every frame through a gRPC Stream session in lockstep; the last frame's forecast message."""
    session = GrpcSession(target)
    try:
        session.send({"type": "hello", **hello})
        ready = session.recv()
        assert ready["type"] == "ready", ready
        for t, agents in frames:
            session.send({"type": "frame", "t": t, "agents": [{"id": i, "x": x, "y": y}
                                                               for i, (x, y) in agents.items()]})
            message = session.recv()
            assert message["type"] == "forecast" and message["t"] == t, message
        return message
    finally:
        session.close()


@pytest.mark.parametrize("engine", ["policy", "set"])
def test_the_stream_hello_engine_draws_every_forecast_of_the_session(shipped, engine):
    http, dt = shipped.http, shipped.info["dt"]
    frames = [(round(dt * k, 6), {"a": tuple(point)}) for k, point in enumerate(walk(0))]
    hello = {"num_samples": 3, "num_tokens": 2, "seed": 5, "engine": engine}
    streamed = stream_last_forecast(shipped.server.grpc_target, hello, frames)
    history = {"id": "a", "history": [list(agents["a"]) for _, agents in frames],
               "timestamps": [t for t, _ in frames]}
    posted = http.forecast([history], **hello)
    assert [f["tokens"] for f in streamed["forecasts"]] == tokens(posted)
    other = "set" if engine == "policy" else "policy"
    assert tokens(posted) != tokens(http.forecast([history], **{**hello, "engine": other}))


@pytest.mark.parametrize("name", BAD_ENGINES)
def test_a_bad_hello_engine_is_an_in_band_error_naming_it(shipped, name):
    session = GrpcSession(shipped.server.grpc_target)
    try:
        session.send({"type": "hello", "num_samples": 2, **BAD_ENGINES[name]})
        error = session.recv()
        assert error["type"] == "error" and error["status"] == 422, error
        assert [e["loc"] for e in error["errors"]] == [["hello", "engine"]]
        session.send({"type": "hello", "num_samples": 2, "engine": "policy"})  # the session is still open
        assert session.recv()["type"] == "ready"
    finally:
        session.close()
