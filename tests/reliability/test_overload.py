"""Overload: a burst of 12x the queue on the real server and model. Besides 200s only 503s with
Retry-After come back, every accepted request gets its own answer, and the server serves normally after.

tests/service/test_e2e_ops.py::test_full_queue_gives_503_with_retry_after shows that a small burst gets
some 503s; this test is about a burst far beyond the queue, the answers of the accepted requests, and
recovery.
"""

from __future__ import annotations

import asyncio
import re
import time

import httpx
import pytest

from service.settings import Settings
from tests.live_server import LiveServer

MAX_QUEUE = 4
BURST = 12 * MAX_QUEUE  # concurrent requests, all sent at once
RETRY_AFTER_S = 3
BURST_TIMEOUT_S = 120.0  # the whole burst, answers included


def body(seed: int) -> dict:
    agents = [{"id": f"{seed}-{i}", "history": [[0.4 * t, 0.3 * i + 0.02 * t * seed] for t in range(8)]}
              for i in range(2)]
    return {"agents": agents, "num_samples": 8, "num_tokens": 4, "seed": seed}


async def _burst(url: str) -> list[httpx.Response | Exception]:
    limits = httpx.Limits(max_connections=BURST, max_keepalive_connections=0)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
        calls = [client.post("/v1/forecast", json=body(seed)) for seed in range(BURST)]
        return await asyncio.gather(*calls, return_exceptions=True)


@pytest.fixture(scope="module")
def live(tiny_checkpoint):
    # One request per model call and no waiting for company: the queue fills as fast as possible.
    settings = Settings(checkpoint=str(tiny_checkpoint), max_queue=MAX_QUEUE, max_batch_agents=2, max_wait_ms=0,
                        retry_after_s=RETRY_AFTER_S)
    with LiveServer(settings) as server:
        yield server


def test_burst_far_beyond_the_queue(live):
    started = time.monotonic()
    responses = asyncio.run(asyncio.wait_for(_burst(live.url), BURST_TIMEOUT_S))
    seconds = time.monotonic() - started
    errors = [r for r in responses if isinstance(r, Exception)]
    assert errors == [], errors[:3]  # no reset, refused or timed-out connection: every request got an answer
    codes = [r.status_code for r in responses]
    accepted = {seed: r for seed, r in enumerate(responses) if r.status_code == 200}
    refused = [r for r in responses if r.status_code == 503]
    print(f"burst of {BURST} (queue {MAX_QUEUE}): {len(accepted)} x 200, {len(refused)} x 503 in {seconds:.2f} s")
    assert set(codes) <= {200, 503}, codes
    assert refused and accepted, codes
    for r in refused:
        assert r.headers["retry-after"] == str(RETRY_AFTER_S)
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.json()["type"].endswith("/overloaded") and r.json()["status"] == 503

    # Each accepted request got its own answer: the one the same request gets alone, on an idle server.
    with httpx.Client(base_url=live.url, timeout=60) as client:
        for seed, r in accepted.items():
            alone = client.post("/v1/forecast", json=body(seed))
            assert alone.status_code == 200
            assert r.json()["forecasts"] == alone.json()["forecasts"], f"seed {seed}"
            assert r.json()["seed"] == seed


def test_server_serves_normally_after_the_burst(live):
    asyncio.run(asyncio.wait_for(_burst(live.url), BURST_TIMEOUT_S))
    with httpx.Client(base_url=live.url, timeout=60) as client:
        for seed in range(5):  # sequential: never more than one waiting, so never a 503
            assert client.post("/v1/forecast", json=body(seed)).status_code == 200
        assert client.get("/readyz").status_code == 200
        metrics = client.get("/metrics").text
    assert re.search(r"^reachcast_queue_depth_current 0\.0$", metrics, re.M)
    refused = re.search(r'^reachcast_rejected_total\{reason="queue_full"\} (\S+)$', metrics, re.M)
    assert refused and float(refused.group(1)) > 0
    assert not re.search(r'^reachcast_http_requests_total\{[^}]*status="5(?!03)\d\d"', metrics, re.M)
