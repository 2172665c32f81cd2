"""One source for the forecast request: the pydantic ``ForecastRequest`` (service/schemas.py).

The proto's ForecastRequest, the clients' options (``clients.client.ForecastOptions``, which both clients, the
stream client and the CLI take), the stream client's hello and the stream's hello model are each checked against
it: the same field names, types and defaults, and a request built by each side reads back as the same request.
"""

from __future__ import annotations

import asyncio
import dataclasses
import inspect
import json

import httpx
import pytest
from google.protobuf.descriptor import FieldDescriptor

from clients.client import AsyncReachcastClient, ForecastOptions, ReachcastClient, forecast_body
from clients.grpc_client import AsyncGrpcClient, GrpcClient, forecast_message
from clients.proto import reachcast_pb2 as pb
from clients.stream import hello_message
from service.grpc_convert import forecast_request
from service.schemas import ForecastRequest
from service.stream.protocol import HelloIn, parse

OPTION_NAMES = [name for name in ForecastRequest.model_fields if name != "agents"]
# A value for every option, none of them its default, so that a dropped option shows.
EVERY_OPTION = {"num_samples": 3, "num_tokens": 2, "guidance_scale": 0.5, "draw": 7, "engine": "set", "seed": 42,
                "return_tokens": False}
AGENTS = [{"id": "a", "history": [[0.0, 0.0], [0.4, 0.1], [0.8, 0.2]], "timestamps": [0.0, 0.4, 0.8]}]
JSON_TYPE_OF_PROTO = {FieldDescriptor.CPPTYPE_INT32: "integer", FieldDescriptor.CPPTYPE_INT64: "integer",
                      FieldDescriptor.CPPTYPE_DOUBLE: "number", FieldDescriptor.CPPTYPE_BOOL: "boolean",
                      FieldDescriptor.CPPTYPE_STRING: "string"}


def json_type(name: str) -> str:
    """The JSON Schema type of the schema's option ``name``, without its null."""
    prop = ForecastRequest.model_json_schema()["properties"][name]
    types = {t["type"] for t in prop.get("anyOf", [prop])} - {"null"}
    assert len(types) == 1, (name, prop)
    return types.pop()


def test_every_option_has_a_value_here():
    assert sorted(EVERY_OPTION) == sorted(OPTION_NAMES)


def test_the_proto_has_the_schema_fields_with_their_types_and_presence():
    fields = pb.ForecastRequest.DESCRIPTOR.fields_by_name
    assert set(fields) == set(ForecastRequest.model_fields)
    for name in OPTION_NAMES:
        # Presence: an unset option takes the schema's default, as a JSON body without the key does.
        assert fields[name].has_presence, name
        assert JSON_TYPE_OF_PROTO[fields[name].cpp_type] == json_type(name), name


def test_the_clients_options_are_the_schema_fields_in_order_with_its_defaults():
    options = dataclasses.fields(ForecastOptions)
    assert [f.name for f in options] == OPTION_NAMES
    for f in options:
        assert f.default == ForecastRequest.model_fields[f.name].default, f.name
        assert f"``{f.name}``" in (ForecastOptions.__doc__ or ""), f"ForecastOptions does not document {f.name}"


@pytest.mark.parametrize("forecast", [ReachcastClient.forecast, AsyncReachcastClient.forecast,
                                      GrpcClient.forecast, AsyncGrpcClient.forecast])
def test_every_client_forecast_takes_agents_and_the_options(forecast):
    params = list(inspect.signature(forecast).parameters.values())
    assert [p.name for p in params] == ["self", "agents", "options"]
    assert params[2].kind is inspect.Parameter.VAR_KEYWORD
    assert "ForecastOptions" in forecast.__doc__ and "engine" in forecast.__doc__


def test_an_option_the_schema_lacks_is_refused_by_every_builder():
    for build in (lambda **o: forecast_body(AGENTS, **o), lambda **o: forecast_message(AGENTS, **o), hello_message):
        with pytest.raises(TypeError, match="engin"):
            build(engin="set")


def test_the_json_body_reads_back_as_the_request():
    body = forecast_body(AGENTS, **EVERY_OPTION)
    request = ForecastRequest.model_validate(body)
    assert request.model_dump(include=set(OPTION_NAMES)) == EVERY_OPTION
    assert ForecastRequest.model_validate(forecast_body(AGENTS)) == ForecastRequest.model_validate(
        {"agents": AGENTS})  # nothing given: the schema's defaults


def test_the_proto_message_reads_back_as_the_same_request():
    expected = ForecastRequest.model_validate(forecast_body(AGENTS, **EVERY_OPTION))
    message = pb.ForecastRequest.FromString(forecast_message(AGENTS, **EVERY_OPTION).SerializeToString())
    assert forecast_request(message) == expected
    bare = forecast_message(AGENTS)
    assert [n for n in OPTION_NAMES if bare.HasField(n)] == ["num_samples", "return_tokens"]
    assert forecast_request(bare) == ForecastRequest.model_validate({"agents": AGENTS})


def test_both_http_clients_send_the_body_of_their_options():
    sent: list[dict] = []

    def server(request: httpx.Request) -> httpx.Response:
        sent.append(json.loads(request.content))
        return httpx.Response(200, json={"model_version": "1", "dt": 0.4, "seed": 42, "forecasts": [],
                                         "timing_ms": {"queue": 0.0, "compute": 0.0}})

    with ReachcastClient("http://test", transport=httpx.MockTransport(server)) as client:
        client.forecast(AGENTS, **EVERY_OPTION)

    async def run() -> None:
        async with AsyncReachcastClient("http://test", transport=httpx.MockTransport(server)) as client:
            await client.forecast(AGENTS, **EVERY_OPTION)

    asyncio.run(run())
    assert sent == [forecast_body(AGENTS, **EVERY_OPTION)] * 2


def test_the_stream_hello_carries_every_option_into_the_request():
    text = json.dumps(hello_message(track_timeout_s=1.5, **EVERY_OPTION))
    hello = parse(text)
    assert isinstance(hello, HelloIn) and hello.track_timeout_s == 1.5
    request = ForecastRequest.model_validate({**hello.options(), "agents": AGENTS})
    assert request.model_dump(include=set(OPTION_NAMES)) == EVERY_OPTION
    assert hello_message() == {"type": "hello", "num_samples": 20, "return_tokens": True}


def test_the_hello_model_adds_only_its_own_fields_to_the_request():
    own = {"type", "api_key", "track_timeout_s"}
    assert not own & set(ForecastRequest.model_fields)
    # Whatever else the hello declares is a forecast option, under the schema's name.
    assert set(HelloIn.model_fields) - own <= set(OPTION_NAMES)
