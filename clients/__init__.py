"""Python clients of the reachcast HTTP API (version 1): sync and async, on httpx."""

from clients.client import (
    AgentForecast,
    ApiError,
    AsyncReachcastClient,
    EncodeOutcome,
    ForecastResult,
    ReachcastClient,
)

__all__ = ["AgentForecast", "ApiError", "AsyncReachcastClient", "EncodeOutcome", "ForecastResult",
           "ReachcastClient"]
