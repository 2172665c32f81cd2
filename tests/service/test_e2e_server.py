"""End to end: the real server (uvicorn on 127.0.0.1) with the real Forecaster on the tiny checkpoint."""

import asyncio

import httpx
import numpy as np
import pytest

from service.settings import Settings
from tests.live_server import LiveServer

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    settings = Settings(checkpoint=str(tiny_checkpoint), max_wait_ms=50, max_agents=16, max_samples=20,
                        max_draw=64, max_body_bytes=200_000)
    with LiveServer(settings) as live:
        yield live


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


@pytest.fixture(scope="module")
def info(http):
    return http.get("/v1/model").json()


def walk(n, start=(0.0, 0.0), vel=(1.0, 0.2), dt=0.4):
    t = np.arange(n)[:, None] * dt
    return (np.asarray(start) + t * np.asarray(vel)).tolist()


def scene(n_agents=3, n=8):
    return [{"id": f"a{i}", "history": walk(n, start=(i * 1.5, -i), vel=(1.0, 0.1 * i))}
            for i in range(n_agents)]


def problem(r, status):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status and body["title"] and body["detail"] and body["type"]
    return body


def locs(body):
    return [tuple(e["loc"]) for e in body.get("errors", [])]


def test_health_and_model_info(http, info):
    assert http.get("/livez").json() == {"status": "ok"}
    assert http.get("/readyz").json() == {"status": "ready"}
    for key in ("name", "version", "checkpoint_sha256", "dt", "obs_steps", "min_history", "chunk_steps",
                "max_tokens", "default_tokens", "codebook_size", "context_dim", "context_source", "denoiser",
                "diffusion_steps", "default_guidance_scale", "reachable_sets", "selection", "metrics"):
        assert key in info, key
    assert info["limits"] == {"max_agents": 16, "max_samples": 20, "max_draw": 64, "max_body_bytes": 200_000,
                              "max_encode_tokens": 64, "max_streams": 32}
    assert info["selection"] == "k-medoids"


def test_forecast_shapes_and_equality_with_decode(http, info):
    agents = scene()
    r = http.post("/v1/forecast", json={"agents": agents, "num_samples": 4, "num_tokens": 2, "seed": 7})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["dt"] == info["dt"] and body["model_version"] == info["version"] and body["seed"] == 7
    assert set(body["timing_ms"]) == {"queue", "compute"}
    horizon = 2 * info["chunk_steps"]
    for agent, fc in zip(agents, body["forecasts"], strict=True):
        assert fc["id"] == agent["id"]
        traj = np.asarray(fc["trajectories"])
        assert traj.shape == (4, horizon, 2)
        assert np.asarray(fc["tokens"]).shape == (4, 2)
        assert fc["feasibility"] is None  # the tiny checkpoint has no reachable sets (test_reach_outputs.py)
        assert fc["weights"] == [0.25] * 4  # draw == num_samples: every sample stands for itself
        items = [{"history": agent["history"], "tokens": t} for t in fc["tokens"]]
        dec = http.post("/v1/decode", json={"items": items}).json()["items"]
        np.testing.assert_allclose([d["trajectory"] for d in dec], traj, atol=1e-9)


def test_draw_returns_weighted_representatives_that_decode(http, info):
    agents = scene(2)
    request = {"agents": agents, "num_samples": 5, "num_tokens": 2, "draw": 60, "seed": 3}
    r = http.post("/v1/forecast", json=request)
    assert r.status_code == 200, r.text
    again = http.post("/v1/forecast", json=request).json()
    assert again["forecasts"] == r.json()["forecasts"]
    for agent, fc in zip(agents, r.json()["forecasts"], strict=True):
        w = np.asarray(fc["weights"])
        assert w.shape == (5,) and np.isclose(w.sum(), 1.0) and np.all(np.diff(w) <= 0) and w[0] > 0.2
        items = [{"history": agent["history"], "tokens": t} for t in fc["tokens"]]
        dec = http.post("/v1/decode", json={"items": items}).json()["items"]
        np.testing.assert_allclose([d["trajectory"] for d in dec], fc["trajectories"], atol=1e-9)


