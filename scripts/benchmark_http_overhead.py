"""Where the per-request HTTP overhead goes: the same forecast in-process, through the ASGI app, over a socket.

One process, one request at a time, the variants taking turns in every round (the machine is shared, so only
ratios and differences within one run mean much):

- ``in-process``: ``Forecaster.forecast`` of the app's own Forecaster, called directly (no JSON);
- ``asgi``: the app (``service.app.create_app``, default settings) through ``httpx.ASGITransport``: routing,
  middleware, validation, the micro-batcher and its model thread, JSON; no socket, no HTTP parser;
- ``live``: ``python -m service.cli serve`` of this tree on 127.0.0.1 (a child process, default settings);
- ``live-before`` (with ``--baseline-tree DIR``): the same server run from another checkout, the "before".

Every HTTP variant posts the same body bytes with ``httpx`` and parses the answer with orjson. Reported per
variant: the wall p50 and p90 (ms); the wall time less the model time the server reports
(``timing_ms.compute``), p50: what the service adds to a request, which the model's noise on a shared machine
does not blur; the CPU time per request, of the whole process and of its event-loop thread (in-process and
ASGI: this process's, the client included; live: the server's, from /proc/PID/task/TID/schedstat); and the
differences from in-process. The live servers' answers must equal each other but for ``timing_ms``, and the
ASGI answer's trajectories the in-process ones.

    python scripts/benchmark_http_overhead.py [--agents 1 64] [--rounds 40] [--baseline-tree /work/main]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import orjson

from model.forecaster import DEFAULT_CHECKPOINT, Forecaster, SceneForecast, SceneRequest
from service.app import create_app
from service.settings import Settings
from service.testing import ServeProcess, walking_scene

READY_TIMEOUT_S = 180.0
HEADERS = {"content-type": "application/json"}
WARMUP_ROUNDS = 3


def thread_cpu_s(pid: int, tid: int) -> float:
    """CPU seconds thread ``tid`` of process ``pid`` has run, from /proc (schedstat: nanoseconds)."""
    with open(f"/proc/{pid}/task/{tid}/schedstat", encoding="ascii") as handle:
        return int(handle.read().split()[0]) / 1e9


def process_cpu_s(pid: int) -> float:
    """CPU seconds of all the threads of process ``pid``."""
    total = 0.0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            total += thread_cpu_s(pid, int(tid))
        except FileNotFoundError:  # a thread that ended meanwhile
            pass
    return total


def request_body(n_agents: int, seed: int) -> bytes:
    agents = [{"id": a["id"], "history": a["history"].tolist()} for a in walking_scene(n_agents)]
    return orjson.dumps({"agents": agents, "num_samples": 20, "seed": seed})


def answer(content: bytes) -> tuple[dict, float]:
    """A forecast response without its timing (the only part that differs between equal answers), and the
    server's model time (ms)."""
    body = orjson.loads(content)
    return body, body.pop("timing_ms")["compute"]


def same_as_in_process(body: dict, local: SceneForecast) -> None:
    """The service must answer what ``Forecaster.forecast`` does for the same request and seed."""
    got = np.array([f["trajectories"] for f in body["forecasts"]])
    if not np.array_equal(got, local.trajectories):
        raise AssertionError("the ASGI answer differs from the in-process forecast")


class Samples:
    def __init__(self) -> None:
        self.wall_ms: list[float] = []
        self.cpu_ms: list[float] = []  # the process's, every thread
        self.loop_ms: list[float] = []  # the event loop thread's (none in-process)
        self.beyond_ms: list[float] = []  # wall minus the server's own model time (timing_ms.compute)

    def add(self, wall_s: float, cpu_s: float, loop_s: float | None, compute_ms: float | None = None) -> None:
        self.wall_ms.append(wall_s * 1000.0)
        if compute_ms is not None:
            self.beyond_ms.append(wall_s * 1000.0 - compute_ms)
        self.cpu_ms.append(cpu_s * 1000.0)
        if loop_s is not None:
            self.loop_ms.append(loop_s * 1000.0)

    def row(self, name: str, base: Samples | None) -> str:
        p50 = statistics.median(self.wall_ms)
        p90 = float(np.percentile(self.wall_ms, 90))
        cpu = statistics.mean(self.cpu_ms)
        loop = f"{statistics.mean(self.loop_ms):.2f}" if self.loop_ms else ""
        beyond = f"{statistics.median(self.beyond_ms):.2f}" if self.beyond_ms else ""
        if base is None:
            return f"| {name} | {p50:.2f} | {p90:.2f} | {beyond} | {cpu:.2f} | {loop} | | |"
        b50, bcpu = statistics.median(base.wall_ms), statistics.mean(base.cpu_ms)
        return (f"| {name} | {p50:.2f} | {p90:.2f} | {beyond} | {cpu:.2f} | {loop} | {p50 - b50:+.2f} | "
                f"{cpu - bcpu:+.2f} |")


