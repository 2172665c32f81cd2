"""Stream benchmark: how many concurrent /v1/stream sessions one ``reachcast serve`` keeps within 100 ms.

Starts the server (the shipped checkpoint unless ``--checkpoint``) as a child process on 127.0.0.1. A baseline
first: one client POSTing /v1/forecast for a 14-agent scene at 2.5 Hz (the one-shot cost of one tick). Then,
for each input rate (2.5 Hz and 10 Hz by default), N concurrent sessions run for ``--duration`` seconds; each
streams its own scene of 8-20 walkers (drawn per session) at that rate, with random phases, and its client
measures every tick's latency (frame sent to forecast received). N doubles from 1 until a run fails (p99 tick
latency above ``--p99-ms`` or any skipped frame; at least ``--min-levels`` levels run), then is bisected; the
largest passing N is reported with the server's CPU (user + system time over wall time; 100 % = one core) and
resident memory. Last, the replay client streams the first ``--replay-s`` seconds of an ETH/UCY test scene in
real time (``--eth-ucy FILE``). Writes ``<out>.json`` (default scripts/results/stream), which the results file
``<out>.md`` quotes.

    python scripts/benchmark_stream.py [--rates 2.5 10] [--duration 20] [--eth-ucy FILE] [--out PREFIX]
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from provenance import commit, machine

from clients.recording import frames as recording_frames
from clients.recording import read_rows
from clients.replay import replay
from clients.stream import ReachcastStream

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests/ holds the server harness the benchmarks share with the tests
from tests.serve_process import ServeProcess, proc_status  # noqa: E402

DEFAULT_CHECKPOINT = REPO / "model" / "weights" / "default"
DEFAULT_OUT = REPO / "scripts" / "results" / "stream"
MAX_N = 128


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def walkers(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    n = int(rng.integers(8, 21))
    return [(rng.uniform(-8, 8, 2), rng.uniform(-1.4, 1.4, 2)) for _ in range(n)]


async def session(url: str, rate: float, duration_s: float, seed: int, samples: list, skipped: list) -> None:
    rng = np.random.default_rng(seed)
    scene = walkers(rng)
    await asyncio.sleep(float(rng.uniform(0, 1 / rate)))  # phases spread over one period
    sent: dict[float, float] = {}
    async with ReachcastStream(url, seed=seed) as stream:
        n_frames = int(duration_s * rate)
        last_t = round((n_frames - 1) / rate, 6)

        async def receive() -> None:
            while True:
                f = await stream.recv()
                samples.append((time.perf_counter() - sent.pop(f.t)) * 1000.0)
                skipped.append(f.skipped)
                if f.t == last_t:
                    return

        receiver = asyncio.create_task(receive())
        start = time.perf_counter()
        for k in range(n_frames):
            t = round(k / rate, 6)
            await asyncio.sleep(max(0.0, start + t - time.perf_counter()))
            sent[t] = time.perf_counter()
            await stream.send(t, {f"w{i}": tuple(p + v * t) for i, (p, v) in enumerate(scene)})
        await asyncio.wait_for(receiver, 60)


def run_level(server: ServeProcess, rate: float, n: int, args: argparse.Namespace) -> dict:
    samples: list[float] = []
    skipped: list[int] = []
    cpu0, wall0 = cpu_seconds(server.pid), time.perf_counter()

    async def all_sessions() -> None:
        await asyncio.gather(*(session(server.url, rate, args.duration, 1000 * n + s, samples, skipped)
                               for s in range(n)))

    error = None
    try:
        asyncio.run(all_sessions())
    except Exception as exc:  # noqa: BLE001 - a failed level is a result, recorded as such
        error = f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - wall0
    rss = proc_status(server.pid)
    p99 = float(np.percentile(samples, 99)) if samples else None
    ok = error is None and p99 is not None and p99 <= args.p99_ms and sum(skipped) == 0
    row = {"rate_hz": rate, "streams": n, "ticks": len(samples), "skipped": int(sum(skipped)),
           "p50_ms": float(np.percentile(samples, 50)) if samples else None, "p99_ms": p99,
           "server_cpu_pct": round(100 * (cpu_seconds(server.pid) - cpu0) / wall, 1),
           "rss_mib": round(rss["VmRSS"] / 1024, 1), "peak_rss_mib": round(rss["VmHWM"] / 1024, 1),
           "ok": ok, "error": error}
    print(json.dumps(row), flush=True)
    return row


def largest_passing(server: ServeProcess, rate: float, args: argparse.Namespace) -> list[dict]:
    """Levels 1, 2, 4, ... until one fails (but at least ``--min-levels`` of them), then a bisection."""
    rows, good, bad, n = [], 0, None, 1
    while n <= MAX_N:
        row = run_level(server, rate, n, args)
        rows.append(row)
        if not row["ok"] and bad is None:
            bad = n
        if row["ok"] and bad is None:
            good = n
        if bad is not None and len(rows) >= args.min_levels:
            break
        n *= 2
    while bad is not None and bad - good > 1:
        mid = (good + bad) // 2
        row = run_level(server, rate, mid, args)
        rows.append(row)
        good, bad = (mid, bad) if row["ok"] else (good, mid)
    return rows


async def post_baseline(url: str, rate: float, duration_s: float) -> dict:
    """The same work one-shot: POST /v1/forecast with a 14-agent scene's tracks (timestamps) at ``rate``."""
    rng = np.random.default_rng(7)
    scene = [(rng.uniform(-8, 8, 2), rng.uniform(-1.4, 1.4, 2)) for _ in range(14)]
    times = np.arange(0, 3.2, 0.4)
    agents = [{"id": f"w{i}", "history": [list(p + v * t) for t in times], "timestamps": times.tolist()}
              for i, (p, v) in enumerate(scene)]
    latencies = []
    async with httpx.AsyncClient(base_url=url, timeout=60) as client:
        start = time.perf_counter()
        for k in range(int(duration_s * rate)):
            await asyncio.sleep(max(0.0, start + k / rate - time.perf_counter()))
            t0 = time.perf_counter()
            r = await client.post("/v1/forecast", json={"agents": agents, "seed": k})
            r.raise_for_status()
            latencies.append((time.perf_counter() - t0) * 1000.0)
    return {"rate_hz": rate, "agents": 14, "requests": len(latencies),
            "p50_ms": float(np.percentile(latencies, 50)), "p99_ms": float(np.percentile(latencies, 99))}


