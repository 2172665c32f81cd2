"""Slow clients on the gRPC port of a live server (real grpc core on 127.0.0.1, raw sockets speaking HTTP/2):
the same REACHCAST_CLIENT_TIMEOUT_S and REACHCAST_MAX_CONNECTIONS bound them (``connection_options``), while
real clients, an idle channel and a quiet Stream session, keep working."""

from __future__ import annotations

import socket
import struct
import time

import grpc
import pytest

from clients.grpc_client import GrpcApiError, GrpcClient
from service.settings import Settings
from tests.grpc.test_grpc_stream import HELLO, GrpcSession, frames
from tests.live_server import LiveServer

CLIENT_TIMEOUT_S = 1.5
CLOSED_WITHIN_S = CLIENT_TIMEOUT_S + 2.0
MAX_CONNECTIONS = 6
PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"  # the client's first bytes on every HTTP/2 connection
SETTINGS, HEADERS, PING, GOAWAY = 4, 1, 6, 7  # HTTP/2 frame types (RFC 9113 §6)


@pytest.fixture(scope="module")
def live(tiny_checkpoint):
    settings = Settings(checkpoint=str(tiny_checkpoint), client_timeout_s=CLIENT_TIMEOUT_S,
                        max_connections=MAX_CONNECTIONS)
    with LiveServer(settings, grpc_port=0) as server:
        yield server


def frame(kind: int, flags: int = 0, stream: int = 0, payload: bytes = b"") -> bytes:
    return struct.pack(">I", len(payload))[1:] + bytes([kind, flags]) + struct.pack(">I", stream) + payload


def call_headers(path: bytes) -> bytes:
    """A HEADERS frame (END_HEADERS, no END_STREAM) opening a call on stream 1, in literal HPACK fields."""
    fields = {b":method": b"POST", b":scheme": b"http", b":path": path, b":authority": b"127.0.0.1",
              b"content-type": b"application/grpc", b"te": b"trailers"}
    block = b"".join(b"\x00" + bytes([len(k)]) + k + bytes([len(v)]) + v for k, v in fields.items())
    return frame(HEADERS, 0x4, 1, block)


def connect(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=CLOSED_WITHIN_S + 5)


def handshake(sock: socket.socket) -> None:
    """Our preface and SETTINGS, then the ack of the server's SETTINGS once they came."""
    sock.sendall(PREFACE + frame(SETTINGS))
    assert sock.recv(65536)
    sock.sendall(frame(SETTINGS, flags=0x1))


def is_closed(sock: socket.socket) -> bool:
    """Whether the server has closed ``sock``, by what is there to read now (an open one has its SETTINGS)."""
    sock.setblocking(False)
    try:
        while sock.recv(65536):
            pass
        return True
    except BlockingIOError:
        return False
    except OSError:  # reset
        return True


def until_closed(sock: socket.socket, limit_s: float) -> tuple[float | None, set[int]]:
    """Read (never answering a PING) until the server closes; seconds that took (None: still open after
    ``limit_s``) and the frame types seen (from frame starts at read boundaries: enough for GOAWAY/PING)."""
    started, kinds = time.monotonic(), set()
    sock.settimeout(0.1)
    try:
        while time.monotonic() - started < limit_s:
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            if not data:
                return time.monotonic() - started, kinds
            while len(data) >= 9:
                kinds.add(data[3])
                data = data[9 + int.from_bytes(data[:3], "big"):]
    except OSError:  # reset: closed by the server
        return time.monotonic() - started, kinds
    finally:
        sock.close()
    return None, kinds


def test_a_silent_or_trickling_connection_is_closed_within_the_client_timeout(live):
    closed, _ = until_closed(connect(live.grpc_port), CLOSED_WITHIN_S + 3)
    assert closed is not None and CLIENT_TIMEOUT_S - 0.5 < closed < CLOSED_WITHIN_S
    sock, started, cut = connect(live.grpc_port), time.monotonic(), False
    try:  # the preface, a byte every 0.25 s (6 s in all), is cut off before its end
        for byte in PREFACE:
            sock.sendall(bytes([byte]))
            time.sleep(0.25)
    except OSError:
        cut = True
    finally:
        sock.close()
    assert cut and time.monotonic() - started < CLOSED_WITHIN_S + 0.5


def test_a_connection_with_no_call_open_gets_goaway(live):
    sock = connect(live.grpc_port)
    handshake(sock)
    closed, kinds = until_closed(sock, CLOSED_WITHIN_S + 3)
    assert closed is not None and closed < CLOSED_WITHIN_S and GOAWAY in kinds


def test_a_call_whose_client_stops_answering_pings_is_cut(live):
    sock = connect(live.grpc_port)
    handshake(sock)
    sock.sendall(call_headers(b"/reachcast.v1.Reachcast/ModelInfo"))  # its request message never comes
    closed, kinds = until_closed(sock, 2 * CLIENT_TIMEOUT_S + 5)
    assert closed is not None and CLIENT_TIMEOUT_S < closed < 2 * CLIENT_TIMEOUT_S + 2.0  # ping, then its wait
    assert {PING, GOAWAY} <= kinds


def test_connections_past_max_connections_are_closed_at_once(live):
    time.sleep(0.2)  # the sockets of the tests before have been closed
    socks = [connect(live.grpc_port) for _ in range(MAX_CONNECTIONS + 3)]
    try:
        time.sleep(0.3)
        assert [is_closed(s) for s in socks] == [False] * MAX_CONNECTIONS + [True] * 3
        with GrpcClient(live.grpc_target, retries=0, timeout_s=0.8) as client, pytest.raises(GrpcApiError) as err:
            client.model()  # the MAX_CONNECTIONS silent sockets hold every place (for a client timeout)
        assert err.value.code == grpc.StatusCode.UNAVAILABLE
    finally:
        for s in socks:
            s.close()
    time.sleep(0.2)
    with GrpcClient(live.grpc_target, retries=0, timeout_s=10) as client:
        assert client.model()["name"]  # once they are gone, callers get through again


def test_an_idle_channel_and_a_quiet_stream_session_keep_working(live):
    with GrpcClient(live.grpc_target, retries=0, timeout_s=10) as client:
        first = client.model()
        time.sleep(CLOSED_WITHIN_S)  # its connection got GOAWAY meanwhile: the channel reconnects
        assert client.model() == first
    session = GrpcSession(live.grpc_target)
    try:
        session.send(HELLO)
        assert session.recv()["type"] == "ready"
        time.sleep(2 * CLIENT_TIMEOUT_S + 1.5)  # pings came and were answered by the client's grpc core
        session.send(frames(1)[0])
        assert session.recv()["type"] == "forecast"
    finally:
        session.close()
