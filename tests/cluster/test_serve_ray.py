"""``reachcast serve-ray`` end to end: a local Ray cluster (2 CPUs, no dashboard) with two replicas of the
tiny checkpoint, one torch thread each, behind Ray's proxy on 127.0.0.1.

Cost: one cluster for the module, about 60-90 s on 2 shared cores (Ray's start ~15 s, two replicas loading
and warming up, the fault test's restart). Skipped, saying why, when Ray is not installed. The cluster is
always stopped at the end, by SIGTERM and then by PID (``tests.cluster.ray_process``).
"""

from __future__ import annotations

import asyncio
import collections
import os
import signal
import time

import httpx
import numpy as np
import pytest

from service.settings import Settings
from tests.live_server import LiveServer

pytest.importorskip("ray", reason="the [cluster] extra (Ray Serve) is not installed")
from tests.cluster.ray_process import RayServeProcess, replica_pids, wait_for  # noqa: E402

pytestmark = pytest.mark.cluster
KEY = "cluster-test-key"
AUTH = {"Authorization": f"Bearer {KEY}"}
LIMITS = {"max_wait_ms": 20, "max_agents": 16, "max_samples": 20}  # the same for both servers
# Per replica / in the proxy: 2 x 8 + 64 = 80 requests held at most. Ray counts a request as queued until it
# is assigned to a replica and may refuse while earlier ones are still being assigned (router.py says so), so
# a burst is only sure to be taken whole when it fits the queue alone: 64 concurrent <= MAX_QUEUED.
MAX_ONGOING, MAX_QUEUED = 8, 64


@pytest.fixture(scope="module")
def cluster(tiny_checkpoint, tmp_path_factory):
    env = {f"REACHCAST_{k.upper()}": str(v) for k, v in LIMITS.items()}
    env.update(REACHCAST_API_KEY=KEY, OMP_NUM_THREADS="1")
    args = ["--checkpoint", str(tiny_checkpoint), "--replicas", "2", "--threads-per-replica", "1",
            "--num-cpus", "2", "--object-store-mb", "80", "--max-ongoing-requests", str(MAX_ONGOING),
            "--max-queued-requests", str(MAX_QUEUED), "--log-level", "info"]
    server = RayServeProcess(args, tmp_path_factory.mktemp("serve_ray"), env)
    try:
        yield server.wait_ready()
    finally:
        code = server.stop()
        assert code == 0, f"serve-ray exited with {code} on SIGTERM:\n{server.logs()[-3000:]}"
        assert not replica_pids(server.marker), "replicas outlived the cluster"


@pytest.fixture(scope="module")
def single(tiny_checkpoint):
    with LiveServer(Settings(checkpoint=str(tiny_checkpoint), api_key=KEY, **LIMITS)) as live:
        yield live


def walk(n, start=(0.0, 0.0), vel=(1.0, 0.2), dt=0.4):
    t = np.arange(n)[:, None] * dt
    return (np.asarray(start) + t * np.asarray(vel)).tolist()


def scene(n_agents=2, n=8):
    return [{"id": f"a{i}", "history": walk(n, start=(i * 1.5, -i), vel=(1.0, 0.1 * i))} for i in range(n_agents)]


def forecast_body(seed, agents=2, samples=5, tokens=2):
    return {"agents": scene(agents), "num_samples": samples, "num_tokens": tokens, "seed": seed}


async def burst(url, bodies, timeout_s=120.0):
    """POST every body at once; each outcome is the response or the transport error."""
    limits = httpx.Limits(max_connections=len(bodies), max_keepalive_connections=len(bodies))
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits, headers=AUTH) as client:
        calls = [client.post("/v1/forecast", json=b) for b in bodies]
        return await asyncio.wait_for(asyncio.gather(*calls, return_exceptions=True), timeout_s)


