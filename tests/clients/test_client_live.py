"""The sync and async clients and the CLI against the real server on the tiny checkpoint."""

import asyncio
import json

import numpy as np
import pytest

from clients.cli import main as client_main
from clients.client import ApiError, AsyncReachcastClient, ReachcastClient
from service.settings import Settings
from tests.live_server import LiveServer


@pytest.fixture(scope="module")
def live(tiny_checkpoint):
    with LiveServer(Settings(checkpoint=str(tiny_checkpoint), api_key="key")) as server:
        yield server


def agents():
    return [{"id": "p", "history": np.stack([np.arange(8) * 0.4, np.zeros(8)], 1)},
            {"id": "q", "history": [[5.0, 5.0 - 0.3 * t] for t in range(6)]}]


def test_sync_client_round_trip(live):
    with ReachcastClient(live.url, api_key="key") as c:
        assert c.ready()
        info = c.model()
        res = c.forecast(agents(), num_samples=3, num_tokens=2, seed=5)
        assert res.seed == 5 and res.dt == info["dt"]
        p = res.forecasts[0]
        assert p.id == "p" and p.trajectories.shape == (3, 2 * info["chunk_steps"], 2)
        dec = c.decode([agents()[0]["history"]] * 3, list(p.tokens))
        np.testing.assert_allclose(np.stack(dec), p.trajectories, atol=1e-9)
        hist = agents()[0]["history"]
        enc = c.encode([{"history": hist, "future": p.trajectories[0]}])[0]
        assert enc.tokens.shape == (2,) and enc.reconstruction.shape == (2 * info["chunk_steps"], 2)
        with pytest.raises(ApiError) as err:
            c.forecast(agents(), num_samples=0)
        assert err.value.status == 422 and err.value.errors[0]["loc"][-1] == "num_samples"


def test_wrong_key_raises(live):
    with ReachcastClient(live.url, api_key="nope") as c, pytest.raises(ApiError) as err:
        c.model()
    assert err.value.status == 401


def test_async_client_same_seed_same_answer(live):
    async def run():
        async with AsyncReachcastClient(live.url, api_key="key") as c:
            return await asyncio.gather(*(c.forecast(agents(), num_samples=2, seed=9) for _ in range(3)))

    a, b, c = asyncio.run(asyncio.wait_for(run(), 60))
    for other in (b, c):
        np.testing.assert_array_equal(a.forecasts[1].trajectories, other.forecasts[1].trajectories)


def test_cli_forecast_from_csv(live, tmp_path, capsys):
    csv = tmp_path / "scene.csv"
    rows = ["frame,id,x,y"] + [f"{10 * t},{i},{0.4 * t + i},{i}" for t in range(8) for i in (1, 2)]
    csv.write_text("\n".join(rows) + "\n")
    out = tmp_path / "out.json"
    argv = ["forecast", "--url", live.url, "--input", str(csv), "--out", str(out), "--api-key", "key",
            "--num-samples", "2", "--seed", "3", "--frame-dt", "0.04"]
    assert client_main(argv) == 0
    body = json.loads(out.read_text())
    assert [f["id"] for f in body["forecasts"]] == ["1", "2"]
    assert client_main([*argv[:5], "--api-key", "key", "--num-samples", "0"]) == 1
    assert "num_samples" in capsys.readouterr().err
