"""Sync and async clients of the reachcast API, with typed results (numpy arrays) and retries.

A 503 (queue full, deadline, not ready) is retried up to ``retries`` times, waiting what its
Retry-After header says (capped by ``max_retry_wait_s``), or an exponential backoff without one;
connection failures are retried the same way. Forecasts are safe to retry: the same seed gives the
same answer. Every other error raises ``ApiError`` carrying the problem document.
"""

from __future__ import annotations

import asyncio
import email.utils
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import httpx
import numpy as np

RETRY_STATUSES = frozenset({503})
Json = dict[str, Any]


class ApiError(Exception):
    """A non-2xx answer; ``problem`` is its RFC 9457 document (``{}`` if the body was not one)."""

    def __init__(self, status: int, problem: Json) -> None:
        self.status = status
        self.problem = problem
        super().__init__(f"HTTP {status}: {problem.get('detail') or problem.get('title') or 'error'}")

    @property
    def errors(self) -> list[Json]:
        return list(self.problem.get("errors") or [])


@dataclass(frozen=True)
class AgentForecast:
    id: str
    trajectories: np.ndarray  # (num_samples, horizon, 2) float64, future only
    feasibility: np.ndarray | None  # (num_samples,), or None when the model has no reachable sets
    tokens: np.ndarray | None  # (num_samples, num_tokens) int64, or None without return_tokens
    weights: np.ndarray  # (num_samples,) share of the drawn samples each stands for (sums to 1)


@dataclass(frozen=True)
class ForecastResult:
    model_version: str
    dt: float
    seed: int | None
    forecasts: list[AgentForecast]
    timing_ms: dict[str, float]
    raw: Json  # the response body as received


@dataclass(frozen=True)
class EncodeOutcome:
    tokens: np.ndarray  # (k,) int64
    reconstruction: np.ndarray  # (k * chunk_steps, 2)
    ade: float
    fde: float


@dataclass(frozen=True)
class ForecastOptions:
    """What a forecast asks for beside its agents: the options of ``POST /v1/forecast``, of gRPC ``Forecast``
    and of a stream's ``hello``. None leaves the choice to the service (its value is in ``GET /v1/model``).

    ``num_samples``: trajectories per agent, 1 .. limits.max_samples.
    ``num_tokens``: the forecast's length in tokens, 1 .. max_tokens (the horizon is num_tokens * chunk_steps
    points); None: default_tokens.
    ``guidance_scale``: reachability guidance, 0 .. 1000, 0 is off; None: default_guidance_scale.
    ``draw``: samples drawn per agent, num_samples .. limits.max_draw, of which num_samples representatives
    are returned with their weights; None: num_samples.
    ``engine``: what draws the samples, one of the model's ``engines`` (such as "policy", the diffusion
    policy that can be guided, or "set", the set generator); an engine that cannot be guided refuses
    guidance_scale > 0. None: default_engine, or a guidable engine for a guided request when the default
    cannot be guided.
    ``seed``: the same request with the same seed gives the same answer; None: the service draws one and
    reports it (``ForecastResult.seed``).
    ``return_tokens``: whether each sample's tokens come back.
    """

    num_samples: int = 20
    num_tokens: int | None = None
    guidance_scale: float | None = None
    draw: int | None = None
    engine: str | None = None
    seed: int | None = None
    return_tokens: bool = True

    def given(self) -> Json:
        """The options that are not None, by name: the JSON body's (or the proto message's) fields."""
        return {k: v for k, v in asdict(self).items() if v is not None}