def test_same_answers_as_the_single_process_server(cluster, single):
    with httpx.Client(timeout=60, headers=AUTH) as client:
        for path in ("/readyz", "/livez", "/v1/model"):
            a, b = client.get(cluster.url + path), client.get(single.url + path)
            assert a.status_code == b.status_code == 200 and a.json() == b.json(), path
        for seed in (1, 2, 3, 4):  # requests land on both replicas
            body = forecast_body(seed)
            a = client.post(cluster.url + "/v1/forecast", json=body)
            b = client.post(single.url + "/v1/forecast", json=body)
            assert a.status_code == b.status_code == 200, a.text
            for fa, fb in zip(a.json()["forecasts"], b.json()["forecasts"], strict=True):
                assert fa["tokens"] == fb["tokens"]
                np.testing.assert_array_equal(fa["trajectories"], fb["trajectories"])
                np.testing.assert_array_equal(fa["feasibility"], fb["feasibility"])
        # The same error contract: a bad field, an unknown route, a missing key.
        bad = {"agents": [{"id": "a", "history": [[0, 0]]}]}
        a, b = client.post(cluster.url + "/v1/forecast", json=bad), client.post(single.url + "/v1/forecast", json=bad)
        assert a.status_code == b.status_code == 422 and a.json() == b.json()
        a, b = client.get(cluster.url + "/nope"), client.get(single.url + "/nope")
        assert a.status_code == b.status_code == 404 and a.json() == b.json()
    a = httpx.get(cluster.url + "/v1/model", timeout=30)
    assert a.status_code == 401 and a.headers["content-type"].startswith("application/problem+json")
    metrics = httpx.get(cluster.url + "/metrics", timeout=30)
    assert metrics.status_code == 200 and "reachcast_http_requests_total" in metrics.text


def test_64_concurrent_forecasts_all_answer_200(cluster):
    responses = asyncio.run(burst(cluster.url, [forecast_body(i, agents=1 + i % 3) for i in range(64)]))
    statuses = collections.Counter(getattr(r, "status_code", type(r).__name__) for r in responses)
    refusals = collections.Counter(r.json().get("detail") for r in responses if getattr(r, "status_code", 0) != 200)
    assert statuses == {200: 64}, (statuses, refusals)


def test_overload_answers_503_with_retry_after(cluster):
    # 240 heavy requests at once against at most 80 held: the rest must be refused at once, not queued.
    bodies = [forecast_body(i, agents=4, samples=20, tokens=4) for i in range(240)]
    responses = asyncio.run(burst(cluster.url, bodies))
    statuses = collections.Counter(getattr(r, "status_code", type(r).__name__) for r in responses)
    assert set(statuses) <= {200, 503}, statuses
    assert statuses[503] > 0 and statuses[200] >= MAX_ONGOING, statuses
    for r in responses:
        if r.status_code == 503:
            assert r.headers["retry-after"].isdigit(), r.headers
            assert r.headers["content-type"].startswith("application/problem+json") and r.json()["status"] == 503
    assert httpx.get(cluster.url + "/v1/model", headers=AUTH, timeout=30).status_code == 200  # still serving


def test_a_killed_replica_costs_503s_only_and_comes_back(cluster, record_property):
    victims = replica_pids(cluster.marker)
    assert len(victims) == 2, victims

    async def traffic():
        limits = httpx.Limits(max_connections=32)
        async with httpx.AsyncClient(base_url=cluster.url, timeout=60, limits=limits, headers=AUTH) as client:
            async def one(i):
                try:
                    return await client.post("/v1/forecast", json=forecast_body(i, agents=3, samples=20, tokens=4))
                except httpx.HTTPError as exc:  # a dropped connection: the failure this test looks for
                    return exc

            first = [asyncio.create_task(one(i)) for i in range(24)]
            await asyncio.sleep(0.3)  # the requests are in flight (each takes longer than this)
            killed_at = time.time()
            os.kill(victims[0], signal.SIGKILL)
            later = [asyncio.create_task(one(100 + i)) for i in range(24)]
            return killed_at, await asyncio.wait_for(asyncio.gather(*first, *later), 120)

    killed_at, responses = asyncio.run(traffic())
    statuses = collections.Counter(getattr(r, "status_code", type(r).__name__) for r in responses)
    assert set(statuses) <= {200, 503}, statuses  # never a 500, a hang or a dropped connection
    assert statuses[200] > 0, statuses
    for r in responses:
        if r.status_code == 503:
            assert r.headers["retry-after"].isdigit() and r.json()["status"] == 503

    # Ray starts a new replica; the CLI logs the count going down, then back to 2.
    def back():
        events = [(t, n) for t, n in cluster.replica_running_events() if t >= killed_at - 1]
        return any(n < 2 for _, n in events) and events[-1][1] == 2 and len(replica_pids(cluster.marker)) == 2

    assert wait_for(back, 180), f"no recovery:\n{cluster.logs()[-3000:]}"
    recovered_at = cluster.replica_running_events()[-1][0]
    record_property("recovery_s", round(recovered_at - killed_at, 1))
    print(f"\nreplica killed -> 2 replicas running again after {recovered_at - killed_at:.1f} s")
    assert victims[0] not in replica_pids(cluster.marker)
    after = asyncio.run(burst(cluster.url, [forecast_body(i) for i in range(16)]))
    assert collections.Counter(r.status_code for r in after) == {200: 16}
