"""Bad messages are answered in band and the session stays open; limits close with the documented codes."""

from __future__ import annotations

import json
import re
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from service.settings import Settings
from tests.live_server import LiveServer
from tests.stream.conftest import MAX_AGENTS, MAX_BODY, frame, open_stream, recv, send, ws_url

KEY = "stream-secret"


def still_forecasts(ws, t):
    send(ws, frame(t, {"a": (t, 0.0)}))
    msg = recv(ws)
    assert msg["type"] == "forecast" and msg["t"] == t, msg


def closed_with(ws, timeout=30):
    with pytest.raises(ConnectionClosed):
        while True:
            ws.recv(timeout=timeout)
    return ws.close_code, ws.close_reason


def error_of(ws, raw):
    ws.send(raw)
    msg = recv(ws)
    assert msg["type"] == "error" and msg["status"] == 422 and msg["detail"], msg
    return [tuple(e["loc"]) for e in msg["errors"]]


@pytest.mark.parametrize(("raw", "loc"), [
    ("{not json", ("message",)),
    ("[1, 2]", ("message",)),
    (json.dumps({"type": "nope"}), ("message", "type")),
    (json.dumps({"type": "frame", "agents": []}), ("frame", "t")),
    (json.dumps({"type": "frame", "t": 9.0, "agents": [{"id": "a", "x": 1.0}]}), ("frame", "agents", 0, "y")),
    ('{"type": "frame", "t": 9.0, "agents": [{"id": "a", "x": NaN, "y": 0}]}', ("frame", "agents", 0, "x")),
    (json.dumps({"type": "frame", "t": 9.0, "agents": [{"id": "a", "x": 1e7, "y": 0}]}), ("frame", "agents", 0, "x")),
    (json.dumps(frame(9.0, {f"a{i}": (i, 0.0) for i in range(MAX_AGENTS + 1)})), ("frame", "agents")),
    (json.dumps({"type": "frame", "t": 9.0, "agents": [{"id": "a", "x": 0, "y": 0}] * 2}),
     ("frame", "agents", 1, "id")),
    (json.dumps({"type": "frame", "t": 1.0, "agents": []}), ("frame", "t")),  # not after t=1.0
    (json.dumps({"type": "frame", "t": 0.5, "agents": []}), ("frame", "t")),  # going back
    (json.dumps({"type": "hello"}), ("hello",)),  # a second hello
])
def test_bad_message_gets_an_error_and_the_session_stays_open(server, raw, loc):
    with open_stream(server, num_samples=2, seed=1) as (ws, _):
        still_forecasts(ws, 1.0)
        assert loc in error_of(ws, raw)
        still_forecasts(ws, 10.0)


def test_frame_before_hello_and_bad_hello_options(server, info):
    with connect(ws_url(server)) as ws:
        assert ("message", "type") in error_of(ws, json.dumps(frame(0.0, {"a": (0, 0)})))
        assert ("hello", "num_samples") in error_of(ws, json.dumps({"type": "hello", "num_samples": 0}))
        assert ("hello", "num_samples") in error_of(ws, json.dumps({"type": "hello", "num_samples": 65}))
        too_long = info["max_tokens"] + 1
        assert ("hello", "num_tokens") in error_of(ws, json.dumps({"type": "hello", "num_tokens": too_long}))
        assert ("hello", "bogus") in error_of(ws, json.dumps({"type": "hello", "bogus": 1}))
        assert ("hello", "track_timeout_s") in error_of(ws, json.dumps({"type": "hello", "track_timeout_s": -1}))
        ws.send(json.dumps({"type": "hello", "num_samples": 2}))
        assert recv(ws)["type"] == "ready"  # the session was open all along


def test_oversize_message_closes_1009(server):
    with open_stream(server) as (ws, _):
        ws.send(json.dumps({"type": "frame", "t": 0.0, "agents": [], "pad": "x" * MAX_BODY}))
        code, _ = closed_with(ws)
    assert code == 1009


@pytest.fixture(scope="module")
def guarded(tiny_checkpoint):
    """A server with an API key and room for two sessions."""
    settings = Settings(checkpoint=str(tiny_checkpoint), api_key=KEY, max_streams=2, warmup=False)
    with LiveServer(settings) as live:
        yield live


def test_model_info_reports_max_streams(guarded):
    r = httpx.get(guarded.url + "/v1/model", headers={"Authorization": f"Bearer {KEY}"}, timeout=30)
    assert r.json()["limits"]["max_streams"] == 2


@pytest.mark.parametrize("hello", [{"type": "hello"}, {"type": "hello", "api_key": "wrong"}])
def test_missing_or_wrong_key_error_then_1008(guarded, hello):
    with connect(ws_url(guarded)) as ws:
        ws.send(json.dumps(hello))
        msg = recv(ws)
        assert msg["type"] == "error" and msg["status"] == 401
        assert closed_with(ws)[0] == 1008


def test_key_in_hello_or_in_header(guarded):
    with open_stream(guarded, api_key=KEY) as (ws, _):
        still_forecasts(ws, 0.0)
    with open_stream(guarded, headers={"Authorization": f"Bearer {KEY}"}) as (ws, _):
        still_forecasts(ws, 0.0)


def test_too_many_sessions_1013_with_retry_after(guarded):
    with open_stream(guarded, api_key=KEY), open_stream(guarded, api_key=KEY):
        with connect(ws_url(guarded)) as third:
            code, reason = closed_with(third)
        assert code == 1013 and re.match(r"Retry-After: \d+", reason), reason
    deadline = time.monotonic() + 10  # the two closed: room again
    while True:
        try:
            with open_stream(guarded, api_key=KEY):
                break
        except ConnectionClosed:
            assert time.monotonic() < deadline
            time.sleep(0.05)


def metric(server, name):
    text = httpx.get(server.url + "/metrics", timeout=30).text
    found = re.search(rf"^{name} (\S+)$", text, re.M)
    return float(found.group(1)) if found else 0.0


def test_100_sessions_opened_and_closed(server):
    opened = metric(server, "reachcast_stream_sessions_opened_total")
    for k in range(100):
        with open_stream(server, num_samples=1, seed=k) as (ws, ready):
            assert ready["seed"] == k
            if k % 10 == 0:
                still_forecasts(ws, 0.0)
    assert metric(server, "reachcast_stream_sessions_opened_total") == opened + 100
    deadline = time.monotonic() + 10
    while metric(server, "reachcast_stream_sessions") != 0:
        assert time.monotonic() < deadline, "sessions left open"
        time.sleep(0.05)
    assert metric(server, "reachcast_stream_frames_total") >= 10
    assert metric(server, "reachcast_stream_tick_seconds_count") >= 10
