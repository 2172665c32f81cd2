"""``engine`` through the HTTP clients, the stream clients and the CLI, against the live server with the shipped
bundle (engines "policy" and "set"): each choice reaches the model, and a bad one is refused naming ``engine``."""

from __future__ import annotations

import asyncio
import json

import pytest

from clients.cli import main as client_main
from clients.client import ApiError, AsyncReachcastClient, ReachcastClient
from clients.stream import ReachcastStream, StreamError, SyncReachcastStream
from model.forecaster import DEFAULT_CHECKPOINT
from service.settings import Settings
from tests.live_server import LiveServer

OPTIONS = {"num_samples": 3, "num_tokens": 2, "seed": 7}
DT = 0.4  # the shipped bundle's (checked below)


@pytest.fixture(scope="module")
def live():
    with LiveServer(Settings(checkpoint=str(DEFAULT_CHECKPOINT), max_wait_ms=5)) as server:
        yield server


@pytest.fixture(scope="module")
def client(live):
    with ReachcastClient(live.url, retries=0) as c:
        assert c.model()["dt"] == DT
        yield c


def walk(i: int, n: int = 8) -> list[list[float]]:
    return [[1.2 * DT * k + i, 0.3 * i * DT * k] for k in range(n)]


AGENTS = [{"id": "a", "history": walk(0)}, {"id": "b", "history": walk(2, 6)}]
TRACK = [(round(DT * k, 6), x, y) for k, (x, y) in enumerate(walk(0))]  # one agent "a", seen every dt


def tokens(result) -> list:
    return [f.tokens.tolist() for f in result.forecasts]


def posted_for_track(client, **options) -> list:
    """What POST /v1/forecast answers for agent "a" of ``TRACK`` (its points with their times as history)."""
    agent = {"id": "a", "history": [[x, y] for _, x, y in TRACK], "timestamps": [t for t, _, _ in TRACK]}
    return tokens(client.forecast([agent], **options))


def test_the_sync_client_chooses_the_engine(client):
    info = client.model()
    answers = {engine: tokens(client.forecast(AGENTS, engine=engine, **OPTIONS)) for engine in [*info["engines"], None]}
    assert answers[None] == answers[info["default_engine"]]
    assert answers["policy"] != answers["set"]


def test_the_async_client_chooses_the_engine(live, client):
    async def run():
        async with AsyncReachcastClient(live.url, retries=0) as c:
            return await asyncio.gather(*(c.forecast(AGENTS, engine=e, **OPTIONS) for e in ("policy", "set")))

    policy, generated = asyncio.run(asyncio.wait_for(run(), 120))
    assert tokens(policy) == tokens(client.forecast(AGENTS, engine="policy", **OPTIONS))
    assert tokens(generated) == tokens(client.forecast(AGENTS, engine="set", **OPTIONS)) != tokens(policy)


@pytest.mark.parametrize("bad", [{"engine": "nope"}, {"engine": "set", "guidance_scale": 0.5}])
def test_a_bad_engine_is_an_api_error_naming_engine(client, bad):
    with pytest.raises(ApiError) as caught:
        client.forecast(AGENTS, **{**OPTIONS, **bad})
    assert caught.value.status == 422 and [e["loc"] for e in caught.value.errors] == [["body", "engine"]]


@pytest.mark.parametrize("engine", ["policy", "set"])
def test_the_stream_clients_send_engine_in_their_hello(live, client, engine):
    hello = {"num_samples": 3, "num_tokens": 2, "seed": 5, "engine": engine}

    async def run_async():
        async with ReachcastStream(live.url, **hello) as stream:
            for t, x, y in TRACK:
                await stream.send(t, {"a": (x, y)})
                last = await stream.recv()
            return last

    streamed = asyncio.run(asyncio.wait_for(run_async(), 120))
    with SyncReachcastStream(live.url, **hello) as stream:
        for t, x, y in TRACK:
            stream.send(t, [("a", x, y)])
            synced = stream.recv(timeout_s=60)
    expected = posted_for_track(client, **hello)
    assert tokens(streamed) == tokens(synced) == expected
    other = "set" if engine == "policy" else "policy"
    assert expected != posted_for_track(client, **{**hello, "engine": other})


def test_a_bad_engine_in_the_hello_raises_stream_error(live):
    with pytest.raises(StreamError) as caught, SyncReachcastStream(live.url, engine="nope"):
        pass
    assert caught.value.status == 422 and [e["loc"] for e in caught.value.errors] == [["hello", "engine"]]


def test_cli_forecast_takes_engine(live, client, tmp_path, capsys):
    request = tmp_path / "request.json"
    request.write_text(json.dumps({"agents": AGENTS}))
    out = tmp_path / "out.json"
    base = ["forecast", "--url", live.url, "--input", str(request), "--out", str(out), "--num-samples", "3",
            "--num-tokens", "2", "--seed", "7"]
    for engine in ("policy", "set"):
        assert client_main([*base, "--engine", engine]) == 0
        answer = json.loads(out.read_text())
        assert [f["tokens"] for f in answer["forecasts"]] == tokens(client.forecast(AGENTS, engine=engine,
                                                                                    **OPTIONS))
    assert client_main([*base, "--engine", "set", "--guidance-scale", "0.5"]) == 1
    assert "body.engine: " in capsys.readouterr().err


def test_cli_replay_takes_engine(live, client, tmp_path, capsys):
    fps = 1 / DT  # frame numbers 0, 1, 2, ... are dt apart
    recording = tmp_path / "walk.csv"
    recording.write_text("".join(f"{k},a,{x},{y}\n" for k, (_, x, y) in enumerate(TRACK)))
    out = tmp_path / "forecasts.jsonl"
    base = ["replay", "--url", live.url, "--input", str(recording), "--fps", str(fps), "--speed", "20",
            "--out", str(out), "--num-samples", "3", "--num-tokens", "2", "--seed", "5"]
    assert client_main([*base, "--engine", "set"]) == 0
    last = json.loads(out.read_text().splitlines()[-1])
    assert last["t"] == pytest.approx(TRACK[-1][0])
    assert [f["tokens"] for f in last["forecasts"]] == posted_for_track(client, num_samples=3, num_tokens=2,
                                                                        seed=5, engine="set")
    capsys.readouterr()
    assert client_main([*base, "--engine", "nope"]) == 1
    assert "hello" in capsys.readouterr().err
