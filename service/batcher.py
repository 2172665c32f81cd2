"""Micro-batching of model calls on one worker thread.

Requests wait in one bounded FIFO queue. A collector task takes the oldest job; a batchable job
(a forecast) is merged with the batchable jobs behind it until the batch holds ``max_batch_agents``
agents or its first job has waited ``max_wait_ms``; a solo job (encode, decode, warm-up) runs alone.
Every model call runs on a single worker thread, so the event loop never blocks and the model never
sees two calls at once. If a merged call raises, each job is re-run alone so that one bad request
fails only itself; since the model is deterministic per request, results do not depend on batching.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

logger = logging.getLogger("reachcast.batcher")


class QueueFull(Exception):
    """The queue already holds ``max_queue`` requests."""


class DeadlineExceeded(Exception):
    """The request did not get its answer before its deadline."""


class BatcherClosed(Exception):
    """The batcher is shutting down and takes no new requests."""


@dataclass(frozen=True)
class Timing:
    queue_ms: float  # from submission until its model call started
    compute_ms: float  # duration of that model call


@dataclass
class _Job:
    payload: Any
    size: int  # agents, the unit of max_batch_agents
    solo: Callable[[], Any] | None  # set for unbatched calls
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


@dataclass(frozen=True)
class BatchStats:
    requests: int
    agents: int
    seconds: float


class Batcher:
    """``submit`` payloads for ``batch_fn(list[payload]) -> list[result]``, or ``call`` a function."""

    def __init__(self, batch_fn: Callable[[list[Any]], Sequence[Any]], *, max_batch_agents: int,
                 max_wait_ms: float, max_queue: int,
                 on_batch: Callable[[BatchStats], None] | None = None,
                 on_depth: Callable[[int], None] | None = None) -> None:
        self._batch_fn = batch_fn
        self._max_agents = max_batch_agents
        self._max_wait = max_wait_ms / 1000.0
        self._max_queue = max_queue
        self._on_batch = on_batch or (lambda _: None)
        self._on_depth = on_depth or (lambda _: None)
        self._queue: collections.deque[_Job] = collections.deque()
        self._wakeup = asyncio.Event()
        self._executor: ThreadPoolExecutor | None = None
        self._task: asyncio.Task | None = None
        self._closing = False

    @property
    def depth(self) -> int:
        return len(self._queue)

    async def start(self) -> None:
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="reachcast-model")
        self._task = asyncio.create_task(self._collect(), name="reachcast-batcher")

    async def stop(self) -> None:
        """Refuse new work, finish every queued job, then release the worker thread."""
        self._closing = True
        self._wakeup.set()
        if self._task is not None:
            await self._task
        if self._executor is not None:
            self._executor.shutdown(wait=True)

    async def submit(self, payload: Any, size: int, timeout_s: float) -> tuple[Any, Timing]:
        """Queue a batchable payload; returns its result and timing, or raises its own error."""
        return await self._enqueue(_Job(payload, size, None, self._new_future()), timeout_s)

    async def call(self, fn: Callable[[], Any], timeout_s: float) -> tuple[Any, Timing]:
        """Run ``fn()`` alone on the model thread, in queue order."""
        return await self._enqueue(_Job(None, 0, fn, self._new_future()), timeout_s)

    def _new_future(self) -> asyncio.Future:
        return asyncio.get_running_loop().create_future()

    async def _enqueue(self, job: _Job, timeout_s: float) -> tuple[Any, Timing]:
        if self._closing:
            raise BatcherClosed("the service is shutting down")
        if len(self._queue) >= self._max_queue:
            raise QueueFull(f"{len(self._queue)} requests are already waiting")
        self._queue.append(job)
        self._on_depth(len(self._queue))
        self._wakeup.set()
        try:
            # shield: a timeout must not cancel a future that the collector will still resolve.
            return await asyncio.wait_for(asyncio.shield(job.future), timeout_s)
        except TimeoutError:
            self._drop(job)
            raise DeadlineExceeded(f"no answer within {timeout_s:g} s") from None
        except asyncio.CancelledError:
            self._drop(job)  # the client went away; do not compute for nobody
            raise

    def _drop(self, job: _Job) -> None:
        try:
            self._queue.remove(job)
        except ValueError:
            pass  # already taken by the collector; its result is discarded
        self._on_depth(len(self._queue))

    async def _collect(self) -> None:
        while True:
            if not self._queue:
                if self._closing:
                    return
                self._wakeup.clear()
                await self._wakeup.wait()
                continue
            batch = await self._take_batch()
            self._on_depth(len(self._queue))
            await self._execute(batch)

    async def _take_batch(self) -> list[_Job]:
        first = self._queue.popleft()
        batch, agents = [first], first.size
        if first.solo is not None:
            return batch
        flush_at = first.enqueued + self._max_wait
        while agents < self._max_agents:
            if self._queue:
                head = self._queue[0]
                if head.solo is not None or agents + head.size > self._max_agents:
                    break  # keep FIFO order: the head waits for the next call
                batch.append(self._queue.popleft())
                agents += head.size
                continue
            remaining = flush_at - time.perf_counter()
            if remaining <= 0 or self._closing:
                break
            self._wakeup.clear()
            try:
                await asyncio.wait_for(self._wakeup.wait(), remaining)
            except TimeoutError:
                break
        return batch

    async def _execute(self, batch: list[_Job]) -> None:
        loop = asyncio.get_running_loop()
        start = time.perf_counter()
        try:
            outcomes = await loop.run_in_executor(self._executor, self._run, batch)
        except Exception as exc:  # noqa: BLE001 - _run catches per job; this is a broken executor
            outcomes = [exc] * len(batch)
        seconds = time.perf_counter() - start
        self._on_batch(BatchStats(len(batch), sum(j.size for j in batch), seconds))
        for job, outcome in zip(batch, outcomes, strict=True):
            if job.future.done():
                continue
            if isinstance(outcome, BaseException):
                job.future.set_exception(outcome)
            else:
                timing = Timing((start - job.enqueued) * 1000.0, seconds * 1000.0)
                job.future.set_result((outcome, timing))

    def _run(self, batch: list[_Job]) -> list[Any]:
        """On the worker thread: results (or exceptions) in batch order."""
        if batch[0].solo is not None:
            return [_guard(batch[0].solo)]
        merged = _guard(lambda: list(self._batch_fn([j.payload for j in batch])))
        if not isinstance(merged, BaseException) and len(merged) == len(batch):
            return merged
        if len(batch) == 1:
            return [merged if isinstance(merged, BaseException) else ValueError("bad batch result")]
        logger.info("a batch of %d requests failed (%s); running them one by one", len(batch), merged)
        return [_guard(lambda j=j: self._batch_fn([j.payload])[0]) for j in batch]


def _guard(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - handed to the request that caused it
        return exc
