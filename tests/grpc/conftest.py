"""One live HTTP + gRPC server on the tiny checkpoint, shared by the gRPC tests (startup is the slow part)."""

from __future__ import annotations

import pytest

from clients.client import ReachcastClient
from clients.grpc_client import GrpcClient
from service.settings import Settings
from tests.live_server import LiveServer

MAX_AGENTS, MAX_SAMPLES, MAX_BODY = 4, 8, 20_000
MAX_WAIT_MS = 100.0  # a batch of several requests waits this long for more (a lone request never waits)


@pytest.fixture(scope="package")
def dual(tiny_checkpoint):
    settings = Settings(checkpoint=str(tiny_checkpoint), max_agents=MAX_AGENTS, max_samples=MAX_SAMPLES,
                        max_body_bytes=MAX_BODY, max_wait_ms=MAX_WAIT_MS)
    with LiveServer(settings, grpc_port=0) as server:
        yield server


@pytest.fixture(scope="package")
def http_client(dual):
    with ReachcastClient(dual.url, retries=0) as client:
        yield client


@pytest.fixture(scope="package")
def grpc_client(dual):
    with GrpcClient(dual.grpc_target, retries=0) as client:
        yield client


@pytest.fixture(scope="package")
def info(http_client):
    return http_client.model()
