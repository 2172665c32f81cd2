"""gRPC ``Stream``: the same messages as the WebSocket, and the same forecasts for the same frames."""

from __future__ import annotations

import json
import queue

import grpc
import pytest
from websockets.sync.client import connect

from clients.proto import reachcast_pb2 as pb
from clients.proto import reachcast_pb2_grpc as pb_grpc

HELLO = {"type": "hello", "num_samples": 3, "seed": 21}


def frames(n=12):
    return [{"type": "frame", "t": round(0.15 * k, 6),
             "agents": [{"id": f"p{i}", "x": 0.9 * 0.15 * k + i, "y": 0.1 * i * k} for i in range(3)]}
            for k in range(n)]


class GrpcSession:
    """A Stream call driven message by message (a queue feeds the request iterator)."""

    def __init__(self, target):
        self.channel = grpc.insecure_channel(target)
        self.outbox: queue.Queue = queue.Queue()
        self.replies = pb_grpc.ReachcastStub(self.channel).Stream(iter(self.outbox.get, None), timeout=60)

    def send(self, message):
        self.outbox.put(pb.StreamMessage(json=json.dumps(message)))

    def recv(self):
        return json.loads(next(self.replies).json)

    def close(self):
        self.outbox.put(None)
        self.channel.close()


def lockstep(send, recv):
    send(HELLO)
    assert recv()["type"] == "ready"
    out = []
    for f in frames():
        send(f)
        msg = recv()
        msg.pop("timing_ms")
        out.append(msg)
    return out


def test_grpc_stream_equals_websocket_stream(dual):
    with connect(dual.url.replace("http://", "ws://") + "/v1/stream") as ws:
        over_ws = lockstep(lambda m: ws.send(json.dumps(m)), lambda: json.loads(ws.recv(timeout=60)))
    session = GrpcSession(dual.grpc_target)
    try:
        over_grpc = lockstep(session.send, session.recv)
    finally:
        session.close()
    assert any(m["forecasts"] for m in over_ws)
    assert over_grpc == over_ws


def test_grpc_stream_bad_message_in_band_and_half_close(dual):
    session = GrpcSession(dual.grpc_target)
    try:
        session.send(HELLO)
        assert session.recv()["type"] == "ready"
        session.send({"type": "frame", "t": "soon", "agents": []})
        err = session.recv()
        assert err["type"] == "error" and err["status"] == 422 and err["errors"][0]["loc"] == ["frame", "t"]
        for f in frames(3):
            session.send(f)
        session.outbox.put(None)  # half-close: the forecasts of the frames sent still come back
        got = [json.loads(m.json) for m in session.replies]
        assert got and got[-1]["t"] == frames(3)[-1]["t"]
        assert sum(1 + m["skipped"] for m in got) == 3
    finally:
        session.channel.close()


def test_grpc_stream_oversize_message_is_refused(dual):
    session = GrpcSession(dual.grpc_target)
    try:
        session.send(HELLO)
        assert session.recv()["type"] == "ready"
        session.send({"type": "frame", "t": 0.0, "agents": [], "pad": "x" * 30_000})
        with pytest.raises(grpc.RpcError) as err:
            session.recv()
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    finally:
        session.close()
