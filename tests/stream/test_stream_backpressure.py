"""A client that stops reading: frames are skipped, never queued; SIGTERM: forecasts in flight finish, then 1001."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests.reliability.procs import ServeProcess
from tests.stream.conftest import frame, open_stream, recv, send, walker, ws_url

AGENTS = 16


def scene(t):
    return {f"a{i}": walker(i)(t) for i in range(AGENTS)}


def test_a_client_that_stops_reading_gets_skips_not_a_queue(server):
    # Large answers (64 samples x 16 agents, ~1 MB of JSON each) fill the socket buffers within a few
    # forecasts; after that the server must drop frames rather than keep their forecasts for later.
    sent = 150
    with open_stream(server, num_samples=64, seed=3, connect_options={"max_queue": 1}) as (ws, _):
        # max_queue=1: the client library itself stops reading from the socket after one message.
        for k in range(sent):
            send(ws, frame(round(0.05 * k, 6), scene(0.05 * k)))
            time.sleep(0.01)
        time.sleep(1.0)  # let the last tick finish
        forecasts, skipped, last_t = 0, 0, None
        while last_t != round(0.05 * (sent - 1), 6):
            msg = recv(ws, timeout=30)
            assert msg["type"] == "forecast", msg
            forecasts += 1
            skipped += msg["skipped"]
            last_t = msg["t"]
    # Every frame is either answered or counted as skipped, and most were skipped: the server held at most
    # one pending frame (plus what the socket buffers held) instead of 150 forecasts.
    assert forecasts + skipped == sent
    assert skipped > sent / 2, (forecasts, skipped)


def test_sigterm_finishes_forecasts_in_flight_then_closes_1001(tiny_checkpoint, tmp_path):
    env = {"REACHCAST_MAX_WAIT_MS": "0", "REACHCAST_MAX_BATCH_AGENTS": str(AGENTS)}
    with ServeProcess(tiny_checkpoint, tmp_path, env=env) as proc:
        proc.wait_ready()
        url = ws_url(proc)
        results: dict[int, dict] = {}
        sent = threading.Barrier(4)

        def client(n):
            got: list[dict] = []
            with connect(url, open_timeout=30) as ws:
                ws.send(json.dumps({"type": "hello", "num_samples": 32, "num_tokens": 4, "seed": n}))
                assert recv(ws)["type"] == "ready"
                for k in range(2):  # history for everyone, in lockstep
                    send(ws, frame(0.4 * k, scene(0.4 * k)))
                    got.append(recv(ws))
                send(ws, frame(0.8, scene(0.8)))  # its forecast is in flight when the signal lands
                sent.wait(30)
                try:
                    while True:
                        got.append(json.loads(ws.recv(timeout=60)))
                except ConnectionClosed:
                    pass
                results[n] = {"messages": got, "code": ws.close_code}

        threads = [threading.Thread(target=client, args=(n,)) for n in range(3)]
        for t in threads:
            t.start()
        sent.wait(60)
        code = proc.terminate(timeout_s=60)
        for t in threads:
            t.join(60)
    assert code == 0
    assert sorted(results) == [0, 1, 2]
    for r in results.values():
        assert r["code"] == 1001
        last = r["messages"][-1]
        assert last["type"] == "forecast" and last["t"] == pytest.approx(0.8) and len(last["forecasts"]) == AGENTS


def test_a_closed_socket_drops_its_queued_tick_uncomputed(tiny_checkpoint):
    # A lone request runs at once, so hold the model thread with a solo job: the tick then waits in the
    # batcher's queue long enough to see the socket close first.
    from service.settings import Settings
    from tests.live_server import LiveServer
    from tests.stream.test_stream_protocol import metric

    with LiveServer(Settings(checkpoint=str(tiny_checkpoint), warmup=False)) as live:
        name = 'reachcast_cancelled_total{reason="disconnected"}'
        batcher = live.server.config.app.state.service.batcher
        release = threading.Event()
        before = metric(live, name)
        with open_stream(live, num_samples=2) as (ws, _):
            send(ws, frame(0.0, scene(0.0)))
            assert recv(ws)["waiting"]  # t=0: nobody has history yet, answered without the model
            hold = asyncio.run_coroutine_threadsafe(batcher.call(lambda: release.wait(30), 60),
                                                    batcher._task.get_loop())
            batches = metric(live, "reachcast_batch_requests_count")
            send(ws, frame(0.4, scene(0.4)))
            deadline = time.monotonic() + 10
            while batcher.depth < 1:  # the t=0.4 tick is now waiting in the batcher, behind the hold
                assert time.monotonic() < deadline, "the tick never reached the batcher"
                time.sleep(0.05)
        deadline = time.monotonic() + 10
        try:
            while metric(live, name) < before + 1:
                assert time.monotonic() < deadline, "the tick was not dropped"
                time.sleep(0.05)
        finally:
            release.set()
        hold.result(30)
        time.sleep(0.5)  # the model is free again: nothing is computed for the dropped tick
        assert metric(live, "reachcast_batch_requests_count") == batches + 1  # the hold alone
