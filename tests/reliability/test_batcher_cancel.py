"""The batcher's drop path with a real (small, deterministic) batch function: a job nobody waits for any more
is never computed, and every drop is reported once with its reason. The live-server versions (HTTP disconnect,
gRPC cancel) are in test_abandoned.py."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from service.batcher import Batcher, Cancelled, CancelToken, DeadlineExceeded


class Squares:
    """Squares numbers, recording every payload it computed; ``gate`` holds a call until it is set."""

    def __init__(self) -> None:
        self.computed: list[int] = []
        self.gate = threading.Event()
        self.gate.set()

    def __call__(self, payloads):
        self.gate.wait(10)
        self.computed.extend(payloads)
        return [p * p for p in payloads]


@pytest.fixture
def squares() -> Squares:
    return Squares()


@pytest.fixture
def drops() -> list[str]:
    """Every drop reason the batcher reported, in order."""
    return []


@pytest.fixture
def runner():
    """One event loop for a test and its fixtures (the batcher's collector task lives across ``run`` calls)."""
    with asyncio.Runner() as loop:
        yield loop


@pytest.fixture
def run(runner):
    """Run a coroutine on the test's loop, bounded so that a stuck batcher fails the test instead of hanging."""
    return lambda coro: runner.run(asyncio.wait_for(coro, 20))


@pytest.fixture
def batcher(request, run, squares, drops):
    """A started batcher over ``squares``: one agent per batch and no wait, unless parametrized with
    ``{"wait_ms": ..., "max_agents": ...}``; stopped (its gate opened first) after the test."""
    options = {"wait_ms": 0, "max_agents": 1, **getattr(request, "param", {})}

    async def start() -> Batcher:
        b = Batcher(squares, max_batch_agents=options["max_agents"], max_wait_ms=options["wait_ms"], max_queue=100,
                    on_drop=drops.append)
        await b.start()
        return b

    b = run(start())
    yield b
    squares.gate.set()
    run(b.stop())


@pytest.fixture
def blocker(run, batcher, squares):
    """The task of a job (payload 1) that holds the model thread, so the jobs submitted after it stay queued;
    it finishes once the test opens ``squares.gate``."""

    async def block() -> asyncio.Task:
        squares.gate.clear()
        task = asyncio.create_task(batcher.submit(1, 1, 10))
        await asyncio.sleep(0.05)
        return task

    return run(block())


def test_cancelled_queued_jobs_are_not_computed_and_counted_once(run, batcher, blocker, squares, drops):
    async def main():
        tokens = [CancelToken() for _ in range(5)]
        waiting = [asyncio.create_task(batcher.submit(10 + i, 1, 10, cancel=t)) for i, t in enumerate(tokens)]
        kept = asyncio.create_task(batcher.submit(2, 1, 10, cancel=CancelToken()))
        await asyncio.sleep(0.05)
        assert batcher.depth == 6
        for t in tokens:
            t.cancel("disconnected")
            t.cancel("again")  # only the first reason counts
        outcomes = await asyncio.gather(*waiting, return_exceptions=True)
        assert batcher.depth == 1  # removed from the queue at once, not when the model gets to them
        squares.gate.set()
        results = [(await blocker)[0], (await kept)[0]]
        await batcher.stop()
        return outcomes, results

    outcomes, results = run(main())
    assert all(isinstance(o, Cancelled) and o.reason == "disconnected" for o in outcomes)
    assert results == [1, 4]
    assert squares.computed == [1, 2]
    assert drops == ["disconnected"] * 5


@pytest.mark.parametrize("batcher", [{"wait_ms": 200, "max_agents": 10}], indirect=True)  # waits for company
def test_a_job_dropped_while_its_batch_is_assembled_is_skipped(run, batcher, squares, drops):
    async def main():
        token = CancelToken()
        gone = asyncio.create_task(batcher.submit(3, 1, 10, cancel=token))
        stays = asyncio.create_task(batcher.submit(4, 1, 10))
        await asyncio.sleep(0.05)
        assert batcher.depth == 0  # both taken into the batch being assembled
        token.cancel("disconnected")
        with pytest.raises(Cancelled):
            await gone
        result = (await stays)[0]
        await batcher.stop()
        return result

    assert (run(main()), drops) == (16, ["disconnected"])
    assert squares.computed == [4]


def test_a_job_the_model_already_computes_is_not_counted_as_dropped(run, batcher, squares, drops):
    async def main():
        squares.gate.clear()
        token = CancelToken()
        task = asyncio.create_task(batcher.submit(5, 1, 10, cancel=token))
        await asyncio.sleep(0.05)  # the model thread holds it now
        token.cancel("disconnected")
        with pytest.raises(Cancelled):
            await task
        squares.gate.set()
        await batcher.stop()

    run(main())
    assert drops == []
    assert squares.computed == [5]  # computed, its result discarded: not a drop


def test_deadline_task_cancel_and_a_token_cancelled_before_submit(run, batcher, blocker, squares, drops):
    async def main():
        with pytest.raises(DeadlineExceeded):
            await batcher.submit(6, 1, 0.05)
        grpc_like = asyncio.create_task(batcher.submit(7, 1, 10, cancel=CancelToken("grpc_cancelled")))
        plain = asyncio.create_task(batcher.submit(8, 1, 10))
        await asyncio.sleep(0.05)
        grpc_like.cancel()
        plain.cancel()
        await asyncio.gather(grpc_like, plain, return_exceptions=True)
        early = CancelToken()
        early.cancel("disconnected")
        with pytest.raises(Cancelled):
            await batcher.submit(9, 1, 10, cancel=early)
        squares.gate.set()
        await blocker
        await batcher.stop()

    run(main())
    assert drops == ["deadline", "grpc_cancelled", "cancelled", "disconnected"]
    assert squares.computed == [1]


def test_cancel_from_another_thread(run, batcher, blocker, squares, drops):
    async def main():
        token = CancelToken()
        task = asyncio.create_task(batcher.submit(2, 1, 10, cancel=token))
        await asyncio.sleep(0.01)
        started_at = time.perf_counter()
        threading.Thread(target=token.cancel, args=("grpc_cancelled",)).start()
        with pytest.raises(Cancelled):
            await task
        elapsed = time.perf_counter() - started_at
        squares.gate.set()
        await blocker
        await batcher.stop()
        return elapsed

    elapsed = run(main())
    assert drops == ["grpc_cancelled"] and elapsed < 5
