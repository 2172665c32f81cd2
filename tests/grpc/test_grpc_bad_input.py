"""Every bad-input case of API.md over gRPC: INVALID_ARGUMENT naming the same fields as HTTP's 422.

Each case is sent twice to the same server: as JSON over HTTP and through the gRPC client. The gRPC error's
BadRequest field paths, mapped back to HTTP locations, and its messages must equal the HTTP problem's errors.
"""

from __future__ import annotations

import json
import math

import grpc
import httpx
import numpy as np
import pytest
from google.rpc import error_details_pb2, status_pb2

from clients.client import agent_body, decode_items, forecast_body
from clients.grpc_client import GrpcApiError
from clients.proto import reachcast_pb2 as pb
from clients.proto import reachcast_pb2_grpc as pb_grpc
from tests.grpc.conftest import MAX_AGENTS, MAX_BODY, MAX_SAMPLES

NAN, INF = math.nan, math.inf


def hist(n=8):
    return [[0.4 * i, 0.1 * i] for i in range(n)]


def agent(**over):
    return {"id": "a", "history": hist(), **over}


def http_body(method, args, kwargs):
    if method == "forecast":
        return "/v1/forecast", forecast_body(*args, **kwargs)
    if method == "encode":
        return "/v1/encode", {"items": [agent_body(i) for i in args[0]]}
    return "/v1/decode", {"items": decode_items(*args)}


def over_http(url, method, args, kwargs):
    path, body = http_body(method, args, kwargs)
    # json.dumps writes NaN and Infinity (httpx's json= refuses them); the server must reject them itself.
    r = httpx.post(url + path, content=json.dumps(body), headers={"content-type": "application/json"}, timeout=60)
    assert r.status_code == 422, r.text
    return [(e["loc"], e["msg"]) for e in r.json()["errors"]]


def over_grpc(client, method, args, kwargs):
    with pytest.raises(GrpcApiError) as caught:
        getattr(client, method)(*args, **kwargs)
    err = caught.value
    assert err.code == grpc.StatusCode.INVALID_ARGUMENT and err.status == 422, err
    assert err.errors and err.errors[0]["field"] in err.message  # the message names the first field
    return [(e["loc"], e["msg"]) for e in err.errors]


def cases(info):
    c, k, dim = info["chunk_steps"], info["codebook_size"], info["context_dim"]
    short, fut = hist(info["min_history"] - 1), hist(c)
    caller = info["context_source"] == "caller"
    ctx = [[0.0] * dim] * 7 + [[0.0] * (dim + 1)] if caller else [[0.0] * (dim + 1)] * 8
    return {
        "nan coordinate": ("forecast", [[agent(history=[[NAN, 0.0], *hist()[1:]])]], {}),
        "inf coordinate": ("forecast", [[agent(history=[*hist()[:-1], [0.0, -INF]])]], {}),
        "nan timestamp": ("forecast", [[agent(timestamps=[0.0, NAN, *range(2, 8)])]], {}),
        "nan guidance": ("forecast", [[agent()]], {"guidance_scale": NAN}),
        "coordinate above 1e6": ("forecast", [[agent(history=[[0.0, 0.0], [1e6 + 1, 0.0]])]], {}),
        "encode future below -1e6": ("encode", [[{"history": hist(), "future": [[-2e6, 0.0]] * c}]], {}),
        "short history": ("forecast", [[agent(history=short)]], {}),
        "short decode history": ("decode", [[short], [[0]]], {}),
        "short encode history": ("encode", [[{"history": short, "future": fut}]], {}),
        "timestamps too few": ("forecast", [[agent(timestamps=[0.0, 0.4])]], {}),
        "timestamps repeated": ("forecast", [[agent(timestamps=[0.0, 0.4, 0.8, 0.8, 1.2, 1.6, 2.0, 2.4])]], {}),
        "timestamps decreasing": ("forecast", [[agent(timestamps=[0.0, 0.4, 0.8, 0.4, 1.2, 1.6, 2.0, 2.4])]], {}),
        "timestamps spanning too little": ("forecast", [[agent(history=hist(3), timestamps=[0.0, 0.01, 0.02])]], {}),
        "context of the wrong dimension": ("forecast", [[agent(context=ctx)]], {}),
        "duplicate ids": ("forecast", [[agent(), agent()]], {}),
        "empty id": ("forecast", [[agent(id="")]], {}),
        "num_samples 0": ("forecast", [[agent()]], {"num_samples": 0}),
        "num_samples above max": ("forecast", [[agent()]], {"num_samples": MAX_SAMPLES + 1}),
        "num_tokens 0": ("forecast", [[agent()]], {"num_tokens": 0}),
        "num_tokens above max": ("forecast", [[agent()]], {"num_tokens": info["max_tokens"] + 1}),
        "no agents": ("forecast", [[]], {}),
        "too many agents": ("forecast", [[agent(id=str(i)) for i in range(MAX_AGENTS + 1)]], {}),
        "too many decode items": ("decode", [[hist()] * (MAX_AGENTS + 1), [[0]] * (MAX_AGENTS + 1)], {}),
        "too many encode items": ("encode", [[{"history": hist(), "future": fut}] * (MAX_AGENTS + 1)], {}),
        "future not a multiple of chunk_steps": ("encode", [[{"history": hist(), "future": hist(c + 1)}]], {}),
        "negative token": ("decode", [[hist()], [[0, -1]]], {}),
        "token = codebook_size": ("decode", [[hist()], [[0, k]]], {}),
        "negative guidance scale": ("forecast", [[agent()]], {"guidance_scale": -0.5}),
        # The served tiny checkpoint has no reachable sets: guidance is refused, naming the field.
        "guidance without reachable sets": ("forecast", [[agent()]], {"guidance_scale": 0.5, "num_samples": 2}),
        "encode with context": ("encode", [[{"history": hist(), "future": fut, "context": [[0.0]] * c}]], {}),
        "encode with neighbors": ("encode", [[{"history": hist(), "future": fut,
                                               "neighbors": [{"history": hist(), "future": fut}]}]], {}),
        "several mistakes at once": ("forecast", [[agent(history=short), agent(history=[[NAN, 1.0]] * 8)]],
                                     {"num_samples": 0}),
    }


