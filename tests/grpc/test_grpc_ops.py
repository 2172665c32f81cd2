"""gRPC operations on live servers: auth, a full queue, health, `reachcast serve --grpc-port`."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from clients.grpc_client import AsyncGrpcClient, GrpcApiError, GrpcClient
from clients.proto import reachcast_pb2 as pb
from clients.proto import reachcast_pb2_grpc as pb_grpc
from service.grpc_server import SERVICE_NAME
from service.settings import Settings
from tests.live_server import LiveServer

KEY = "k-123"
RETRY_AFTER_S = 2


def agents(n=1):
    return [{"id": str(i), "history": [[0.4 * t, 0.1 * i * t] for t in range(8)]} for i in range(n)]


@pytest.fixture(scope="module")
def guarded(tiny_checkpoint):
    """Auth on, and a queue of one request with one agent per model call, so that a burst overflows it.
    (One server for both: startup is the slow part, and the auth checks send one call at a time.)"""
    settings = Settings(checkpoint=str(tiny_checkpoint), api_key=KEY, max_queue=1, max_batch_agents=1,
                        max_wait_ms=0, retry_after_s=RETRY_AFTER_S)
    with LiveServer(settings, grpc_port=0) as server:
        yield server


CALLS = [("Forecast", pb.ForecastRequest()), ("Encode", pb.EncodeRequest()), ("Decode", pb.DecodeRequest()),
         ("ModelInfo", pb.ModelInfoRequest())]


@pytest.mark.parametrize("metadata", [(), (("authorization", "Bearer k-124"),), (("authorization", KEY),),
                                      (("authorization", "Basic k-123"),)])
def test_missing_or_wrong_key_is_unauthenticated(guarded, metadata):
    with grpc.insecure_channel(guarded.grpc_target) as channel:
        stub = pb_grpc.ReachcastStub(channel)
        for method, request in CALLS:
            with pytest.raises(grpc.RpcError) as caught:
                getattr(stub, method)(request, metadata=metadata, timeout=30)
            assert caught.value.code() == grpc.StatusCode.UNAUTHENTICATED, method
            assert dict(caught.value.trailing_metadata())["www-authenticate"] == "Bearer"
            assert KEY not in caught.value.details()


def test_right_key_works_and_health_stays_open(guarded):
    with GrpcClient(guarded.grpc_target, api_key=KEY) as client:
        assert client.model()["limits"]["max_agents"] == 64
        assert client.forecast(agents(), num_samples=2, seed=0).forecasts[0].trajectories.shape[0] == 2
    with GrpcClient(guarded.grpc_target) as anonymous:
        assert anonymous.ready()  # grpc.health.v1 needs no key, like /readyz
        with pytest.raises(GrpcApiError) as caught:
            anonymous.model()
        assert caught.value.code == grpc.StatusCode.UNAUTHENTICATED and caught.value.status == 401
    assert httpx.get(guarded.url + "/v1/model").status_code == 401  # HTTP is guarded by the same key


def test_full_queue_is_resource_exhausted_with_retry_info(guarded):
    async def burst():
        async with AsyncGrpcClient(guarded.grpc_target, api_key=KEY, retries=0) as client:
            calls = [client.forecast(agents(4), num_samples=16, num_tokens=6, seed=i) for i in range(8)]
            return await asyncio.gather(*calls, return_exceptions=True)

    for _ in range(3):  # bounded: a burst on a loaded machine may need a second try
        outcomes = asyncio.run(asyncio.wait_for(burst(), 120))
        refused = [o for o in outcomes if isinstance(o, GrpcApiError)]
        if refused:
            break
    assert refused and len(refused) < len(outcomes), outcomes
    for err in refused:
        assert err.code == grpc.StatusCode.RESOURCE_EXHAUSTED and err.status == 503, err
        assert err.retry_after_s == RETRY_AFTER_S and err.retryable
        assert "queue is full" in err.message


def test_client_retries_a_full_queue(guarded):
    async def burst():
        async with AsyncGrpcClient(guarded.grpc_target, api_key=KEY, retries=5, max_retry_wait_s=0.2) as client:
            calls = [client.forecast(agents(2), num_samples=4, seed=i) for i in range(4)]
            return await asyncio.gather(*calls)

    results = asyncio.run(asyncio.wait_for(burst(), 120))  # waits 0.2 s (capped RetryInfo) between tries
    assert [r.seed for r in results] == [0, 1, 2, 3]


def test_health_service(dual):
    with grpc.insecure_channel(dual.grpc_target) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        for service in ("", SERVICE_NAME):
            reply = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=30)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING
        with pytest.raises(grpc.RpcError) as caught:
            health.Check(health_pb2.HealthCheckRequest(service="nope"), timeout=30)
        assert caught.value.code() == grpc.StatusCode.NOT_FOUND
        watch = health.Watch(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=30)
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
        watch.cancel()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_reachcast_serve_grpc_port(tiny_checkpoint):
    http_port, grpc_port = _free_port(), _free_port()
    cmd = [sys.executable, "-m", "service.cli", "serve", "--checkpoint", str(tiny_checkpoint),
           "--port", str(http_port), "--grpc-port", str(grpc_port), "--log-level", "warning"]
    env = {**os.environ, "REACHCAST_API_KEY": ""}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with GrpcClient(f"127.0.0.1:{grpc_port}", retries=0, timeout_s=5) as client:
            deadline = time.monotonic() + 90
            while not client.ready():
                assert proc.poll() is None and time.monotonic() < deadline, "server did not get ready"
                time.sleep(0.2)
            over_grpc = client.forecast(agents(2), num_samples=2, seed=3)
        http = httpx.post(f"http://127.0.0.1:{http_port}/v1/forecast", timeout=30,
                          json={"agents": agents(2), "num_samples": 2, "seed": 3}).json()
        assert over_grpc.forecasts[1].trajectories.tolist() == http["forecasts"][1]["trajectories"]
    finally:
        proc.send_signal(signal.SIGTERM)
        output = proc.communicate(timeout=60)[0]
    assert proc.returncode == 0, output