def _listify(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else value


def agent_body(agent: Mapping[str, Any]) -> Json:
    """An agent dict (``id``, ``history``, optional ``timestamps``, ``context``) as JSON-ready values."""
    return {k: _listify(v) for k, v in agent.items() if v is not None}


def forecast_body(agents: Sequence[Mapping[str, Any]], **options: Any) -> Json:
    """The JSON body of a forecast; ``options``: the fields of ``ForecastOptions`` (TypeError for another)."""
    return {"agents": [agent_body(a) for a in agents], **ForecastOptions(**options).given()}


def decode_items(histories: Sequence[Any], tokens: Sequence[Any]) -> list[Json]:
    return [{"history": _listify(h), "tokens": _listify(t)} for h, t in zip(histories, tokens, strict=True)]


def _weights(forecast: Json) -> np.ndarray:
    # A server from before `draw` sends no weights: its samples are i.i.d., 1/num_samples each.
    if forecast.get("weights") is not None:
        return np.asarray(forecast["weights"], dtype=np.float64)
    return np.full(len(forecast["trajectories"]), 1.0 / max(len(forecast["trajectories"]), 1))


def parse_agent_forecasts(items: Sequence[Json]) -> list[AgentForecast]:
    """The ``forecasts`` list of a forecast response (or of a stream forecast message)."""
    return [AgentForecast(
        id=f["id"], trajectories=np.asarray(f["trajectories"], dtype=np.float64),
        feasibility=None if f["feasibility"] is None else np.asarray(f["feasibility"], dtype=np.float64),
        tokens=None if f.get("tokens") is None else np.asarray(f["tokens"], dtype=np.int64),
        weights=_weights(f))
        for f in items]


def parse_forecast(body: Json) -> ForecastResult:
    forecasts = parse_agent_forecasts(body["forecasts"])
    return ForecastResult(body["model_version"], float(body["dt"]), body.get("seed"), forecasts,
                          dict(body.get("timing_ms", {})), body)


def parse_encode(body: Json) -> list[EncodeOutcome]:
    return [EncodeOutcome(np.asarray(i["tokens"], dtype=np.int64),
                          np.asarray(i["reconstruction"], dtype=np.float64).reshape(-1, 2),
                          float(i["error_m"]["ade"]), float(i["error_m"]["fde"])) for i in body["items"]]


def parse_decode(body: Json) -> list[np.ndarray]:
    return [np.asarray(i["trajectory"], dtype=np.float64).reshape(-1, 2) for i in body["items"]]


def retry_delay(response: httpx.Response | None, attempt: int, cap_s: float) -> float:
    """Seconds to wait before retry ``attempt`` (0-based): Retry-After if present, else a backoff."""
    delay = 0.25 * 2**attempt
    value = None if response is None else response.headers.get("retry-after")
    parsed = None if value is None else _parse_retry_after(value)
    return min(delay if parsed is None else parsed, cap_s)


def _parse_retry_after(value: str) -> float | None:
    """Retry-After is either delay-seconds or an HTTP date (RFC 9110 section 10.2.3)."""
    text = value.strip()
    if text.isdigit():
        return float(text)
    try:
        when = email.utils.parsedate_to_datetime(text)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _raise_for(response: httpx.Response) -> Json:
    if response.is_success:
        return response.json()
    try:
        problem = response.json()
    except ValueError:
        problem = {}
    raise ApiError(response.status_code, problem if isinstance(problem, dict) else {})


class _Base:
    def __init__(self, base_url: str, *, api_key: str | None, timeout_s: float, retries: int,
                 max_retry_wait_s: float) -> None:
        self.base_url = base_url.rstrip("/")
        self.retries = retries
        self.max_retry_wait_s = max_retry_wait_s
        self.timeout = httpx.Timeout(timeout_s)
        self.headers = {"Accept": "application/json"}
        if api_key:
            self.headers["Authorization"] = f"Bearer {api_key}"


class ReachcastClient(_Base):
    """Blocking client. Use as a context manager, or call ``close()``."""

    def __init__(self, base_url: str, *, api_key: str | None = None, timeout_s: float = 60.0,
                 retries: int = 3, max_retry_wait_s: float = 30.0,
                 transport: httpx.BaseTransport | None = None) -> None:
        super().__init__(base_url, api_key=api_key, timeout_s=timeout_s, retries=retries,
                         max_retry_wait_s=max_retry_wait_s)
        self._http = httpx.Client(base_url=self.base_url, headers=self.headers, timeout=self.timeout,
                                  transport=transport)

    def __enter__(self) -> ReachcastClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, body: Json | None = None) -> Json:
        for attempt in range(self.retries + 1):
            try:
                response = self._http.request(method, path, json=body)
            except (httpx.ConnectError, httpx.RemoteProtocolError):
                if attempt == self.retries:
                    raise
                time.sleep(retry_delay(None, attempt, self.max_retry_wait_s))
                continue
            if response.status_code not in RETRY_STATUSES or attempt == self.retries:
                return _raise_for(response)
            time.sleep(retry_delay(response, attempt, self.max_retry_wait_s))
        raise AssertionError("unreachable")

    def ready(self) -> bool:
        return self._http.get("/readyz").status_code == 200

    def model(self) -> Json:
        return self.request("GET", "/v1/model")

    def forecast(self, agents: Sequence[Mapping[str, Any]], **options: Any) -> ForecastResult:
        """``agents``: dicts with ``id``, ``history`` and optionally ``timestamps``/``context``; ``options``:
        those of ``ForecastOptions``: num_samples, num_tokens, guidance_scale, draw, engine, seed,
        return_tokens (``engine="set"`` asks the set generator for the samples, ``engine="policy"`` the
        diffusion policy; ``model()["engines"]`` lists what the served model has)."""
        return parse_forecast(self.request("POST", "/v1/forecast", forecast_body(agents, **options)))

    def encode(self, items: Sequence[Mapping[str, Any]]) -> list[EncodeOutcome]:
        return parse_encode(self.request("POST", "/v1/encode", {"items": [agent_body(i) for i in items]}))

    def decode(self, histories: Sequence[Any], tokens: Sequence[Any]) -> list[np.ndarray]:
        items = decode_items(histories, tokens)
        return parse_decode(self.request("POST", "/v1/decode", {"items": items}))


