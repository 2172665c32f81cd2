"""Abandoned requests on a live server (real uvicorn on 127.0.0.1, real model): a client that goes away is not
computed for, whoever is behind it is not kept waiting, and reachcast_cancelled_total counts exactly the
requests that were dropped uncomputed (issue 17, part 1).
"""

from __future__ import annotations

import asyncio
import json
import threading
import time

import grpc
import httpx
import pytest

from clients.grpc_client import forecast_message
from service.settings import Settings
from tests.live_server import LiveServer
from tests.reliability.procs import metric

ABANDONED = 60  # the reproduction: 60 requests of 64 agents x 64 samples, each given up after 50 ms
GIVE_UP_S = 0.05
NORMAL_WITHIN_S = 3.0
GRPC_CANCELLED = 5
GRPC_EXPIRED = 2
GRPC_DEADLINE_S = 0.3  # well before the two heavy requests ahead of them are done


def body(seed: int, agents: int = 64, samples: int = 64) -> dict:
    tracks = [{"id": f"a{i}", "history": [[0.4 * t, 0.2 * i + 0.05 * t] for t in range(8)]} for i in range(agents)]
    return {"agents": tracks, "num_samples": samples, "seed": seed}


@pytest.fixture(scope="module")
def live(tiny_checkpoint):
    # One request per model call (64 agents), so that a request is queued or computing, never half of both.
    settings = Settings(checkpoint=str(tiny_checkpoint), max_batch_agents=64, max_wait_ms=0)
    with LiveServer(settings, grpc_port=0) as server:
        yield server


def metrics(url: str) -> str:
    return httpx.get(url + "/metrics", timeout=10).text


def computed_requests(text: str) -> float:
    return metric(text, "reachcast_batch_requests_sum")


async def _abandon(port: int, seed: int) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    payload = json.dumps(body(seed)).encode()
    head = f"POST /v1/forecast HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nContent-Length: {len(payload)}"
    writer.write(head.encode() + b"\r\n\r\n" + payload)
    await writer.drain()
    await asyncio.sleep(GIVE_UP_S)  # as `curl -m 0.05`: give up and close
    writer.close()


def wait_for_idle(url: str, timeout_s: float = 60.0) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        text = metrics(url)
        if metric(text, "reachcast_queue_depth_current") == 0 or time.monotonic() > deadline:
            return text
        time.sleep(0.05)


def test_abandoned_burst_is_dropped_and_the_next_request_is_prompt(live):
    # One 64 x 64 request alone first: the longest a request behind the burst may have to wait is the model
    # call that was already running when its clients left.
    alone = httpx.post(live.url + "/v1/forecast", json=body(0), timeout=60)
    assert alone.status_code == 200
    one_call_s = alone.json()["timing_ms"]["compute"] / 1000
    before = metrics(live.url)

    async def burst() -> None:
        await asyncio.gather(*(_abandon(live.port, seed) for seed in range(1, ABANDONED + 1)))

    asyncio.run(asyncio.wait_for(burst(), 60))
    started = time.monotonic()
    normal = httpx.post(live.url + "/v1/forecast", json=body(99, agents=1, samples=4), timeout=60)
    normal_s = time.monotonic() - started
    after = wait_for_idle(live.url)
    dropped = metric(after, "reachcast_cancelled_total", reason="disconnected") - \
        metric(before, "reachcast_cancelled_total", reason="disconnected")
    computed = computed_requests(after) - computed_requests(before) - 1  # less the normal request
    print(f"{ABANDONED} abandoned 64x64: {dropped:.0f} dropped, {computed:.0f} computed; normal request "
          f"{normal.status_code} in {normal_s:.2f} s (one 64x64 call: {one_call_s:.2f} s)")
    assert normal.status_code == 200, normal.text
    # At most the model call already running is waited for (the limit grows with it on a slow machine).
    assert normal_s < max(NORMAL_WITHIN_S, 2 * one_call_s + 0.5)
    assert dropped + computed == ABANDONED  # each abandoned request was either dropped or computed, once
    # Only requests already in a model call when their client left ran: one 64 x 64 call takes far
    # longer than the 50 ms the clients wait, so that is the first one or two.
    assert computed <= 4


def _queued(url: str, depth: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while metric(metrics(url), "reachcast_queue_depth_current") < depth:
        assert time.monotonic() < deadline, f"the queue never reached {depth}"
        time.sleep(0.01)


def test_grpc_calls_cancelled_or_expired_are_not_computed(live):
    before = metrics(live.url)
    # Two heavy HTTP requests hold the model: one computes, one waits; the gRPC calls queue behind them.
    heavy = [threading.Thread(target=httpx.post, args=(live.url + "/v1/forecast",),
                              kwargs={"json": body(200 + i), "timeout": 60}) for i in range(2)]
    for t in heavy:
        t.start()
    _queued(live.url, 1)
    with grpc.insecure_channel(live.grpc_target) as channel:
        forecast = channel.unary_unary("/reachcast.v1.Reachcast/Forecast",
                                       request_serializer=lambda m: m.SerializeToString(),
                                       response_deserializer=lambda b: b)
        request = forecast_message(body(300, agents=2, samples=4)["agents"], num_samples=4, seed=300)
        calls = [forecast.future(request) for _ in range(GRPC_CANCELLED)]
        expiring = [forecast.future(request, timeout=GRPC_DEADLINE_S) for _ in range(GRPC_EXPIRED)]
        _queued(live.url, 1 + GRPC_CANCELLED)
        for call in calls:
            assert call.cancel()
        for call in calls:
            with pytest.raises(grpc.FutureCancelledError):
                call.result(timeout=10)
        for call in expiring:
            with pytest.raises(grpc.RpcError) as caught:
                call.result(timeout=30)
            assert caught.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    for t in heavy:
        t.join(60)
    after = wait_for_idle(live.url)

    def delta(reason: str) -> float:
        return metric(after, "reachcast_cancelled_total", reason=reason) - \
            metric(before, "reachcast_cancelled_total", reason=reason)

    cancelled, expired = delta("grpc_cancelled"), delta("deadline")
    computed = computed_requests(after) - computed_requests(before) - 2  # less the heavy ones
    print(f"{GRPC_CANCELLED} cancelled + {GRPC_EXPIRED} expiring gRPC calls: {cancelled:.0f} + {expired:.0f} "
          f"dropped (grpc_cancelled + deadline), {computed:.0f} computed")
    assert cancelled == GRPC_CANCELLED
    assert expired + computed == GRPC_EXPIRED  # each expired call dropped or (too early to drop) computed, once
    assert expired >= 1
    assert metric(after, "reachcast_grpc_requests_total", method="Forecast", code="CANCELLED") >= GRPC_CANCELLED
