"""Micro-batching of model calls on one worker thread.

Requests wait in one bounded FIFO queue. A collector task takes the oldest job; a batchable job
(a forecast) is merged with the batchable jobs queued behind it, up to ``max_batch_agents`` agents; a
solo job (encode, decode, warm-up) runs alone. A job that finds nothing queued behind it runs at once:
waiting would only add ``max_wait_ms`` to a lone request, and while the model is busy new requests
queue up and join the next call anyway. Only a batch that already holds several jobs (concurrent
traffic) waits, until its first job has waited ``max_wait_ms``, for more to join.
Every model call runs on a single worker thread, so the event loop never blocks and the model never
sees two calls at once. If a merged call raises, each job is re-run alone so that one bad request
fails only itself; since the model is deterministic per request, results do not depend on batching.

Dropping work nobody waits for. A job is dropped, never computed, when its answer stops being wanted
before the model starts on it:

- its ``CancelToken`` is cancelled: ``submit(..., cancel=token)`` / ``call(..., cancel=token)`` then raise
  ``Cancelled(reason)``. The token is how a front end says "my caller has gone": the HTTP middleware
  cancels it on ``http.disconnect`` (reason ``disconnected``), the gRPC servicer when its call is cancelled
  (``grpc_cancelled``); a WebSocket session cancels its pending frame's token when the socket closes;
- its deadline (``timeout_s``) passes: ``DeadlineExceeded`` (reason ``deadline``);
- the task awaiting it is cancelled: reason ``cancelled``, or the token's ``task_cancelled_reason``
  (gRPC cancels a call's task when its client cancels: ``CancelToken("grpc_cancelled")``).

A queued job is removed from the queue; a job already taken into a batch that is still being
assembled is skipped when the batch runs (cheap: nothing has been computed for it). Once the model call
has started, the job is computed and its result discarded. Every drop calls ``on_drop(reason)`` exactly
once, so a counter fed by it equals the requests that were not computed.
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


class Cancelled(Exception):
    """The request's ``CancelToken`` was cancelled before its answer came; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"cancelled: {reason}")
        self.reason = reason


