"""Property-based fuzzing of request validation on the live server and real model: random JSON bodies
(arbitrary, and shaped like real requests with hostile values) never give a 5xx; every 4xx is a problem
document; a 200 answers every agent. Bounded for CI (a few hundred requests, no deadline).
tests/service/test_schemathesis.py fuzzes from the OpenAPI document; this one ignores the schema.
"""

from __future__ import annotations

import json
import os

import httpx
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from service.settings import Settings
from tests.live_server import LiveServer

EXAMPLES = int(os.environ.get("REACHCAST_FUZZ_EXAMPLES", "120"))
CI = settings(max_examples=EXAMPLES, deadline=None, derandomize="REACHCAST_FUZZ_EXAMPLES" not in os.environ,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                     HealthCheck.data_too_large])

odd_floats = st.sampled_from([0.0, -0.0, 1e-320, 1e6, 1e6 + 1, -1e6, 1e10, 1e308, -1e308, 2.0**53 + 1])
numbers = st.one_of(st.integers(-2**70, 2**70), st.floats(allow_nan=True, allow_infinity=True), odd_floats,
                    st.integers(-3, 70))
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=8))
json_values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                            st.dictionaries(st.text(max_size=6), inner, max_size=5)),
                           max_leaves=25)
coord = st.one_of(st.floats(-50, 50), st.floats(-50, 50), odd_floats, scalars)
point = st.one_of(st.lists(coord, min_size=2, max_size=2), st.lists(coord, max_size=3), scalars)
good_point = st.lists(st.floats(-20, 20), min_size=2, max_size=2)
history = st.one_of(st.lists(point, min_size=0, max_size=12), st.lists(good_point, min_size=1, max_size=12))
timestamps = st.one_of(st.none(), st.lists(st.one_of(st.floats(-1e11, 1e11), numbers), max_size=12),
                       st.lists(st.floats(0, 10), min_size=2, max_size=12).map(sorted), json_values)


@st.composite
def agents(draw) -> dict:
    agent: dict = {}
    if draw(st.integers(0, 9)):
        agent["id"] = draw(st.one_of(st.text(max_size=4), st.sampled_from(["a", "b", "a"]), scalars))
    if draw(st.integers(0, 9)):
        agent["history"] = draw(history)
    for key, strategy in (("timestamps", timestamps), ("context", json_values), ("extra", json_values)):
        if draw(st.integers(0, 4)) == 0:
            agent[key] = draw(strategy)
    return agent


@st.composite
def forecast_bodies(draw) -> dict:
    body = {"agents": draw(st.one_of(st.lists(agents(), min_size=0, max_size=5), json_values))}
    options = {"num_samples": numbers, "num_tokens": st.one_of(st.none(), numbers), "seed": st.one_of(
        st.none(), numbers), "guidance_scale": st.one_of(st.none(), numbers), "return_tokens": scalars}
    for key, strategy in options.items():
        if draw(st.booleans()):
            body[key] = draw(strategy)
    if draw(st.integers(0, 9)) == 0:
        body[draw(st.text(max_size=8))] = draw(json_values)
    return body


@st.composite
def near_valid_bodies(draw) -> dict:
    """A valid request, then sometimes one field swapped for a hostile value: reaches the model often."""
    n = draw(st.integers(1, 4))
    steps = draw(st.integers(2, 10))
    tracks = [draw(st.lists(good_point, min_size=steps, max_size=steps)) for _ in range(n)]
    body: dict = {"agents": [{"id": str(i), "history": t} for i, t in enumerate(tracks)],
                  "num_samples": draw(st.integers(1, 4)), "num_tokens": draw(st.one_of(st.none(), st.integers(1, 6))),
                  "seed": draw(st.one_of(st.none(), st.integers(-2**63, 2**64))),
                  "guidance_scale": draw(st.one_of(st.none(), st.floats(0, 5), st.floats(0, 1e308)))}
    if draw(st.booleans()):
        times = sorted(draw(st.lists(st.floats(0, 1e4), min_size=steps, max_size=steps, unique=True)))
        body["agents"][0]["timestamps"] = times
    if draw(st.booleans()):
        key = draw(st.sampled_from([*body, "agents.0.history", "agents.0.id"]))
        value = draw(st.one_of(numbers, scalars, json_values))
        if key.startswith("agents.0."):
            body["agents"][0][key.split(".")[-1]] = value
        else:
            body[key] = value
    return body


@pytest.fixture(scope="module")
def http(tiny_checkpoint):
    # Small limits: a body that happens to be valid costs one small model call, not a large one.
    settings_ = Settings(checkpoint=str(tiny_checkpoint), max_agents=4, max_samples=4, max_encode_tokens=4,
                         max_body_bytes=64 * 1024, max_wait_ms=0)
    with LiveServer(settings_) as live, httpx.Client(base_url=live.url, timeout=60) as client:
        yield client


def _send(http: httpx.Client, path: str, body: object, raw: bool = False) -> httpx.Response:
    # json.dumps writes NaN and Infinity literals, as a careless client would.
    content = body if raw else json.dumps(body).encode("utf-8", "surrogatepass")
    r = http.post(path, content=content, headers={"content-type": "application/json"})
    assert r.status_code < 500, (r.status_code, content[:300], r.text[:300])
    event(f"{path} {r.status_code}")  # --hypothesis-show-statistics: how many reached the model
    if r.status_code >= 400:
        assert r.headers["content-type"].startswith("application/problem+json"), r.text[:300]
        assert r.json()["status"] == r.status_code
    return r


@CI
@given(body=st.one_of(near_valid_bodies(), forecast_bodies(), json_values))
def test_random_forecast_bodies_never_give_5xx(http, body):
    r = _send(http, "/v1/forecast", body)
    if r.status_code == 200:
        assert len(r.json()["forecasts"]) == len(body["agents"])


@settings(CI, max_examples=max(EXAMPLES // 2, 1))  # raw bytes rarely get past the JSON parser
@given(blob=st.binary(max_size=300))
def test_random_bytes_never_give_5xx(http, blob):
    _send(http, "/v1/forecast", blob, raw=True)


@CI
@given(path=st.sampled_from(["/v1/encode", "/v1/decode"]), items=st.lists(st.fixed_dictionaries(
    {"history": history}, optional={"future": history, "tokens": st.lists(numbers, max_size=6),
                                    "neighbors": json_values, "context": json_values}), max_size=4))
def test_random_encode_and_decode_bodies_never_give_5xx(http, path, items):
    _send(http, path, {"items": items})