def test_forecast_defaults_and_without_tokens(http, info):
    r = http.post("/v1/forecast", json={"agents": scene(1), "return_tokens": False, "seed": None})
    assert r.status_code == 200, r.text
    fc = r.json()["forecasts"][0]
    assert "tokens" not in fc
    # API.md defaults: 20 samples of default_tokens tokens; a random seed is drawn and reported.
    assert np.asarray(fc["trajectories"]).shape == (20, info["default_tokens"] * info["chunk_steps"], 2)
    assert isinstance(r.json()["seed"], int)


def test_timestamps_are_resampled(http, info):
    dt = info["dt"]
    hist = walk(9, dt=dt / 2)  # twice the model's rate
    stamps = [100.0 + i * dt / 2 for i in range(9)]
    a = http.post("/v1/forecast", json={"agents": [{"id": "x", "history": hist, "timestamps": stamps}],
                                        "num_samples": 2, "seed": 1}).json()
    b = http.post("/v1/forecast", json={"agents": [{"id": "x", "history": hist[::2]}],
                                        "num_samples": 2, "seed": 1}).json()
    np.testing.assert_allclose(a["forecasts"][0]["trajectories"], b["forecasts"][0]["trajectories"],
                               atol=1e-6)


def test_encode_decode_agree(http, info):
    c = info["chunk_steps"]
    path = walk(8 + 3 * c)
    items = [{"history": path[:8], "future": path[8:]}]
    enc = http.post("/v1/encode", json={"items": items})
    assert enc.status_code == 200, enc.text
    item = enc.json()["items"][0]
    assert len(item["tokens"]) == 3 and len(item["reconstruction"]) == 3 * c
    assert item["error_m"]["ade"] >= 0 and item["error_m"]["fde"] >= 0
    dec = http.post("/v1/decode", json={"items": [{"history": path[:8], "tokens": item["tokens"]}]}).json()
    np.testing.assert_allclose(dec["items"][0]["trajectory"], item["reconstruction"], atol=1e-4)


def test_same_seed_same_answer_alone_and_under_concurrent_traffic(server, http):
    request = {"agents": scene(2), "num_samples": 5, "num_tokens": 2, "seed": 1234}
    alone = http.post("/v1/forecast", json=request).json()["forecasts"]

    async def burst():
        async with httpx.AsyncClient(base_url=server.url, timeout=60) as client:
            others = [client.post("/v1/forecast", json={"agents": scene(1 + i % 3), "num_samples": 3,
                                                        "num_tokens": 2, "seed": i}) for i in range(6)]
            mine = client.post("/v1/forecast", json=request)
            return await asyncio.gather(mine, *others)

    responses = asyncio.run(asyncio.wait_for(burst(), 120))
    assert all(r.status_code == 200 for r in responses)
    together = responses[0].json()["forecasts"]
    for a, b in zip(alone, together, strict=True):
        assert a["tokens"] == b["tokens"]
        np.testing.assert_array_equal(a["trajectories"], b["trajectories"])
    metrics = http.get("/metrics").text
    lines = metrics.splitlines()
    merged = [line for line in lines if line.startswith('reachcast_batch_requests_bucket{le="1.0"}')]
    total = [line for line in lines if line.startswith("reachcast_batch_requests_count")]
    assert float(merged[0].split()[-1]) < float(total[0].split()[-1]), "no request was ever batched"


def test_metrics(http):
    text = http.get("/metrics").text
    for name in ("reachcast_http_requests_total", "reachcast_http_request_duration_seconds_bucket",
                 "reachcast_batch_agents_bucket", "reachcast_queue_depth_bucket"):
        assert name in text
    assert 'route="/v1/forecast",status="200"' in text
