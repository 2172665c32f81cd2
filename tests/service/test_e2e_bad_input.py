"""Every bad-input case of API.md, over HTTP against the real server: a 4xx problem naming the field."""

import json

import httpx
import pytest

from service.settings import Settings
from tests.live_server import LiveServer

PROBLEM = "application/problem+json"
MAX_AGENTS, MAX_SAMPLES, MAX_DRAW, MAX_BODY = 4, 8, 16, 20_000


@pytest.fixture(scope="module")
def http(tiny_checkpoint):
    settings = Settings(checkpoint=str(tiny_checkpoint), max_agents=MAX_AGENTS, max_samples=MAX_SAMPLES,
                        max_draw=MAX_DRAW, max_body_bytes=MAX_BODY, max_wait_ms=1)
    with LiveServer(settings) as live, httpx.Client(base_url=live.url, timeout=60) as client:
        yield client


@pytest.fixture(scope="module")
def info(http):
    return http.get("/v1/model").json()


def hist(n=8):
    return [[0.4 * i, 0.1 * i] for i in range(n)]


def fc(**over):
    body = {"agents": [{"id": "a", "history": hist()}], "num_samples": 2, "seed": 0}
    body.update(over)
    return body


def check(r, status, loc_part=None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status and body["type"] and body["title"] and body["detail"]
    if loc_part is not None:
        flat = [tuple(e["loc"]) for e in body["errors"]]
        assert any(tuple(loc_part) == loc[: len(loc_part)] for loc in flat), (loc_part, flat)
    return body


def raw(http, path, text):
    return http.post(path, content=text.encode(), headers={"content-type": "application/json"})


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_numbers(http, number):
    text = json.dumps(fc()).replace("[0.0, 0.0]", f"[{number}, 0.0]", 1)
    assert number in text
    check(raw(http, "/v1/forecast", text), 422, ["body", "agents", 0, "history", 0, 0])


def test_coordinates_above_1e6(http):
    body = fc(agents=[{"id": "a", "history": [[0, 0], [1e6 + 1, 0]]}])
    check(http.post("/v1/forecast", json=body), 422, ["body", "agents", 0, "history", 1, 0])
    enc = {"items": [{"history": hist(), "future": [[-2e6, 0]] * 4}]}
    check(http.post("/v1/encode", json=enc), 422, ["body", "items", 0, "future", 0, 0])


def test_short_history(http, info):
    short = hist(info["min_history"] - 1)
    check(http.post("/v1/forecast", json=fc(agents=[{"id": "a", "history": short}])), 422,
          ["body", "agents", 0, "history"])
    check(http.post("/v1/decode", json={"items": [{"history": short, "tokens": [0]}]}), 422,
          ["body", "items", 0, "history"])
    future = hist(info["chunk_steps"])
    check(http.post("/v1/encode", json={"items": [{"history": short, "future": future}]}), 422,
          ["body", "items", 0, "history"])


@pytest.mark.parametrize("stamps", [[0.0, 0.4], [0.0, 0.4, 0.8, 0.8, 1.2, 1.6, 2.0, 2.4],
                                    [0.0, 0.4, 0.8, 0.4, 1.2, 1.6, 2.0, 2.4]])
def test_bad_timestamps(http, stamps):
    body = fc(agents=[{"id": "a", "history": hist(), "timestamps": stamps}])
    check(http.post("/v1/forecast", json=body), 422, ["body", "agents", 0, "timestamps"])


def test_timestamps_spanning_too_little(http, info):
    body = fc(agents=[{"id": "a", "history": hist(3), "timestamps": [0.0, 0.01, 0.02]}])
    if info["min_history"] > 1:
        check(http.post("/v1/forecast", json=body), 422, ["body", "agents", 0, "timestamps"])


def test_context_of_the_wrong_dimension(http, info):
    n, dim = 8, info["context_dim"]
    if info["context_source"] == "caller":
        ctx = [[0.0] * dim] * (n - 1) + [[0.0] * (dim + 1)]
        check(http.post("/v1/forecast", json=fc(agents=[{"id": "a", "history": hist(n), "context": ctx}])),
              422, ["body", "agents", 0, "context", n - 1])
    else:  # a context the model does not take is refused too
        ctx = [[0.0] * (dim + 1)] * n
        check(http.post("/v1/forecast", json=fc(agents=[{"id": "a", "history": hist(n), "context": ctx}])),
              422, ["body", "agents", 0, "context"])


def test_duplicate_ids(http):
    agents = [{"id": "a", "history": hist()}, {"id": "a", "history": hist()}]
    check(http.post("/v1/forecast", json=fc(agents=agents)), 422, ["body", "agents", 1, "id"])


@pytest.mark.parametrize("field,value", [("num_samples", 0), ("num_samples", MAX_SAMPLES + 1),
                                         ("num_samples", 2.5), ("num_tokens", 0), ("num_tokens", 99),
                                         ("guidance_scale", -0.5), ("seed", "x"), ("return_tokens", "no"),
                                         ("draw", 1), ("draw", MAX_DRAW + 1), ("draw", 0), ("draw", "20")])
def test_out_of_range_options(http, info, field, value):
    check(http.post("/v1/forecast", json=fc(**{field: value})), 422, ["body", field])


def test_agent_count(http):
    check(http.post("/v1/forecast", json=fc(agents=[])), 422, ["body", "agents"])
    many = [{"id": str(i), "history": hist()} for i in range(MAX_AGENTS + 1)]
    check(http.post("/v1/forecast", json=fc(agents=many)), 422, ["body", "agents"])
    many_items = [{"history": hist(), "tokens": [0]}] * (MAX_AGENTS + 1)
    check(http.post("/v1/decode", json={"items": many_items}), 422, ["body", "items"])


def test_future_not_a_multiple_of_chunk_steps(http, info):
    future = hist(info["chunk_steps"] + 1)
    check(http.post("/v1/encode", json={"items": [{"history": hist(), "future": future}]}), 422,
          ["body", "items", 0, "future"])


@pytest.mark.parametrize("token", [-1, "codebook_size", 2**70])
def test_token_out_of_range(http, info, token):
    tok = info["codebook_size"] if token == "codebook_size" else token
    check(http.post("/v1/decode", json={"items": [{"history": hist(), "tokens": [0, tok]}]}), 422,
          ["body", "items", 0, "tokens", 1])


def test_unknown_fields_and_missing_fields(http):
    check(http.post("/v1/forecast", json=fc(num_sample=3)), 422, ["body", "num_sample"])
    check(http.post("/v1/forecast", json={"num_samples": 2}), 422, ["body", "agents"])
    check(http.post("/v1/forecast", json={"agents": [{"id": "a"}]}), 422, ["body", "agents", 0, "history"])


def test_not_json_bad_type_and_too_large(http):
    check(raw(http, "/v1/forecast", "{not json"), 422)
    check(raw(http, "/v1/forecast", ""), 422)
    check(raw(http, "/v1/forecast", "[1, 2]"), 422)
    r = http.post("/v1/forecast", content=json.dumps(fc()).encode(), headers={"content-type": "text/plain"})
    check(r, 415)
    for path in ("/v1/forecast", "/v1/encode", "/v1/decode"):  # no Content-Type at all: the same 415
        r = http.post(path, content=json.dumps(fc()).encode())
        assert "content-type" not in r.request.headers
        assert "no Content-Type header" in check(r, 415)["detail"]
    big = fc(agents=[{"id": "a", "history": hist(2000)}])
    check(http.post("/v1/forecast", json=big), 413)


def test_not_found_and_method_not_allowed(http):
    check(http.get("/v2/forecast"), 404)
    check(http.get("/v1/forecast"), 405)
    check(http.put("/v1/model"), 405)
