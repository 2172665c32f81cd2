"""Stream tests: a real server on 127.0.0.1 with the tiny checkpoint, and raw WebSocket clients."""

from __future__ import annotations

import contextlib
import json

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from service.settings import Settings
from tests.live_server import LiveServer

MAX_AGENTS = 16
MAX_BODY = 200_000


@pytest.fixture(scope="package")
def server(tiny_checkpoint):
    settings = Settings(checkpoint=str(tiny_checkpoint), max_wait_ms=5, max_agents=MAX_AGENTS, max_samples=64,
                        max_body_bytes=MAX_BODY, max_streams=8)
    with LiveServer(settings) as live:
        yield live


@pytest.fixture(scope="package")
def info(server):
    return httpx.get(server.url + "/v1/model", timeout=30).json()


def ws_url(server) -> str:
    return server.url.replace("http://", "ws://") + "/v1/stream"


@contextlib.contextmanager
def open_stream(server, headers=None, connect_options=None, **hello):
    """A connected socket that has had its ready message: yields (socket, ready)."""
    with connect(ws_url(server), additional_headers=headers, open_timeout=30, **(connect_options or {})) as ws:
        ws.send(json.dumps({"type": "hello", **hello}))
        ready = json.loads(ws.recv(timeout=30))
        assert ready["type"] == "ready", ready
        yield ws, ready


def send(ws, message) -> None:
    ws.send(json.dumps(message))


def recv(ws, timeout=60):
    return json.loads(ws.recv(timeout=timeout))


def frame(t, agents):
    return {"type": "frame", "t": t, "agents": [{"id": i, "x": x, "y": y} for i, (x, y) in agents.items()]}


def walker(i: int):
    """Agent i's position at time t: a smooth curved walk (meters)."""
    def at(t: float) -> tuple[float, float]:
        return (float(1.2 * t + i), float(0.3 * i * t + 0.2 * np.sin(t + i)))
    return at


def post_forecast(server, tracks, **options):
    """POST /v1/forecast with each track's points as history and their times as timestamps."""
    agents = [{"id": i, "history": [[x, y] for _, x, y in pts], "timestamps": [t for t, _, _ in pts]}
              for i, pts in tracks.items()]
    r = httpx.post(server.url + "/v1/forecast", json={"agents": agents, **options}, timeout=60)
    assert r.status_code == 200, r.text
    return r.json()


def assert_same_forecasts(streamed, posted):
    assert [f["id"] for f in streamed] == [f["id"] for f in posted]
    for s, p in zip(streamed, posted, strict=True):
        assert s["tokens"] == p["tokens"]
        np.testing.assert_allclose(s["trajectories"], p["trajectories"], atol=1e-9)
        if p["feasibility"] is None:  # a model without reachable sets (the tiny one): null in both
            assert s["feasibility"] is None
        else:
            np.testing.assert_allclose(s["feasibility"], p["feasibility"], atol=1e-12)
        assert s["weights"] == p["weights"]
