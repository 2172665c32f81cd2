"""HTTP against in-process time per forecast, 1, 8 and 64 agents x 20 samples, with concurrent clients.

In-process: ``Forecaster.forecast`` called directly, one request at a time. HTTP: one ``reachcast serve``
child process (default micro-batching settings) and ``clients.ReachcastClient`` threads in this process,
``--clients`` at once. Reports the median latency and throughput of both and their ratios (the overhead
of the service: validation, JSON, transport, batching). Appends a section to scripts/results/service.md.
The two are timed in separate phases, so on a shared machine the model's own time can move between them;
scripts/benchmark_http_overhead.py measures the per-request overhead with the variants interleaved.

    python scripts/benchmark_service.py [--checkpoint DIR] [--clients 4] [--requests 12]
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from clients.client import ReachcastClient
from model.forecaster import DEFAULT_CHECKPOINT, Forecaster, SceneRequest
from service.testing import ServeProcess, walking_scene

RESULTS = Path(__file__).resolve().parent / "results" / "service.md"
READY_TIMEOUT_S = 180.0


def in_process(fc: Forecaster, agents: list[dict], requests: int) -> list[float]:
    hist = [np.asarray(a["history"], dtype=float) for a in agents]
    scale = fc.info.default_guidance_scale
    times = []
    for r in range(requests + 1):  # one warm-up call
        t0 = time.perf_counter()
        fc.forecast([SceneRequest(hist, 20, fc.info.default_tokens, scale, r)])
        if r:
            times.append((time.perf_counter() - t0) * 1000)
    return times


def over_http(url: str, agents: list[dict], clients: int, requests: int) -> tuple[list[float], float]:
    def one_client(c: int) -> list[float]:
        out = []
        with ReachcastClient(url, timeout_s=300) as client:
            for r in range(requests):
                t0 = time.perf_counter()
                client.forecast(agents, num_samples=20, seed=c * 1000 + r)
                out.append((time.perf_counter() - t0) * 1000)
        return out

    with ReachcastClient(url, timeout_s=300) as warm:
        warm.forecast(agents, num_samples=20, seed=0)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        lat = [x for part in pool.map(one_client, range(clients)) for x in part]
    return lat, clients * requests / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--requests", type=int, default=12, help="requests per client (and in-process calls)")
    p.add_argument("--agents", type=int, nargs="+", default=[1, 8, 64])
    args = p.parse_args()
    fc = Forecaster.load(args.checkpoint)
    rows = []
    # max_wait_ms=0 and no key: as scripts/benchmark_grpc.py runs its server.
    env = {"REACHCAST_MAX_WAIT_MS": "0", "REACHCAST_API_KEY": ""}
    with tempfile.TemporaryDirectory() as logs, ServeProcess(args.checkpoint, Path(logs), env, "warning") as server:
        server.wait_ready(READY_TIMEOUT_S)
        for n in args.agents:
            agents = [{"id": a["id"], "history": a["history"].tolist()} for a in walking_scene(n)]
            local = in_process(fc, agents, args.requests)
            http, rps = over_http(server.url, agents, args.clients, args.requests)
            rows.append((n, statistics.median(local), statistics.median(http), 1000 / statistics.median(local), rps))
            print(rows[-1], flush=True)
        server.terminate()
    write(rows, args)


def write(rows, args) -> None:
    lines = [f"## HTTP against in-process, time per forecast ({datetime.date.today().isoformat()})", "",
             f"Machine: {platform.machine()} CPU sandbox, 2 cores. Checkpoint: `{args.checkpoint}`, default guidance.",
             "", f"Command: `python scripts/benchmark_service.py --clients {args.clients} --requests {args.requests}`",
             "", f"In-process: one call at a time. HTTP: {args.clients} concurrent clients, {args.requests} requests "
             "each, server with the default batching settings; 20 samples, 3 tokens.", "",
             "| agents | in-process median ms | HTTP median latency ms | latency ratio | in-process req/s | "
             "HTTP req/s | throughput ratio |", "|---:|---:|---:|---:|---:|---:|---:|"]
    for n, loc, http, loc_rps, rps in rows:
        lines.append(f"| {n} | {loc:.1f} | {http:.1f} | {http / loc:.2f} | {loc_rps:.2f} | {rps:.2f} | "
                     f"{rps / loc_rps:.2f} |")
    lines.append("\nWith concurrent clients the HTTP latency includes waiting for the other clients' batches; "
                 "the throughput ratio is the fairer overhead measure.\n")
    with open(RESULTS, "a", encoding="utf-8") as handle:
        handle.write("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
