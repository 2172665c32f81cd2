"""``engine`` per request, over the real server with the shipped bundle (a policy and a set generator):
POST /v1/forecast and the stream's hello choose what draws the samples; GET /v1/model lists the choices."""

from __future__ import annotations

import json

import httpx
import pytest
from websockets.sync.client import connect

from model.forecaster import Forecaster
from service.settings import Settings
from tests.live_server import LiveServer
from tests.stream.conftest import recv, ws_url
from tests.stream.test_stream_forecasts import replay

HISTORY = [[0.0, 0.0], [0.4, 0.05], [0.8, 0.1], [1.2, 0.1], [1.6, 0.15], [2.0, 0.2]]


@pytest.fixture(scope="module")
def server():
    with LiveServer(Settings(max_wait_ms=1, max_samples=32)) as live:
        yield live


@pytest.fixture(scope="module")
def info(server):
    return httpx.get(server.url + "/v1/model", timeout=30).json()


def forecast(server, **options) -> httpx.Response:
    body = {"agents": [{"id": "a", "history": HISTORY}], "num_samples": 6, "seed": 3, **options}
    return httpx.post(server.url + "/v1/forecast", json=body, timeout=60)


def tokens(server, **options) -> list[list[int]]:
    r = forecast(server, **options)
    assert r.status_code == 200, r.text
    return r.json()["forecasts"][0]["tokens"]


def engine_error(r: httpx.Response) -> str:
    """The message of the 422's error naming ``engine`` (and that it names only that field)."""
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json"), r.text
    errors = r.json()["errors"]
    assert [e["loc"] for e in errors] == [["body", "engine"]], errors
    return errors[0]["msg"]


def test_model_lists_the_bundles_engines(info):
    shipped = Forecaster.load().info
    assert info["engines"] == list(shipped.engines) == ["policy", "set"]
    assert info["default_engine"] == shipped.default_engine == "set"
    assert info["guidable_engines"] == ["policy"]


def test_each_engine_answers_and_they_differ(server, info):
    by_engine = {engine: tokens(server, engine=engine) for engine in info["engines"]}
    assert by_engine["policy"] != by_engine["set"]
    # No engine, or null, is the default engine: the behaviour of a request that names none is unchanged.
    assert tokens(server) == tokens(server, engine=None) == by_engine[info["default_engine"]]


def test_guidance_goes_to_a_guidable_engine(server):
    # The default ("set") cannot be guided, so a guided request that names no engine gets the policy.
    assert tokens(server, guidance_scale=1.0) == tokens(server, guidance_scale=1.0, engine="policy")
    assert tokens(server, guidance_scale=1.0) != tokens(server, guidance_scale=0.0)  # the set generator's


def test_an_unknown_engine_is_a_422_naming_it(server):
    msg = engine_error(forecast(server, engine="nope"))
    assert "nope" in msg and "policy" in msg and "set" in msg


def test_guidance_on_an_engine_that_cannot_be_guided_is_a_422_naming_it(server):
    assert "cannot be guided" in engine_error(forecast(server, engine="set", guidance_scale=1.0))
    assert forecast(server, engine="set", guidance_scale=0.0).status_code == 200


def test_the_schema_lists_the_engines(server, info):
    doc = httpx.get(server.url + "/openapi.json", timeout=30).json()
    engine = doc["components"]["schemas"]["ForecastRequest"]["properties"]["engine"]
    named = [option for option in engine["anyOf"] if option.get("type") == "string"]
    assert len(named) == 1 and named[0]["enum"] == info["engines"] and {"type": "null"} in engine["anyOf"]


@pytest.mark.parametrize("engine", ["policy", "set"])
def test_stream_hello_chooses_the_engine(server, engine):
    # Every forecast of the session equals POST /v1/forecast with the same engine (replay checks each).
    options = {"num_samples": 4, "seed": 11, "engine": engine}
    out = replay(server, [round(0.4 * k, 6) for k in range(4)], lambda k, t: ["a0", "a1"], options=options)
    assert any(msg["forecasts"] for msg in out)


def test_stream_forecasts_differ_by_engine(server):
    firsts = {}
    for engine in ("policy", "set"):
        out = replay(server, [0.0, 0.4], lambda k, t: ["a0"], options={"num_samples": 4, "seed": 5, "engine": engine})
        firsts[engine] = out[-1]["forecasts"][0]["tokens"]
    assert firsts["policy"] != firsts["set"]


@pytest.mark.parametrize(("hello", "words"), [({"engine": "nope"}, "nope"),
                                              ({"engine": "set", "guidance_scale": 1.0}, "cannot be guided")])
def test_stream_hello_with_a_bad_engine_gets_an_error_naming_it(server, hello, words):
    with connect(ws_url(server), open_timeout=30) as ws:
        ws.send(json.dumps({"type": "hello", "num_samples": 2, **hello}))
        msg = recv(ws)
        assert msg["type"] == "error" and msg["status"] == 422, msg
        assert [e["loc"] for e in msg["errors"]] == [["hello", "engine"]], msg
        assert words in msg["errors"][0]["msg"]
        # The session stays open: a good hello then starts it.
        ws.send(json.dumps({"type": "hello", "num_samples": 2, "engine": "policy"}))
        assert recv(ws)["type"] == "ready"