Clock = tuple[float, float, float]  # wall, process CPU, event-loop thread CPU (seconds)


def live_clock(pid: int) -> Clock:
    return time.perf_counter(), process_cpu_s(pid), thread_cpu_s(pid, pid)  # the main thread runs the loop


def own_clock() -> Clock:
    return time.perf_counter(), time.process_time(), time.thread_time()


def since(start: Clock, now: Clock) -> Clock:
    return now[0] - start[0], now[1] - start[1], now[2] - start[2]


async def run_workload(n_agents: int, rounds: int, fc: Forecaster, asgi: httpx.AsyncClient,
                       live: dict[str, tuple[httpx.Client, int]]) -> dict[str, Samples]:
    seed = 7
    body = request_body(n_agents, seed)
    hist = [np.asarray(a["history"], dtype=np.float64) for a in walking_scene(n_agents)]
    request = SceneRequest(hist, 20, fc.info.default_tokens, fc.info.default_guidance_scale, seed)
    samples = {name: Samples() for name in ["in-process", "asgi", *live]}
    for r in range(rounds + WARMUP_ROUNDS):
        keep = r >= WARMUP_ROUNDS
        start = own_clock()
        local = fc.forecast([request])[0]
        wall, cpu, _ = since(start, own_clock())
        if keep:
            samples["in-process"].add(wall, cpu, None)
        start = own_clock()
        response = await asgi.post("/v1/forecast", content=body, headers=HEADERS)
        parsed, compute_ms = answer(response.content)
        if r == 0:
            same_as_in_process(parsed, local)
        if keep:
            samples["asgi"].add(*since(start, own_clock()), compute_ms)
        answers = []
        for name, (client, pid) in live.items():
            start = live_clock(pid)
            got = client.post("/v1/forecast", content=body, headers=HEADERS)
            assert got.status_code == 200, got.text
            parsed, compute_ms = answer(got.content)
            answers.append(parsed)
            if keep:
                samples[name].add(*since(start, live_clock(pid)), compute_ms)
        if any(a != answers[0] for a in answers):
            raise AssertionError("the live servers' answers differ")
    return samples


async def main_async(args: argparse.Namespace) -> None:
    app = create_app(Settings(checkpoint=args.checkpoint, api_key=None))
    env = {"REACHCAST_API_KEY": ""}
    with tempfile.TemporaryDirectory() as logs:
        servers = {"live": ServeProcess(args.checkpoint, Path(logs), env, "warning")}
        if args.baseline_tree:
            tree = Path(args.baseline_tree).resolve()
            servers["live-before"] = ServeProcess(args.checkpoint, Path(logs), {**env, "PYTHONPATH": str(tree)},
                                                  "warning", repo=tree)
        try:
            async with app.router.lifespan_context(app):
                svc = app.state.service
                while not svc.ready:
                    await asyncio.sleep(0.05)
                for server in servers.values():
                    server.wait_ready(READY_TIMEOUT_S)
                clients = {name: httpx.Client(base_url=s.url, timeout=300) for name, s in servers.items()}
                transport = httpx.ASGITransport(app=app)
                async with httpx.AsyncClient(transport=transport, base_url="http://asgi", timeout=300) as asgi:
                    live = {name: (clients[name], servers[name].pid) for name in servers}
                    for n in args.agents:
                        rounds = args.rounds if n <= 8 else args.rounds_large
                        samples = await run_workload(n, rounds, svc.forecaster, asgi, live)
                        report(n, rounds, samples)
                for client in clients.values():
                    client.close()
        finally:
            for server in servers.values():
                server.terminate()


def report(n_agents: int, rounds: int, samples: dict[str, Samples]) -> None:
    base = samples["in-process"]
    print(f"\n{n_agents} agent(s) x 20 samples, guided, {rounds} rounds\n")
    print("| variant | wall p50 ms | wall p90 ms | wall - server model time, p50 ms | CPU ms/request | "
          "event-loop thread CPU ms/request | p50 - in-process | CPU - in-process |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, s in samples.items():
        print(s.row(name, None if s is base else base))
    for name, s in samples.items():
        if s is not base:
            print(f"{name}: {n_agents * 1000.0 / statistics.median(s.wall_ms):.0f} agent-forecasts/s at p50")
    print(flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    p.add_argument("--agents", type=int, nargs="+", default=[1, 64])
    p.add_argument("--rounds", type=int, default=40, help="rounds at up to 8 agents")
    p.add_argument("--rounds-large", type=int, default=10, help="rounds above 8 agents")
    p.add_argument("--baseline-tree", default=None, help="a checkout whose server is the 'before' variant")
    asyncio.run(main_async(p.parse_args()))


if __name__ == "__main__":
    main()
