"""The loaded Forecaster behind the batcher: load, warm up, forecast, encode, decode.

This is the only module that calls the Forecaster (routes and the gRPC front end see ``model`` only through
its ``ModelInfo`` and result types). It maps the batcher's failures to problem documents: a full queue, a
missed deadline, shutting down or not yet loaded is a 503 with Retry-After (kinds "overloaded",
"deadline-exceeded", "shutting-down", "not-ready"), a ``ValueError`` from the model (input that validation let
through) is a 422, anything else is left to the 500 handler. A request whose ``CancelToken`` was cancelled
(its client went away) is dropped by the batcher and answered 499, which nobody reads but the request
metrics count.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from model.forecaster import EncodeItem, Forecaster, SceneForecast, SceneRequest
from model.info import ModelInfo
from service.batcher import (
    Batcher,
    BatcherClosed,
    BatchStats,
    Cancelled,
    CancelToken,
    DeadlineExceeded,
    QueueFull,
    Timing,
)
from service.convert import Spec
from service.errors import ProblemError, field_error, invalid, overloaded
from service.metrics import Metrics
from service.schemas import LimitsOut, ModelInfoOut
from service.settings import Settings

logger = logging.getLogger("reachcast.service")


@dataclass
class ModelService:
    settings: Settings
    metrics: Metrics
    forecaster: Forecaster | None = None
    spec: Spec | None = None
    batcher: Batcher | None = None
    model_info: ModelInfo | None = None  # fixed for the life of the process once loaded
    ready: bool = False

    async def start(self) -> None:
        """Load the checkpoint (raises ``CheckpointError``), start the batcher, warm up in the background."""
        s = self.settings
        self.forecaster = await asyncio.to_thread(Forecaster.load, s.checkpoint)
        info = self.model_info = self.forecaster.info
        self.spec = Spec.build(info, max_agents=s.max_agents, max_samples=s.max_samples, max_draw=s.max_draw,
                               max_encode_tokens=s.max_encode_tokens)
        self.batcher = Batcher(self.forecaster.forecast, max_batch_agents=s.max_batch_agents,
                               max_wait_ms=s.max_wait_ms, max_queue=s.max_queue,
                               on_batch=self._observe_batch, on_depth=self._observe_depth,
                               on_drop=lambda reason: self.metrics.cancelled.labels(reason).inc())
        await self.batcher.start()
        logger.info("loaded model %s %s (checkpoint sha256 %s)", info.name, info.version,
                    info.checkpoint_sha256[:12])

    async def warm_up(self) -> None:
        """One small forecast through the whole path; only then is the service ready."""
        assert self.spec is not None
        n = max(self.spec.obs_steps, self.spec.min_history)
        history = np.stack([np.arange(n, dtype=np.float64) * self.spec.dt, np.zeros(n)], axis=1)
        ctx = [np.zeros((n, self.spec.context_dim))] if self.spec.context_source == "caller" else None
        # Every engine once (guided where it can be), so that no engine's first request pays for its first call.
        engines = dict.fromkeys([self.spec.default_engine, *self.spec.engines])
        requests = [SceneRequest(histories=[history], num_samples=2, num_tokens=self.spec.default_tokens,
                                 guidance_scale=1.0 if e in self.spec.guidable_engines else 0.0, seed=0,
                                 contexts=ctx, engine=e) for e in engines]
        # and a draw, so that the compiled kernels (the representatives' and the feasibility check's, which every
        # forecast reads) are compiled or read from numba's cache now
        requests.append(replace(requests[0], draw=4))
        if self.settings.warmup:
            for request in requests:
                await self.forecast(request)
        self.ready = True
        logger.info("warm-up done; ready")

    async def stop(self) -> None:
        self.ready = False
        if self.batcher is not None:
            await self.batcher.stop()

    def info(self) -> ModelInfoOut:
        """GET /v1/model (and gRPC ModelInfo): the model's info and the limits, from their settings."""
        assert self.model_info is not None
        limits = LimitsOut(**{name: getattr(self.settings, name) for name in LimitsOut.model_fields})
        return ModelInfoOut(**self.model_info.as_dict(), limits=limits)

    async def forecast(self, request: SceneRequest, cancel: CancelToken | None = None,
                       timeout_s: float | None = None) -> tuple[SceneForecast, Timing]:
        """``cancel``: dropped unanswered once it is cancelled; ``timeout_s``: a deadline shorter than the
        service's (a gRPC caller's own), never a longer one."""
        batcher = self._batcher()
        submitted = batcher.submit(request, len(request.histories), self._timeout(timeout_s), cancel)
        result, timing = await self._guarded(submitted)
        _check_finite(result.trajectories, *([] if result.feasibility is None else [result.feasibility]))
        return result, timing

    async def encode(self, items: list[dict[str, Any]], cancel: CancelToken | None = None,
                     timeout_s: float | None = None) -> list[Any]:
        fc = self._forecaster()
        batch = [EncodeItem(**kw) for kw in items]
        called = self._batcher().call(lambda: fc.encode(batch), self._timeout(timeout_s), cancel)
        results, _ = await self._guarded(called)
        for r in results:
            _check_finite(r.reconstruction)
        return results

    async def decode(self, histories: list[np.ndarray], tokens: list[np.ndarray],
                     cancel: CancelToken | None = None, timeout_s: float | None = None) -> list[np.ndarray]:
        fc = self._forecaster()
        call: Callable[[], list[np.ndarray]] = lambda: fc.decode(histories, tokens)  # noqa: E731
        results, _ = await self._guarded(self._batcher().call(call, self._timeout(timeout_s), cancel))
        _check_finite(*results)
        return results

    async def _guarded(self, awaitable: Any) -> Any:
        retry = self.settings.retry_after_s
        try:
            return await awaitable
        except QueueFull as exc:
            self.metrics.rejected.labels("queue_full").inc()
            raise overloaded(f"the request queue is full ({exc}); retry later", retry) from None
        except DeadlineExceeded as exc:
            self.metrics.rejected.labels("deadline").inc()
            raise ProblemError(503, f"deadline exceeded: {exc}", headers={"Retry-After": str(retry)},
                               kind="deadline-exceeded") from None
        except Cancelled as exc:
            raise ProblemError(499, f"the client went away ({exc.reason}); nothing was computed",
                               kind="client-closed") from None
        except BatcherClosed:
            raise ProblemError(503, "the service is shutting down", headers={"Retry-After": str(retry)},
                               kind="shutting-down") from None
        except ValueError as exc:
            # Validation should have caught this; the model's message still names the problem.
            raise invalid([field_error(["body"], str(exc))]) from None

    def not_ready(self, detail: str) -> ProblemError:
        """The 503 for a call that came before the model was loaded (or warmed up), with Retry-After."""
        return ProblemError(503, detail, headers={"Retry-After": str(self.settings.retry_after_s)},
                            kind="not-ready")

    def _timeout(self, caller_s: float | None = None) -> float:
        own = self.settings.request_timeout_s
        return own if caller_s is None else max(0.0, min(own, caller_s))

    def _batcher(self) -> Batcher:
        if self.batcher is None:
            raise self.not_ready("the model is not loaded yet")
        return self.batcher

    def _forecaster(self) -> Forecaster:
        if self.forecaster is None:
            raise self.not_ready("the model is not loaded yet")
        return self.forecaster

    def _observe_batch(self, stats: BatchStats) -> None:
        self.metrics.batch_requests.observe(stats.requests)
        self.metrics.batch_agents.observe(stats.agents)
        self.metrics.compute.observe(stats.seconds)

    def _observe_depth(self, depth: int) -> None:
        self.metrics.queue_depth.observe(depth)
        self.metrics.queue_now.set(depth)


def _check_finite(*arrays: np.ndarray) -> None:
    # JSON cannot carry NaN; a model that produced one is a server fault, reported as such.
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise RuntimeError("the model produced non-finite values")


def draw_seed() -> int:
    return secrets.randbits(63)