class CancelToken:
    """Says that the answer to one request is no longer wanted, and why (for example ``"disconnected"``).

    Create it on the event loop that runs the batcher; ``cancel`` may be called from any thread. Only the
    first reason counts; cancelling twice is harmless. ``task_cancelled_reason`` is the reason counted when,
    instead, the task awaiting the job is cancelled before the token is.
    """

    def __init__(self, task_cancelled_reason: str = "cancelled") -> None:
        self.task_cancelled_reason = task_cancelled_reason
        self._loop = asyncio.get_running_loop()
        self._callbacks: list[Callable[[], None]] = []
        self.reason: str | None = None

    @property
    def cancelled(self) -> bool:
        return self.reason is not None

    def cancel(self, reason: str) -> None:
        try:
            on_loop = asyncio.get_running_loop() is self._loop
        except RuntimeError:  # another thread, with no loop of its own
            on_loop = False
        if on_loop:
            self._set(reason)
        elif not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._set, reason)

    def _set(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason
            for callback in list(self._callbacks):
                callback()

    def add_callback(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` on the token's loop when it is cancelled (only the first time)."""
        self._callbacks.append(callback)

    def remove_callback(self, callback: Callable[[], None]) -> None:
        if callback in self._callbacks:
            self._callbacks.remove(callback)


@dataclass(frozen=True)
class Timing:
    queue_ms: float  # from submission until its model call started
    compute_ms: float  # duration of that model call


@dataclass(eq=False)  # identity: deque.remove must find this job, not compare payloads (numpy arrays)
class _Job:
    payload: Any
    size: int  # agents, the unit of max_batch_agents
    solo: Callable[[], Any] | None  # set for unbatched calls
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)
    state: str = "queued"  # queued -> batched (taken, model not started) -> running; or dropped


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
                 on_depth: Callable[[int], None] | None = None,
                 on_drop: Callable[[str], None] | None = None) -> None:
        self._batch_fn = batch_fn
        self._max_agents = max_batch_agents
        self._max_wait = max_wait_ms / 1000.0
        self._max_queue = max_queue
        self._on_batch = on_batch or (lambda _: None)
        self._on_depth = on_depth or (lambda _: None)
        self._on_drop = on_drop or (lambda _: None)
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

    async def submit(self, payload: Any, size: int, timeout_s: float,
                     cancel: CancelToken | None = None) -> tuple[Any, Timing]:
        """Queue a batchable payload; returns its result and timing, or raises its own error
        (``Cancelled`` once ``cancel`` is cancelled before the model started on it)."""
        return await self._enqueue(_Job(payload, size, None, self._new_future()), timeout_s, cancel)

    async def call(self, fn: Callable[[], Any], timeout_s: float,
                   cancel: CancelToken | None = None) -> tuple[Any, Timing]:
        """Run ``fn()`` alone on the model thread, in queue order (``cancel`` as for ``submit``)."""
        return await self._enqueue(_Job(None, 0, fn, self._new_future()), timeout_s, cancel)

    def _new_future(self) -> asyncio.Future:
        return asyncio.get_running_loop().create_future()

    async def _enqueue(self, job: _Job, timeout_s: float, cancel: CancelToken | None) -> tuple[Any, Timing]:
        if self._closing:
            raise BatcherClosed("the service is shutting down")
        if cancel is not None and cancel.cancelled:
            self._on_drop(cancel.reason)  # gone before it was even queued
            raise Cancelled(cancel.reason)
        if len(self._queue) >= self._max_queue:
            raise QueueFull(f"{len(self._queue)} requests are already waiting")
        self._queue.append(job)
        self._on_depth(len(self._queue))
        self._wakeup.set()
        # One waiter woken by whichever comes first: the answer, the token, the deadline. Callbacks, not a
        # watcher task and asyncio.wait: no task, set or extra loop turn per request. The collector still
        # owns the job's future: waking up never cancels it.
        loop = asyncio.get_running_loop()
        woken = loop.create_future()

        def wake(_: object = None) -> None:
            if not woken.done():
                woken.set_result(None)

        job.future.add_done_callback(wake)
        timer = loop.call_later(timeout_s, wake)
        if cancel is not None:
            cancel.add_callback(wake)
        try:
            await woken
        except asyncio.CancelledError:
            self._drop(job, _task_cancelled_reason(cancel))
            raise
        finally:
            timer.cancel()
            job.future.remove_done_callback(wake)
            if cancel is not None:
                cancel.remove_callback(wake)
        if job.future.done():
            return job.future.result()
        if cancel is not None and cancel.cancelled:
            self._drop(job, cancel.reason)
            raise Cancelled(cancel.reason)
        self._drop(job, "deadline")
        raise DeadlineExceeded(f"no answer within {timeout_s:g} s")

    def _drop(self, job: _Job, reason: str) -> None:
        """Forget a job nobody waits for; it counts as dropped only if the model has not started on it."""
        if job.state == "queued":
            self._queue.remove(job)
            self._on_depth(len(self._queue))
        if job.state in ("queued", "batched"):
            job.state = "dropped"  # a batched job is skipped by _execute
            self._on_drop(reason)
        # "running": the model is computing it already; its result is discarded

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
        first.state = "batched"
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
                head.state = "batched"
                agents += head.size
                continue
            remaining = flush_at - time.perf_counter()
            if len(batch) == 1 or remaining <= 0 or self._closing:
                break  # a lone job does not wait for company that may never come
            self._wakeup.clear()
            try:
                await asyncio.wait_for(self._wakeup.wait(), remaining)
            except TimeoutError:
                break
        return batch

    async def _execute(self, batch: list[_Job]) -> None:
        batch = [job for job in batch if job.state == "batched"]  # skip jobs dropped while it was assembled
        if not batch:
            return
        for job in batch:
            job.state = "running"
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


def _task_cancelled_reason(cancel: CancelToken | None) -> str:
    if cancel is None:
        return "cancelled"
    return cancel.reason if cancel.reason is not None else cancel.task_cancelled_reason


def _guard(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - handed to the request that caused it
        return exc