class AsyncReachcastClient(_Base):
    """The same API with ``await``. Use as an async context manager, or call ``aclose()``."""

    def __init__(self, base_url: str, *, api_key: str | None = None, timeout_s: float = 60.0,
                 retries: int = 3, max_retry_wait_s: float = 30.0,
                 transport: httpx.AsyncBaseTransport | None = None) -> None:
        super().__init__(base_url, api_key=api_key, timeout_s=timeout_s, retries=retries,
                         max_retry_wait_s=max_retry_wait_s)
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=self.headers, timeout=self.timeout,
                                       transport=transport)

    async def __aenter__(self) -> AsyncReachcastClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def request(self, method: str, path: str, body: Json | None = None) -> Json:
        for attempt in range(self.retries + 1):
            try:
                response = await self._http.request(method, path, json=body)
            except (httpx.ConnectError, httpx.RemoteProtocolError):
                if attempt == self.retries:
                    raise
                await asyncio.sleep(retry_delay(None, attempt, self.max_retry_wait_s))
                continue
            if response.status_code not in RETRY_STATUSES or attempt == self.retries:
                return _raise_for(response)
            await asyncio.sleep(retry_delay(response, attempt, self.max_retry_wait_s))
        raise AssertionError("unreachable")

    async def ready(self) -> bool:
        return (await self._http.get("/readyz")).status_code == 200

    async def model(self) -> Json:
        return await self.request("GET", "/v1/model")

    async def forecast(self, agents: Sequence[Mapping[str, Any]], **options: Any) -> ForecastResult:
        """As ``ReachcastClient.forecast``: ``options`` are those of ``ForecastOptions`` (engine included)."""
        return parse_forecast(await self.request("POST", "/v1/forecast", forecast_body(agents, **options)))

    async def encode(self, items: Sequence[Mapping[str, Any]]) -> list[EncodeOutcome]:
        body = {"items": [agent_body(i) for i in items]}
        return parse_encode(await self.request("POST", "/v1/encode", body))

    async def decode(self, histories: Sequence[Any], tokens: Sequence[Any]) -> list[np.ndarray]:
        items = decode_items(histories, tokens)
        return parse_decode(await self.request("POST", "/v1/decode", {"items": items}))
