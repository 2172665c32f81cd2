"""ReachcastStream (async and sync), ``reachcast-client replay`` and ``forecast`` on recordings, live."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from clients.cli import main as client_main
from clients.stream import ReachcastStream, StreamClosed, StreamError, SyncReachcastStream
from service.settings import Settings
from tests.live_server import LiveServer

KEY = "key"


@pytest.fixture(scope="module")
def live(tiny_checkpoint):
    settings = Settings(checkpoint=str(tiny_checkpoint), api_key=KEY, max_agents=16, max_wait_ms=5)
    with LiveServer(settings) as server:
        yield server


def positions(t, n=2):
    return {f"p{i}": (1.1 * t + i, 0.2 * i * t) for i in range(n)}


def test_async_and_sync_streams_agree(live):
    times = [round(0.2 * k, 6) for k in range(8)]

    async def run_async():
        async with ReachcastStream(live.url, api_key=KEY, num_samples=2, seed=8) as stream:
            assert stream.ready["seed"] == 8
            out = []
            for t in times:
                await stream.send(t, positions(t))
                out.append(await stream.recv())
            return out

    streamed = asyncio.run(asyncio.wait_for(run_async(), 120))
    with SyncReachcastStream(live.url, api_key=KEY, num_samples=2, seed=8) as stream:
        synced = []
        for t in times:
            stream.send(t, [(i, x, y) for i, (x, y) in positions(t).items()])
            synced.append(stream.recv(timeout_s=60))
    assert [f.t for f in streamed] == times and streamed[0].waiting == ["p0", "p1"]
    last_a, last_s = streamed[-1], synced[-1]
    assert [f.id for f in last_a.forecasts] == ["p0", "p1"] and last_a.skipped == 0
    assert last_a.forecasts[0].trajectories.shape[0] == 2
    for a, s in zip(last_a.forecasts, last_s.forecasts, strict=True):
        np.testing.assert_array_equal(a.trajectories, s.trajectories)


def test_stream_errors_and_closes_are_typed(live):
    with SyncReachcastStream(live.url, api_key=KEY) as stream:
        stream.send(1.0, positions(1.0))
        stream.recv(timeout_s=60)
        stream.send(0.5, positions(0.5))  # going back in time: an error, the session stays open
        with pytest.raises(StreamError) as err:
            stream.recv(timeout_s=60)
        assert err.value.status == 422 and err.value.errors[0]["loc"] == ["frame", "t"]
        stream.send(2.0, positions(2.0))
        assert stream.recv(timeout_s=60).t == 2.0
    with pytest.raises(StreamError) as err, SyncReachcastStream(live.url, api_key="wrong"):
        pass
    assert err.value.status == 401


def test_stream_closed_carries_code_and_retry_after():
    exc = StreamClosed(1013, "Retry-After: 3; max_streams=2 sessions are open")
    assert exc.retry_after_s == 3 and exc.code == 1013


def recording(tmp_path, name="scene.txt"):
    """An ETH/UCY-style file: frames step by 10 at 25 fps (0.4 s), tab-separated, float ids; 30 walkers pass
    through; five are in the last frame (one only just appeared)."""
    lines = []
    for frame in range(0, 400, 10):
        for p in range(30):
            enter = 10 * p
            if (p < 29 and enter <= frame < enter + 150) or (p == 29 and frame == 390):
                lines.append(f"{frame}\t{p}.0\t{0.04 * (frame - enter):.3f}\t{0.5 * p:.3f}")
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_forecast_uses_the_last_frame_of_a_recording(live, tmp_path, capsys):
    path = recording(tmp_path)
    out = tmp_path / "out.json"
    argv = ["forecast", "--url", live.url, "--input", str(path), "--out", str(out), "--api-key", KEY,
            "--num-samples", "2", "--seed", "1"]
    assert client_main(argv) == 0
    ids = [f["id"] for f in json.loads(out.read_text())["forecasts"]]
    assert ids == ["25", "26", "27", "28"]  # 29 has one point: left out, with a note
    assert "left out 1 pedestrian" in capsys.readouterr().err


def test_forecast_problem_is_printed_once(live, tmp_path, capsys):
    argv = ["forecast", "--url", live.url, "--input", str(recording(tmp_path)), "--api-key", KEY,
            "--num-samples", "0"]
    assert client_main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("num_samples") == 1, err


def test_replay_writes_forecasts_and_a_summary(live, tmp_path, capsys):
    out = tmp_path / "forecasts.jsonl"
    argv = ["replay", "--url", live.url, "--input", str(recording(tmp_path)), "--fps", "25", "--speed", "8",
            "--out", str(out), "--api-key", KEY, "--num-samples", "2", "--seed", "2"]
    assert client_main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert summary["frames"] == 40 and summary["forecasts"] == len(lines)
    assert summary["forecasts"] + summary["skipped"] == 40 and summary["errors"] == 0
    assert summary["tick_ms_p50"] > 0 and lines[-1]["t"] == pytest.approx(390 / 25)
    assert max(len(m["forecasts"]) + len(m["waiting"]) for m in lines) == 15
