"""In-process speed of the Forecaster against a peer forecaster on the same machine, in the same run.

For each kind of request (the default request, ``guidance_scale`` 1, and ``draw`` 200) at 1, 8 and 64 agents
x 20 samples, 3 tokens, on seeded synthetic walkers: the p50 latency of ``Forecaster.forecast`` and, taking
turns with it at least twice, the peer's own timing of the same scene sizes (Trajectron++, run as a separate
process by its ``peer.py time``). The result is the ratio, measured in one run: an absolute time holds only on
the machine and at the hour it was taken. ``--baseline-src DIR`` also times another source tree of this
project (for example a worktree of the previous commit), in its own process, in the same alternation.
``--http`` also times the same requests over HTTP: ``reachcast serve`` on 127.0.0.1 with its default settings,
one client (``httpx``, keep-alive) sending ``POST /v1/forecast``, in the same alternation.

    python scripts/benchmark_speed.py --peer ../shared/peers/trajectronpp [--agents 1 8 64] [--rounds 10]
        [--threads 2] [--checkpoint DIR] [--baseline-src DIR] [--http] [--out-dir scripts/results/speed]

It refuses to run when the 1-minute load average is above 1.5 (the machine is not idle; ``--force`` runs and
records it). Writes speed.json and speed.md: the ratios, the machine, its load, the fp32 matmul peak measured
in the same run, the share of it each request achieves, and torch.profiler's top ops of the 64-agent default
request.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

SAMPLES, TOKENS = 20, 3
KINDS = {"default": {}, "guided": {"guidance_scale": 1.0}, "draw200": {"draw": 200}}
DRAW_AGENTS = (1, 8)  # draw 200 is timed where the acceptance compares it (8 agents) and at one


def walkers(n: int, dt: float = 0.4, seed: int = 0) -> list[np.ndarray]:
    """n synthetic 8-point histories: 0.5-1.5 m/s, random heading, slow turns, 2 cm noise, ~4 m^2 per agent."""
    rng = np.random.default_rng(seed)
    side = 2.0 * np.sqrt(n)
    out = []
    for _ in range(n):
        heading = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, 0.05, 7))
        step = rng.uniform(0.5, 1.5) * dt * np.stack([np.cos(heading), np.sin(heading)], 1)
        pts = rng.uniform(-side / 2, side / 2, 2) + np.concatenate([np.zeros((1, 2)), np.cumsum(step, 0)])
        out.append(pts + rng.normal(0, 0.02, pts.shape))
    return out


def _request(kind: str, agents: int, seed: int, default_scale: float):
    from model.forecaster import SceneRequest

    opts = {"guidance_scale": default_scale, **KINDS[kind]}
    return SceneRequest(walkers(agents), SAMPLES, TOKENS, opts["guidance_scale"], seed, draw=opts.get("draw", 0))


def workloads(agents: list[int]) -> list[tuple[str, int]]:
    return [(k, a) for k in KINDS for a in agents if k != "draw200" or a in DRAW_AGENTS]


def time_ours(checkpoint: str | None, agents: list[int], rounds: int) -> dict[str, float]:
    """p50 milliseconds of each workload ("kind/agents"), with this process's model package."""
    from model.forecaster import Forecaster

    fc = Forecaster.load(checkpoint)
    scale = fc.info.default_guidance_scale
    out = {}
    for kind, n in workloads(agents):
        for seed in range(2):  # warm-up
            fc.forecast([_request(kind, n, seed, scale)])
        ts = []
        for seed in range(rounds if n <= 8 else max(2, rounds // 3)):
            req = _request(kind, n, 100 + seed, scale)
            t0 = time.perf_counter()
            fc.forecast([req])
            ts.append((time.perf_counter() - t0) * 1000)
        out[f"{kind}/{n}"] = float(np.median(ts))
    return out


def _body(kind: str, agents: int, seed: int) -> dict:
    """The JSON of ``_request``'s request for ``POST /v1/forecast`` (the service's default guidance unless the
    kind sets one)."""
    return {"agents": [{"id": str(i), "history": h.tolist()} for i, h in enumerate(walkers(agents))],
            "num_samples": SAMPLES, "num_tokens": TOKENS, "seed": seed, **KINDS[kind]}


def time_http(checkpoint: str | None, agents: list[int], rounds: int, threads: int) -> dict[str, float]:
    """p50 milliseconds of each workload over HTTP: one client, ``POST /v1/forecast``, keep-alive, against
    ``reachcast serve`` (default settings, ``threads`` torch threads) started for this and stopped after."""
    import httpx

    # Here, not at import: the --baseline-src child runs this file with the other tree's model on PYTHONPATH, and
    # this tree ahead of it on sys.path would time this tree twice.
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from model.forecaster import DEFAULT_CHECKPOINT
    from tests.serve_process import ServeProcess

    env = {"OMP_NUM_THREADS": str(threads)}
    with tempfile.TemporaryDirectory() as tmp, ServeProcess(checkpoint or DEFAULT_CHECKPOINT, Path(tmp), env=env,
                                                              log_level="warning") as server:
        server.wait_ready()
        out = {}
        with httpx.Client(base_url=server.url, timeout=60.0) as client:
            for kind, n in workloads(agents):
                for seed in range(2):  # warm-up
                    client.post("/v1/forecast", json=_body(kind, n, seed)).raise_for_status()
                ts = []
                for seed in range(rounds if n <= 8 else max(2, rounds // 3)):
                    body = _body(kind, n, 100 + seed)
                    t0 = time.perf_counter()
                    client.post("/v1/forecast", json=body).raise_for_status()
                    ts.append((time.perf_counter() - t0) * 1000)
                out[f"{kind}/{n}"] = float(np.median(ts))
        server.terminate()
    return out


def time_in_process(src: Path, checkpoint: str | None, agents: list[int], rounds: int, threads: int) -> dict:
    """``time_ours`` in a fresh process whose ``model`` package comes from the source tree ``src``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ours.json"
        cmd = [sys.executable, __file__, "--ours-only", str(out), "--threads", str(threads), "--rounds", str(rounds),
               "--agents", *map(str, agents)] + (["--checkpoint", checkpoint] if checkpoint else [])
        env = dict(os.environ, PYTHONPATH=str(src))
        subprocess.run(cmd, check=True, env=env, cwd=src)
        return json.loads(out.read_text())


def time_peer(peer: Path, agents: list[int], threads: int) -> dict[str, float]:
    """The peer's own median milliseconds per scene of N agents x 20 samples (``peer.py time``)."""
    python = subprocess.run(["bash", str(peer / "setup.sh")], check=True, capture_output=True, text=True).stdout
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "peer.json"
        subprocess.run([python.strip(), str(peer / "peer.py"), "time", "--threads", str(threads), "--agents",
                        *map(str, agents), "--json", str(out)], check=True, stdout=subprocess.DEVNULL)
        return {str(r["agents"]): float(r["ms"]) for r in json.loads(out.read_text())["rows"]}


def fp32_peak_gflops(reps: int = 5) -> float:
    """The best fp32 matmul rate of this machine now (square 2048 and the denoiser's FFN shapes)."""
    best = 0.0
    for m, k, n in ((2048, 2048, 2048), (5120, 128, 512), (5120, 512, 128)):
        a, b = torch.randn(m, k), torch.randn(k, n)
        for _ in range(reps):
            t0 = time.perf_counter()
            torch.mm(a, b)
            best = max(best, 2 * m * k * n / (time.perf_counter() - t0) / 1e9)
    return best


def gflop_per_call(checkpoint: str | None, agents: list[int]) -> dict[str, float]:
    """FLOPs of each workload (matmul-like ops, FlopCounterMode, on the unfused attention path)."""
    from model.forecaster import Forecaster

    fc = Forecaster.load(checkpoint)
    out = {}
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)  # the fused path is invisible to the counter
    try:
        for kind, n in workloads(agents):
            with FlopCounterMode(display=False) as counter:
                fc.forecast([_request(kind, n, 0, fc.info.default_guidance_scale)])
            out[f"{kind}/{n}"] = counter.get_total_flops() / 1e9
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return out


def top_ops(checkpoint: str | None, agents: int, calls: int = 3) -> str:
    from model.forecaster import Forecaster

    fc = Forecaster.load(checkpoint)
    req = _request("default", agents, 0, fc.info.default_guidance_scale)
    fc.forecast([req])
    t0 = time.perf_counter()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fc.forecast([req])
    wall = (time.perf_counter() - t0) * 1000 / calls
    ops = prof.key_averages()
    self_ms = sum(e.self_cpu_time_total for e in ops) / 1000 / calls
    return (f"default request, {agents} agents x {SAMPLES}: wall {wall:.1f} ms per call (profiled); torch ops' self "
            f"CPU {self_ms:.1f} ms; the rest is Python and numpy outside torch ops\n"
            + ops.table(sort_by="self_cpu_time_total", row_limit=12))


def machine() -> str:
    from model.host import machine_summary  # here, not at import: the --baseline-src child may run an older model

    return (f"{machine_summary()}, torch {torch.__version__} "
            f"(CPU capability {torch.backends.cpu.get_cpu_capability()})")


def checkpoint_identity(path: str | None) -> str:
    """The timed bundle's name and sha256 (the first 16 hex digits), as GET /v1/model reports them."""
    from model.engines.registry import load_checkpoint
    from model.forecaster import DEFAULT_CHECKPOINT

    loaded = load_checkpoint(DEFAULT_CHECKPOINT if path is None else path)
    return f"{loaded.manifest.get('name', '?')} ({loaded.identity[:16]})"


def render(res: dict) -> str:
    meta, peer = res["meta"], res["peer_ms"]
    lines = ["# Speed against Trajectron++, in-process, same machine, same run", "",
             f"Command: `{meta['command']}`. Machine: {meta['machine']}. Date: {meta['date']} (commit "
             f"{meta['commit']}, checkpoint {meta.get('checkpoint', '?')}). Threads: {meta['threads']}. "
             f"Load average at start {meta['load_start']}, at end "
             f"{meta['load_end']}. fp32 matmul peak measured in this run: {res['peak_gflops']:.0f} GFLOP/s.", "",
             "p50 ms per call, the median over the alternating repetitions; ratio = peer ms / ours ms "
             "(above 1: ours is faster). Achieved: GFLOP per call / p50, as a share of the fp32 peak.", "",
             "| request | agents x 20 | Trajectron++ ms | ours ms | ours / peer speed | achieved |"
             + (" over HTTP ms | HTTP / peer speed |" if res.get("http_ms") else "")
             + (" before (baseline tree) ms | before / now |" if res.get("baseline_ms") else ""),
             "|---|---|---|---|---|---|" + ("---|---|" if res.get("http_ms") else "")
             + ("---|---|" if res.get("baseline_ms") else "")]
    for key, ms in res["ours_ms"].items():
        kind, n = key.split("/")
        p = peer.get(n)
        share = res["gflop"][key] / (ms / 1000) / res["peak_gflops"]
        row = f"| {kind} | {n} | {p:.1f} | {ms:.1f} | {p / ms:.2f}x | {share:.1%} |"
        if res.get("http_ms"):
            h = res["http_ms"][key]
            row += f" {h:.1f} | {p / h:.2f}x |"
        if res.get("baseline_ms"):
            b = res["baseline_ms"][key]
            row += f" {b:.1f} | {b / ms:.2f}x |"
        lines.append(row)
    draw8, default8 = res["ours_ms"].get("draw200/8"), res["ours_ms"].get("default/8")
    if draw8 and default8:
        lines += ["", f"`draw` 200 at 8 agents takes {draw8 / default8:.2f}x the default request at 8 agents."]
    if res.get("http_ms"):
        added = res["http_ms"]["default/1"] - res["ours_ms"]["default/1"]
        lines += ["", f"HTTP adds {added:.1f} ms to the 1-agent default request (over HTTP minus in-process)."]
    lines += ["", "Each repetition (peer first, then ours" + (", then ours over HTTP" if res.get("http_ms") else "")
              + "):", ""]
    for i, rep in enumerate(res["repetitions"]):
        lines.append(f"- {i + 1}: peer {rep['peer']}; ours {rep['ours']}"
                     + (f"; over HTTP {rep['http']}" if "http" in rep else ""))
    lines += ["", "## Top ops", "", "```", res["profile"], "```", ""]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--peer", type=Path, help="the peer's folder (its setup.sh and peer.py)")
    p.add_argument("--checkpoint", help="our checkpoint (default: the shipped one)")
    p.add_argument("--baseline-src", type=Path, help="another source tree of this project to time alike")
    p.add_argument("--agents", type=int, nargs="+", default=[1, 8, 64])
    p.add_argument("--rounds", type=int, default=10, help="timed calls per workload (a third above 8 agents)")
    p.add_argument("--repetitions", type=int, default=2, help="turns of peer and ours (at least 2)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--http", action="store_true", help="also time the requests over HTTP (reachcast serve)")
    p.add_argument("--force", action="store_true", help="run even when the machine is not idle (recorded)")
    p.add_argument("--out-dir", type=Path, default=Path(__file__).resolve().parent / "results" / "speed")
    p.add_argument("--ours-only", metavar="JSON", help=argparse.SUPPRESS)  # the child process of --baseline-src
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.ours_only:
        Path(args.ours_only).write_text(json.dumps(time_ours(args.checkpoint, args.agents, args.rounds)))
        return
    if args.peer is None or not (args.peer / "peer.py").is_file():
        sys.exit(f"--peer must name the peer's folder (with peer.py); got {args.peer}")
    load = os.getloadavg()
    if load[0] > 1.5 and not args.force:
        sys.exit(f"the machine is busy (load average {load[0]:.2f} > 1.5): timings would measure the other jobs; "
                 "run it on an idle machine, or pass --force to record a busy run")
    here = Path(__file__).resolve().parents[1]
    reps = []
    for _ in range(max(2, args.repetitions)):
        rep = {"peer": time_peer(args.peer, args.agents, args.threads),
               "ours": time_in_process(here, args.checkpoint, args.agents, args.rounds, args.threads)}
        if args.http:
            rep["http"] = time_http(args.checkpoint, args.agents, args.rounds, args.threads)
        if args.baseline_src:
            rep["baseline"] = time_in_process(args.baseline_src, args.checkpoint, args.agents, args.rounds,
                                              args.threads)
        reps.append(rep)
        print(json.dumps(rep), flush=True)

    def median(who: str) -> dict[str, float]:
        return {k: float(np.median([r[who][k] for r in reps])) for k in reps[0][who]}

    from model.host import source_commit  # here, not at import: the --baseline-src child may run an older model

    commit = source_commit(here)
    res = {"peer_ms": median("peer"), "ours_ms": median("ours"), "repetitions": reps,
           "baseline_ms": median("baseline") if args.baseline_src else None,
           "http_ms": median("http") if args.http else None,
           "peak_gflops": fp32_peak_gflops(), "gflop": gflop_per_call(args.checkpoint, args.agents),
           "profile": top_ops(args.checkpoint, max(args.agents)),
           "meta": {"command": "python scripts/benchmark_speed.py " + " ".join(sys.argv[1:]), "machine": machine(),
                    "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="minutes"), "commit": commit,
                    "checkpoint": checkpoint_identity(args.checkpoint),
                    "threads": args.threads, "load_start": [round(x, 2) for x in load],
                    "load_end": [round(x, 2) for x in os.getloadavg()]}}
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "speed.json").write_text(json.dumps(res, indent=1) + "\n")
    (args.out_dir / "speed.md").write_text(render(res))
    print(render(res))


if __name__ == "__main__":
    main()
