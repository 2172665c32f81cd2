"""Slow clients on a live server (real uvicorn on 127.0.0.1, raw sockets): a request head or body that trickles
in is answered 408 and closed within REACHCAST_CLIENT_TIMEOUT_S (+2 s), a silent connection is closed, past
max_connections a request gets 503, and normal requests keep their latency meanwhile (issue 17, part 2).
"""

from __future__ import annotations

import json
import socket
import statistics
import threading
import time

import httpx
import pytest

from service.settings import Settings
from tests.live_server import LiveServer
from tests.reliability.procs import metric

CLIENT_TIMEOUT_S = 1.5
CLOSED_WITHIN_S = CLIENT_TIMEOUT_S + 2.0
MAX_CONNECTIONS = 60
PARTIAL_HEADS = 30
TRICKLED_BODIES = 10
NORMAL = {"agents": [{"id": "a", "history": [[0.4 * t, 0.1 * t] for t in range(8)]}], "num_samples": 4, "seed": 1}


@pytest.fixture(scope="module")
def live(tiny_checkpoint):
    settings = Settings(checkpoint=str(tiny_checkpoint), client_timeout_s=CLIENT_TIMEOUT_S,
                        max_connections=MAX_CONNECTIONS)
    with LiveServer(settings) as server:
        yield server


class Slow(threading.Thread):
    """One raw connection that sends ``first``, then ``drip`` every ``every_s`` until the server answers or
    closes; records when that happened and what came back."""

    def __init__(self, port: int, first: bytes, drip: bytes = b"", every_s: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=CLOSED_WITHIN_S + 5)
        self.first, self.drip, self.every_s = first, drip, every_s
        self.reply = b""
        self.closed_after_s: float | None = None

    def run(self) -> None:
        started = time.monotonic()
        self.sock.sendall(self.first)
        self.sock.setblocking(False)
        try:
            while time.monotonic() - started < CLOSED_WITHIN_S + 5:
                try:
                    chunk = self.sock.recv(65536)
                    if not chunk:
                        break  # the server closed the connection
                    self.reply += chunk
                except BlockingIOError:
                    if self.drip:
                        self.sock.send(self.drip)
                    time.sleep(self.every_s)
        except OSError:
            pass  # reset or broken pipe: closed by the server, after its answer
        self.closed_after_s = time.monotonic() - started
        self.sock.close()


def latencies(url: str, n: int = 6) -> list[float]:
    out = []
    with httpx.Client(base_url=url, timeout=30) as client:
        for _ in range(n):
            started = time.perf_counter()
            assert client.post("/v1/forecast", json=NORMAL).status_code == 200
            out.append(time.perf_counter() - started)
    return out


def assert_408(slow: Slow) -> None:
    assert slow.closed_after_s is not None and slow.closed_after_s < CLOSED_WITHIN_S, slow.closed_after_s
    head, _, payload = slow.reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 408"), slow.reply[:200]
    assert b"application/problem+json" in head.lower() and b"connection: close" in head.lower()
    problem = json.loads(payload)
    assert problem["status"] == 408 and problem["type"].endswith("/request-timeout")


def test_partial_heads_and_trickled_bodies_are_cut_off_and_others_keep_their_latency(live):
    baseline = statistics.median(latencies(live.url))
    heads = [Slow(live.port, b"POST /v1/forecast HTTP/1.1\r\nHost: t\r\nX-Slow: ", drip=b"a") for _ in
             range(PARTIAL_HEADS)]
    bodies = [Slow(live.port, b"POST /v1/forecast HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                              b"Content-Length: 1048576\r\n\r\n{", drip=b" " * 256) for _ in range(TRICKLED_BODIES)]
    silent = [Slow(live.port, b"") for _ in range(5)]
    for s in heads + bodies + silent:
        s.start()
    during = statistics.median(latencies(live.url))
    for s in heads + bodies + silent:
        s.join(CLOSED_WITHIN_S + 10)
    print(f"{PARTIAL_HEADS} partial heads closed after {max(s.closed_after_s for s in heads):.2f} s, "
          f"{TRICKLED_BODIES} trickled bodies after {max(s.closed_after_s for s in bodies):.2f} s (timeout "
          f"{CLIENT_TIMEOUT_S} s); normal request median {baseline * 1000:.0f} ms before, "
          f"{during * 1000:.0f} ms during")
    for s in heads + bodies:
        assert_408(s)
    for s in silent:  # nothing was asked, so nothing is answered: just closed
        assert s.reply == b"" and s.closed_after_s < CLOSED_WITHIN_S
    assert during < 3 * baseline + 0.2
    text = httpx.get(live.url + "/metrics").text
    assert metric(text, "reachcast_client_timeouts_total", phase="headers") >= PARTIAL_HEADS
    assert metric(text, "reachcast_client_timeouts_total", phase="body") >= TRICKLED_BODIES
    assert metric(text, "reachcast_client_timeouts_total", phase="idle") >= len(silent)


def test_a_whole_request_in_time_is_served_even_when_sent_slowly(live):
    payload = json.dumps(NORMAL).encode()
    request = (b"POST /v1/forecast HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nConnection: close\r\n"
               b"Content-Length: " + str(len(payload)).encode() + b"\r\n\r\n" + payload)
    with socket.create_connection(("127.0.0.1", live.port), timeout=30) as sock:
        for i in range(0, len(request), len(request) // 4 + 1):  # four pieces over ~0.6 s, within the timeout
            sock.sendall(request[i:i + len(request) // 4 + 1])
            time.sleep(0.2)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 200"), reply[:200]


def test_past_max_connections_a_request_gets_503_then_service_resumes(live):
    idle = [socket.create_connection(("127.0.0.1", live.port)) for _ in range(MAX_CONNECTIONS)]
    try:
        time.sleep(0.3)  # let the server accept them all
        r = httpx.post(live.url + "/v1/forecast", json=NORMAL, timeout=30)
        assert r.status_code == 503, r.text
        assert r.headers["content-type"].startswith("application/problem+json") and "retry-after" in r.headers
        assert r.headers["connection"] == "close"
    finally:
        for s in idle:
            s.close()
    time.sleep(0.3)
    assert httpx.post(live.url + "/v1/forecast", json=NORMAL, timeout=30).status_code == 200
    assert metric(httpx.get(live.url + "/metrics").text, "reachcast_connections_refused_total") >= 1
