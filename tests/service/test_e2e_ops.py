"""Operations on the real server: auth, overload (503 + Retry-After), graceful shutdown, startup errors."""

import asyncio
import logging
import threading
import time

import httpx
import pytest

from service.cli import main as serve_main
from service.settings import Settings
from tests.live_server import LiveServer

PROBLEM = "application/problem+json"


def body(n_agents=1, samples=2, seed=0, tokens=None):
    agents = [{"id": str(i), "history": [[0.4 * t, 0.1 * i * t] for t in range(8)]} for i in range(n_agents)]
    out = {"agents": agents, "num_samples": samples, "seed": seed}
    if tokens:
        out["num_tokens"] = tokens
    return out


def test_auth_on(tiny_checkpoint):
    with LiveServer(Settings(checkpoint=str(tiny_checkpoint), api_key="k-123")) as live:
        with httpx.Client(base_url=live.url, timeout=60) as c:
            for path, method in (("/v1/model", "GET"), ("/v1/forecast", "POST"), ("/v1/decode", "POST")):
                r = c.request(method, path, json={})
                assert r.status_code == 401 and r.headers["content-type"].startswith(PROBLEM)
                assert r.headers["www-authenticate"] == "Bearer"
                wrong = c.request(method, path, json={}, headers={"Authorization": "Bearer k-124"})
                assert wrong.status_code == 401
            good = {"Authorization": "Bearer k-123"}
            assert c.get("/v1/model", headers=good).status_code == 200
            assert c.post("/v1/forecast", json=body(), headers=good).status_code == 200
            assert c.get("/readyz").status_code == 200 and c.get("/livez").status_code == 200
            assert c.get("/metrics").status_code == 200
            assert "k-123" not in c.get("/metrics").text


def test_full_queue_gives_503_with_retry_after(tiny_checkpoint):
    settings = Settings(checkpoint=str(tiny_checkpoint), max_queue=1, max_batch_agents=1, max_wait_ms=0,
                        retry_after_s=2)

    async def burst(url):
        async with httpx.AsyncClient(base_url=url, timeout=60) as c:
            calls = [c.post("/v1/forecast", json=body(4, 16, seed=i, tokens=6)) for i in range(8)]
            return await asyncio.gather(*calls)

    with LiveServer(settings) as live:
        for _ in range(3):  # bounded: a burst on a loaded machine may need a second try
            responses = asyncio.run(asyncio.wait_for(burst(live.url), 120))
            refused = [r for r in responses if r.status_code == 503]
            if refused:
                break
        assert refused, [r.status_code for r in responses]
        assert all(r.status_code in (200, 503) for r in responses)
        assert any(r.status_code == 200 for r in responses)
        for r in refused:
            assert r.headers["retry-after"] == "2"
            assert r.headers["content-type"].startswith(PROBLEM)
            assert r.json()["status"] == 503
        metrics = httpx.get(live.url + "/metrics").text
        assert 'reachcast_rejected_total{reason="queue_full"}' in metrics


def test_graceful_shutdown_finishes_requests_in_flight(tiny_checkpoint):
    live = LiveServer(Settings(checkpoint=str(tiny_checkpoint))).start()
    result = {}

    def slow_request():
        result["r"] = httpx.post(live.url + "/v1/forecast", json=body(8, 32, tokens=6), timeout=60)

    t = threading.Thread(target=slow_request)
    t.start()
    time.sleep(0.3)  # the request is accepted and computing
    live.stop()
    t.join(60)
    assert result["r"].status_code == 200
    with pytest.raises(httpx.TransportError):
        httpx.get(live.url + "/livez", timeout=2)


def test_serve_refuses_a_missing_checkpoint(tmp_path, caplog):
    caplog.set_level(logging.ERROR)
    code = serve_main(["serve", "--checkpoint", str(tmp_path / "nope"), "--port", "0"])
    assert code == 3
    assert "cannot start" in caplog.text and "nope" in caplog.text