CASES = list(cases({"chunk_steps": 1, "codebook_size": 1, "context_dim": 0, "min_history": 2, "max_tokens": 1,
                    "context_source": "none"}))


FIELD_OF = {"guidance without reachable sets": ["body", "guidance_scale"],
            "encode with context": ["body", "items", 0, "context"],
            "encode with neighbors": ["body", "items", 0, "neighbors"]}


@pytest.mark.parametrize("name", CASES)
def test_bad_input_is_invalid_argument_naming_the_same_fields(dual, grpc_client, info, name):
    method, args, kwargs = cases(info)[name]
    http_errors = over_http(dual.url, method, args, kwargs)
    assert over_grpc(grpc_client, method, args, kwargs) == http_errors
    if name in FIELD_OF:
        assert [loc for loc, _ in http_errors] == [FIELD_OF[name]]


def test_wire_format_bad_request_details_and_metadata(dual):
    """Checked with a bare stub, as a client in another language would see it."""
    with grpc.insecure_channel(dual.grpc_target) as channel:
        stub = pb_grpc.ReachcastStub(channel)
        history = [pb.Point(x=0.4 * i, y=0.0) for i in range(8)]
        history[3].y = INF
        with pytest.raises(grpc.RpcError) as caught:
            stub.Forecast(pb.ForecastRequest(agents=[pb.Agent(id="a", history=history)], num_samples=2), timeout=30)
    err = caught.value
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details().startswith("agents[0].history[3].y: ")
    metadata = dict(err.trailing_metadata())
    assert metadata["reachcast-field"] == "agents[0].history[3].y"
    status = status_pb2.Status.FromString(metadata["grpc-status-details-bin"])
    assert status.code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and status.message == err.details()
    bad = error_details_pb2.BadRequest()
    assert any(d.Unpack(bad) for d in status.details if d.Is(bad.DESCRIPTOR))
    assert [v.field for v in bad.field_violations] == ["agents[0].history[3].y"]
    assert "finite" in bad.field_violations[0].description


def test_message_over_max_body_bytes_is_refused(grpc_client):
    # gRPC's own limit (max_receive_message_length = max_body_bytes) is the counterpart of HTTP's 413.
    big = [{"id": "a", "history": np.ones((MAX_BODY // 10, 2))}]  # > 20 bytes per point
    with pytest.raises(GrpcApiError) as caught:
        grpc_client.forecast(big, num_samples=1)
    assert caught.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and caught.value.status == 413
    assert not caught.value.retryable


def test_many_mistakes_fit_in_the_status_details(dual, grpc_client, info):
    # 60 tokens out of range: HTTP reports the first 50; gRPC as many as its details budget holds.
    args = [[hist()], [[info["codebook_size"]] * 60]]
    http_errors = over_http(dual.url, "decode", args, {})
    grpc_errors = over_grpc(grpc_client, "decode", args, {})
    assert len(http_errors) == 50 and 30 <= len(grpc_errors) <= 50
    assert grpc_errors == http_errors[: len(grpc_errors)]
