"""gRPC pieces without a model: field paths, the ProblemError -> status mapping, the frontend's lifecycle."""

from __future__ import annotations

import asyncio
import socket

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from clients.grpc_client import GrpcApiError, field_loc
from clients.proto import reachcast_pb2 as pb
from clients.proto import reachcast_pb2_grpc as pb_grpc
from service.batcher import DeadlineExceeded, QueueFull
from service.errors import ProblemError, field_error, invalid
from service.grpc_convert import field_path
from service.grpc_server import SERVICE_NAME, GrpcFrontend, status_of
from service.metrics import Metrics
from service.model_service import ModelService
from service.settings import Settings


@pytest.mark.parametrize("loc,path", [
    (["body", "agents", 0, "history", 3, 0], "agents[0].history[3].x"),
    (["body", "agents", 2, "history", 1, 1], "agents[2].history[1].y"),
    (["body", "agents", 0, "context", 7, 4], "agents[0].context[7].values[4]"),
    (["body", "agents", 0, "context", 7], "agents[0].context[7]"),
    (["body", "items", 1, "neighbors", 0, "future"], "items[1].neighbors[0].future"),
    (["body", "items", 0, "future", 2, 0], "items[0].future[2].x"),
    (["body", "items", 0, "tokens", 1], "items[0].tokens[1]"),
    (["body", "num_samples"], "num_samples"),
    (["body"], "request"),
])
def test_field_paths_round_trip(loc, path):
    assert field_path(loc) == path
    assert field_loc(path) == loc


def _raised_from(cause: Exception, problem: ProblemError) -> ProblemError:
    try:
        try:
            raise cause
        except Exception:
            raise problem from None  # as ModelService does
    except ProblemError as exc:
        return exc


@pytest.mark.parametrize("problem,code", [
    (invalid([field_error(["body", "num_samples"], "bad")]), grpc.StatusCode.INVALID_ARGUMENT),
    (ProblemError(401, "no", kind="unauthorized"), grpc.StatusCode.UNAUTHENTICATED),
    # The code follows the problem's kind, whatever exception it was raised from (or none).
    (ProblemError(503, "full", headers={"Retry-After": "3"}, kind="overloaded"), grpc.StatusCode.RESOURCE_EXHAUSTED),
    (_raised_from(QueueFull("full"), ProblemError(503, "bye", headers={"Retry-After": "3"}, kind="shutting-down")),
     grpc.StatusCode.UNAVAILABLE),
    (ProblemError(503, "loading", headers={"Retry-After": "3"}, kind="not-ready"), grpc.StatusCode.UNAVAILABLE),
    (_raised_from(DeadlineExceeded(), ProblemError(503, "late", headers={"Retry-After": "3"},
                                                   kind="deadline-exceeded")), grpc.StatusCode.DEADLINE_EXCEEDED),
    (ProblemError(500, "oops"), grpc.StatusCode.INTERNAL),
])
def test_status_of(problem, code):
    got, message, metadata = status_of(problem)
    assert got == code
    keys = dict(metadata)
    assert "grpc-status-details-bin" in keys
    if problem.headers.get("Retry-After"):
        assert keys["retry-after"] == "3"
    if problem.errors:
        assert message == "num_samples: bad" and keys["reachcast-field"] == "num_samples"


def _unloaded_service() -> ModelService:
    return ModelService(Settings(retry_after_s=4), Metrics())


def test_frontend_lifecycle_without_a_model():
    async def scenario():
        svc = _unloaded_service()
        frontend = await GrpcFrontend.start(svc, "127.0.0.1", 0)
        try:
            async with grpc.aio.insecure_channel(f"127.0.0.1:{frontend.port}") as channel:
                health = health_pb2_grpc.HealthStub(channel)
                check = health_pb2.HealthCheckRequest(service=SERVICE_NAME)
                assert (await health.Check(check)).status == health_pb2.HealthCheckResponse.NOT_SERVING
                with pytest.raises(grpc.RpcError) as caught:
                    await pb_grpc.ReachcastStub(channel).ModelInfo(pb.ModelInfoRequest(), timeout=10)
                err = GrpcApiError.from_rpc(caught.value)
                assert err.code == grpc.StatusCode.UNAVAILABLE and err.retry_after_s == 4 and err.retryable
                svc.ready = True  # what a successful warm-up leaves behind
                frontend.follow(asyncio.create_task(asyncio.sleep(0)))
                await asyncio.sleep(0.1)
                assert (await health.Check(check)).status == health_pb2.HealthCheckResponse.SERVING
        finally:
            await frontend.stop(grace_s=1)
        assert (await frontend.health.Check(check, None)).status == health_pb2.HealthCheckResponse.NOT_SERVING

    asyncio.run(asyncio.wait_for(scenario(), 60))


def test_a_port_in_use_fails_clearly():
    async def scenario(port):
        with pytest.raises(RuntimeError, match="cannot listen for gRPC"):
            await GrpcFrontend.start(_unloaded_service(), "127.0.0.1", port)

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        asyncio.run(asyncio.wait_for(scenario(taken.getsockname()[1]), 60))