def replay_eth_ucy(server: ServeProcess, path: Path, args: argparse.Namespace) -> dict:
    frames = recording_frames(read_rows(path.read_text()))
    first = frames[0][0]
    span = [f for f in frames if (f[0] - first) / 25.0 < args.replay_s]
    stats = asyncio.run(replay(server.url, span, fps=25.0, speed=1.0, progress=None, seed=0))
    agents = [len(a) for _, a in span]
    return {"file": str(path), "seconds": args.replay_s, "frames": len(span),
            "agents_per_frame": {"mean": float(np.mean(agents)), "max": int(max(agents))}, **stats.summary()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--rates", type=float, nargs="+", default=[2.5, 10.0])
    p.add_argument("--duration", type=float, default=20.0, help="seconds per level")
    p.add_argument("--p99-ms", type=float, default=100.0)
    p.add_argument("--min-levels", type=int, default=3, help="run at least this many levels per rate")
    p.add_argument("--eth-ucy", type=Path, help="an ETH/UCY test file to replay in real time")
    p.add_argument("--replay-s", type=float, default=120.0)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    env = {"REACHCAST_MAX_STREAMS": str(MAX_N), "REACHCAST_MAX_QUEUE": str(2 * MAX_N)}
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as work, ServeProcess(args.checkpoint, Path(work), env=env,
                                                              log_level="warning") as server:
        server.wait_ready(180)
        sha = httpx.get(server.url + "/v1/model", timeout=30).json()["checkpoint_sha256"]
        baseline = asyncio.run(post_baseline(server.url, 2.5, args.duration))
        print(json.dumps(baseline), flush=True)
        levels = {str(rate): largest_passing(server, rate, args) for rate in args.rates}
        eth = replay_eth_ucy(server, args.eth_ucy, args) if args.eth_ucy else None
        print(json.dumps(eth), flush=True)
        server.terminate()
    result = {"command": "python " + shlex.join(sys.argv), "machine": machine(), "commit": commit(),
              "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="minutes"),
              "checkpoint_sha256": sha, "load_average_start": load0,
              "load_average_end": os.getloadavg()[0], "post_baseline": baseline, "levels": levels, "replay": eth}
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
