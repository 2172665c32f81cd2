"""Python clients of the reachcast API (version 1): sync and async, on httpx; streams on websockets; gRPC in
``clients.grpc_client`` (its stubs, and the .proto, in ``clients.proto``). They need nothing of the service.
"""

from clients.client import (
    AgentForecast,
    ApiError,
    AsyncReachcastClient,
    EncodeOutcome,
    ForecastOptions,
    ForecastResult,
    ReachcastClient,
)
from clients.stream import ReachcastStream, StreamClosed, StreamError, StreamForecast, SyncReachcastStream

__all__ = ["AgentForecast", "ApiError", "AsyncReachcastClient", "EncodeOutcome", "ForecastOptions", "ForecastResult",
           "ReachcastClient", "ReachcastStream", "StreamClosed", "StreamError", "StreamForecast",
           "SyncReachcastStream"]
