"""SIGTERM under load: `reachcast serve` finishes every request it accepted, then exits 0 in bounded time.

The process is a real subprocess, so this is the signal path Docker and Kubernetes use (STOPSIGNAL SIGTERM).
"""

from __future__ import annotations

import re
import signal
import socket
import threading
import time

import httpx

from service.cli import GRACEFUL_SHUTDOWN_S
from tests.reliability.procs import ServeProcess, port_answers

IN_FLIGHT = 6  # requests on the wire when the signal lands
EXIT_WITHIN_S = GRACEFUL_SHUTDOWN_S + 10  # the documented grace, plus the lifespan shutdown and slack


def heavy_body(seed: int) -> dict:
    agents = [{"id": f"a{i}", "history": [[0.4 * t, 0.2 * i + 0.05 * t] for t in range(8)]} for i in range(8)]
    return {"agents": agents, "num_samples": 32, "num_tokens": 6, "seed": seed}


def queue_depth(url: str) -> float:
    text = httpx.get(url + "/metrics", timeout=5).text
    found = re.search(r"^reachcast_queue_depth_current (\S+)$", text, re.M)
    return float(found.group(1)) if found else 0.0


def send_connected(url: str, seeds: range, results: dict[int, httpx.Response | Exception]) -> list[threading.Thread]:
    """A thread per seed that posts ``heavy_body(seed)`` on a connection it opened first; returns once every
    connection is open, so the listener that SIGTERM closes cannot refuse one (a request still connecting
    then was refused, more often the sooner the server queued the others)."""
    opened = threading.Barrier(len(seeds) + 1)

    def send(seed: int) -> None:
        with httpx.Client(base_url=url, timeout=120) as client:
            try:
                client.get("/livez")
            finally:
                opened.wait()
            try:
                results[seed] = client.post("/v1/forecast", json=heavy_body(seed))
            except httpx.HTTPError as exc:
                results[seed] = exc

    threads = [threading.Thread(target=send, args=(s,)) for s in seeds]
    for t in threads:
        t.start()
    opened.wait(30)
    return threads


def wait_until_queued(url: str, depth: int, timeout_s: float = 30.0) -> None:
    # One batch computes while the others wait: then they are in flight for sure, not still connecting.
    deadline = time.monotonic() + timeout_s
    while queue_depth(url) < depth:
        assert time.monotonic() < deadline, f"requests never queued up to {depth}"
        time.sleep(0.02)


def test_sigterm_mid_load_finishes_requests_in_flight_and_exits_0(tiny_checkpoint, tmp_path):
    # One request per model call, so that requests stay queued long enough to be caught by the signal.
    env = {"REACHCAST_MAX_BATCH_AGENTS": "8", "REACHCAST_MAX_WAIT_MS": "0"}
    with ServeProcess(tiny_checkpoint, tmp_path, env=env) as server:
        server.wait_ready()
        results: dict[int, httpx.Response | Exception] = {}
        threads = send_connected(server.url, range(IN_FLIGHT), results)
        wait_until_queued(server.url, 2)
        signalled = time.monotonic()
        code = server.terminate(timeout_s=EXIT_WITHIN_S)
        stop_s = time.monotonic() - signalled
        for t in threads:
            t.join(30)
        logs = server.logs()
    assert code == 0, logs
    assert stop_s < EXIT_WITHIN_S
    print(f"SIGTERM with {IN_FLIGHT} requests in flight: exit {code} after {stop_s:.2f} s")
    for seed in range(IN_FLIGHT):
        r = results[seed]
        assert isinstance(r, httpx.Response), f"request {seed}: {r!r}"
        assert r.status_code == 200, r.text
        forecasts = r.json()["forecasts"]
        assert len(forecasts) == 8 and all(len(f["trajectories"]) == 32 for f in forecasts)
    assert "Finished server process" in logs and "Traceback" not in logs
    assert not port_answers(server.port)


def test_sigterm_when_idle_exits_0_promptly(tiny_checkpoint, tmp_path):
    with ServeProcess(tiny_checkpoint, tmp_path) as server:
        server.wait_ready()
        started = time.monotonic()
        code = server.terminate(timeout_s=EXIT_WITHIN_S)
        assert code == 0, server.logs()
        assert time.monotonic() - started < 10


def test_sigterm_stops_accepting_at_once_while_in_flight_requests_finish(tiny_checkpoint, tmp_path):
    # Before: uvicorn noticed the signal on its next 0.1 s tick, and connections made meanwhile were served.
    env = {"REACHCAST_MAX_BATCH_AGENTS": "8", "REACHCAST_MAX_WAIT_MS": "0"}
    with ServeProcess(tiny_checkpoint, tmp_path, env=env) as server:
        server.wait_ready()
        sent: dict[int, httpx.Response | Exception] = {}
        threads = send_connected(server.url, range(3), sent)
        wait_until_queued(server.url, 1)  # the server has work to finish, so it stays up a while
        server.proc.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        time.sleep(0.02)  # the signal's delivery; uvicorn alone would still accept for up to 0.1 s
        attempts = []
        while time.monotonic() - signalled < 0.3 and server.proc.poll() is None:
            try:
                with socket.create_connection(("127.0.0.1", server.port), timeout=1) as sock:
                    sock.sendall(b"GET /livez HTTP/1.1\r\nHost: t\r\n\r\n")
                    attempts.append(sock.recv(100) or b"closed")
            except OSError as exc:  # refused: nobody listens any more
                attempts.append(exc)
            time.sleep(0.005)
        # Wait, do not signal again: a second SIGTERM that lands while the process is already exiting
        # (handlers restored) kills it with -15 on a busy machine, which says nothing about the server.
        code = server.proc.wait(EXIT_WITHIN_S)
        for t in threads:
            t.join(30)
    results = list(sent.values())
    answered = [a for a in attempts if isinstance(a, bytes) and a.startswith(b"HTTP/")]
    print(f"after SIGTERM: {len(attempts)} connection attempts in 0.02-0.3 s, {len(answered)} answered")
    assert attempts and answered == [], attempts
    assert code == 0
    assert len(results) == 3 and all(isinstance(r, httpx.Response) and r.status_code == 200 for r in results), results
