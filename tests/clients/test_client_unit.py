"""Client pieces that need no server: input files, retry policy, result parsing."""

import json

import httpx
import numpy as np
import pytest

from clients.cli import read_csv, read_input
from clients.client import ApiError, ReachcastClient, parse_forecast, retry_delay


def test_read_csv_groups_sorts_and_stamps():
    text = "frame,id,x,y\n10,1.0,1.0,2.0\n0,1.0,0.0,0.0\n0,2,5,5\n"
    agents = read_csv(text, frame_dt=0.04)
    assert agents[0] == {"id": "1", "history": [[0.0, 0.0], [1.0, 2.0]], "timestamps": [0.0, 0.4]}
    assert agents[1]["id"] == "2" and "timestamps" in agents[1]
    assert "timestamps" not in read_csv(text, None)[0]


def test_read_csv_accepts_whitespace_and_refuses_garbage():
    assert read_csv("0\t7\t1.5\t2.5\n", None)[0]["history"] == [[1.5, 2.5]]
    with pytest.raises(ValueError, match="line 2"):
        read_csv("0,1,0,0\n1,1,zz,0\n", None)


def test_read_input_json(tmp_path):
    p = tmp_path / "a.json"
    p.write_text(json.dumps([{"id": "a", "history": [[0, 0], [1, 1]]}]))
    assert read_input(p, None) == {"agents": [{"id": "a", "history": [[0, 0], [1, 1]]}]}


def test_retry_delay_honours_retry_after_and_caps():
    r = httpx.Response(503, headers={"Retry-After": "2"})
    assert retry_delay(r, 0, 30) == 2.0
    assert retry_delay(httpx.Response(503, headers={"Retry-After": "100"}), 0, 5) == 5
    assert retry_delay(httpx.Response(503), 2, 30) == 1.0
    past = httpx.Response(503, headers={"Retry-After": "Wed, 21 Oct 2015 07:28:00 GMT"})
    assert retry_delay(past, 0, 30) == 0


def test_client_retries_503_then_succeeds_and_raises_problems():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        if len(calls) < 3:
            return httpx.Response(503, headers={"Retry-After": "0"}, json={"status": 503, "detail": "busy"})
        if request.url.path == "/v1/model":
            return httpx.Response(200, json={"name": "m"})
        errors = [{"loc": ["body"], "msg": "x"}]
        return httpx.Response(422, json={"status": 422, "detail": "bad", "errors": errors})

    with ReachcastClient("http://test", api_key="k", transport=httpx.MockTransport(handler)) as c:
        assert c.model() == {"name": "m"}
        assert calls[0].headers["authorization"] == "Bearer k"
        with pytest.raises(ApiError) as err:
            c.decode([[[0, 0], [1, 0]]], [[1]])
    assert err.value.status == 422 and err.value.errors[0]["loc"] == ["body"]
    assert len(calls) == 4


def test_parse_forecast_gives_arrays():
    body = {"model_version": "1", "dt": 0.4, "seed": 3, "timing_ms": {"queue": 1.0, "compute": 2.0},
            "forecasts": [{"id": "a", "trajectories": [[[0, 0], [1, 1]]], "feasibility": [1.0],
                           "tokens": [[4]]}]}
    res = parse_forecast(body)
    assert res.forecasts[0].trajectories.shape == (1, 2, 2)
    assert res.forecasts[0].tokens.dtype == np.int64
    assert res.forecasts[0].weights.tolist() == [1.0]  # no weights (a server from before `draw`): uniform


def test_help_shows_every_default(capsys):
    from clients.cli import main

    with pytest.raises(SystemExit):
        main(["forecast", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for option in ("--url", "--out", "--api-key", "--num-samples", "--num-tokens", "--guidance-scale", "--engine",
                   "--seed", "--frame-dt", "--timeout"):
        after = text.split(option, 2)[-1]  # the option's own help, after its name in the usage line
        assert "(default:" in after.split(" --", 1)[0], option
    assert "http://127.0.0.1:8000" in text
