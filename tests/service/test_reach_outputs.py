"""Feasibility and guidance on a model with reachable sets, over HTTP and gRPC (one live dual server).

The model without reachable sets (the plain tiny checkpoint) is covered elsewhere: null feasibility in
test_e2e_server.py, and ``guidance_scale`` > 0 refused with a 422 naming the field, over both protocols,
in tests/grpc/test_grpc_bad_input.py.
"""

import httpx
import numpy as np
import pytest

from clients.grpc_client import GrpcClient
from service.settings import Settings
from tests.live_server import LiveServer

HISTORY = [[0.4 * i, 0.1 * i] for i in range(8)]


@pytest.fixture(scope="module")
def server(tiny_reach_checkpoint):
    with LiveServer(Settings(checkpoint=str(tiny_reach_checkpoint)), grpc_port=0) as live:
        yield live


def test_model_info_lists_the_sets_over_both_protocols(server):
    info = httpx.get(server.url + "/v1/model", timeout=30).json()
    assert [s["v_max"] for s in info["reachable_sets"]] == [1.0, 2.0] and info["default_guidance_scale"] == 1.0
    with GrpcClient(server.grpc_target, retries=0) as client:
        assert client.model() == info


@pytest.mark.parametrize("scale", [None, 0.0, 2.0])
def test_feasibility_is_a_share_per_sample_over_both_protocols(server, scale):
    body = {"agents": [{"id": "a", "history": HISTORY}], "num_samples": 3, "seed": 4, "guidance_scale": scale}
    r = httpx.post(server.url + "/v1/forecast", json=body, timeout=60)
    assert r.status_code == 200, r.text
    feas = np.asarray(r.json()["forecasts"][0]["feasibility"])
    assert feas.shape == (3,) and ((feas >= 0) & (feas <= 1)).all()
    with GrpcClient(server.grpc_target, retries=0) as client:
        res = client.forecast([{"id": "a", "history": HISTORY}], num_samples=3, seed=4, guidance_scale=scale)
    np.testing.assert_array_equal(res.forecasts[0].feasibility, feas)
