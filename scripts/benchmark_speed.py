"""In-process latency, throughput and FLOP efficiency of ``model.forecaster.Forecaster``.

Workloads: 1, 8, 64 and 256 agents x 20 samples, 3 tokens (12 steps), guided (the checkpoint's
``default_guidance_scale``) and unguided (0), DDPM (all K steps) and DDIM (``fc.ddim_steps = 5``).
Histories are synthetic walkers (8 points, 0.5-1.5 m/s, slowly turning, seeded). After a warm-up,
``--rounds`` timed calls (``--rounds-large`` for 64 and 256 agents) give p50/p99 latency,
agent-forecasts/s (agents / p50) and samples/s. One more call per workload, apart from the timing,
runs under ``torch.utils.flop_counter.FlopCounterMode`` (matmul-like ops only: mm, bmm, addmm,
attention; the guidance backward included), giving GFLOP per forecast and achieved GFLOP/s at p50,
compared with the fp32 matmul GFLOP/s torch reaches in the same run (square 1024 and 2048, and the
denoiser's shape (rows*4, 128) @ (128, 512), rows = 1280). ``--profile`` adds torch.profiler's top-15
ops by self CPU time for 64 agents and 1 agent x 20 guided. Writes scripts/results/speed.md and a JSON.
About 3 minutes with the defaults on the idle 2-core machine. Run it idle: with other jobs on the cores,
2 threads wait on descheduled peers and calls get up to 100x slower (the results then carry a warning).

    python scripts/benchmark_speed.py [--checkpoint DIR] [--threads 2] [--rounds 20] [--rounds-large 5] \
        [--agents 1 8 64 256] [--profile] [--json scripts/results/speed.json]

Before/after a change (``--source DIR`` imports ``model`` from another source tree, e.g. a worktree of
an older commit; DDIM rows are skipped where its Forecaster has no ``ddim_steps``):

    git worktree add /tmp/reachcast-before c1b0f26
    python scripts/benchmark_speed.py --source /tmp/reachcast-before --json /tmp/before.json --profile
    python scripts/benchmark_speed.py --json /tmp/after.json --profile
    python scripts/benchmark_speed.py --compare /tmp/before.json /tmp/after.json

The first writes only its JSON (``--md`` to also write a markdown file), the second writes speed.md,
the third appends (or replaces) a "Before/after" section in speed.md: p50/p99 and their after/before ratios.

Accuracy against speed: ``--models NAME=DIR ...`` times 64 agents x 20 (guided and unguided, DDPM) for
each extra checkpoint, with its policy's parameter count; ``--accuracy-json PATH`` (rows
``{"model": NAME, "ade": .., "fde": ..}``) puts minADE/minFDE beside them:

    python scripts/benchmark_speed.py --profile --models transformer=runs/folds/eth mlp=runs/folds_mlp/eth \
        d64=runs/folds_d64/eth --accuracy-json /tmp/accuracy_eth.json
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

RESULTS = Path(__file__).resolve().parent / "results"
MACHINE = "x86_64 CPU sandbox, 2 cores, 24 GB"
SAMPLES, TOKENS, DDIM_STEPS = 20, 3, 5
TARGETS = {"latency_1_ms": 25.0, "afps_64": 200.0, "matmul_pct_64": 30.0}


def import_model(source: str | None):
    """``model.forecaster`` from ``source`` (put first on sys.path) or from wherever it is installed."""
    if source:
        sys.path.insert(0, str(Path(source).resolve()))
    mod = importlib.import_module("model.forecaster")
    if source and not Path(mod.__file__).resolve().is_relative_to(Path(source).resolve()):
        raise SystemExit(f"--source {source}: model was imported from {mod.__file__} instead")
    return mod


def git_commit(path: Path) -> str:
    def git(*a: str) -> str:
        return subprocess.run(["git", "-C", str(path), *a], capture_output=True, text=True).stdout.strip()
    dirty = git("status", "--porcelain", "--untracked-files=no", "model")
    return git("rev-parse", "--short", "HEAD") + ("+dirty(model/)" if dirty else "")


def walkers(n: int, dt: float, seed: int = 0) -> list[np.ndarray]:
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


def set_sampler(fc, sampler: str) -> bool:
    """Point fc at DDPM or DDIM; False where this Forecaster cannot do DDIM."""
    if sampler == "ddim" and not hasattr(fc, "ddim_steps"):
        return False
    if hasattr(fc, "ddim_steps"):
        fc.ddim_steps = DDIM_STEPS if sampler == "ddim" else None
    return True


def time_calls(fc, req_of, rounds: int, warmup: int) -> list[float]:
    """Milliseconds of ``rounds`` forecast calls after ``warmup`` untimed ones (seed = round)."""
    times = []
    for r in range(warmup + rounds):
        req = req_of(r)
        t0 = time.perf_counter()
        fc.forecast([req])
        if r >= warmup:
            times.append((time.perf_counter() - t0) * 1000)
    return times


def count_flops(fc, req) -> int:
    # The fused inference path of nn.TransformerEncoderLayer is invisible to FlopCounterMode (it counts
    # about 7% of the real work); count on the unfused path, which computes the same products.
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with FlopCounterMode(display=False) as counter:
            fc.forecast([req])
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return int(counter.get_total_flops())


def matmul_gflops(threads: int, reps: int = 5) -> list[dict]:
    """fp32 matmul GFLOP/s (median of ``reps`` after one warm-up) for the reference shapes."""
    rows = []
    for name, (m, k, n) in {"square 1024": (1024, 1024, 1024), "square 2048": (2048, 2048, 2048),
                            "denoiser (1280*4,128)@(128,512)": (1280 * 4, 128, 512)}.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        inner = max(1, int(2e9 / (2 * m * k * n)))  # about 2 GFLOP per timed rep
        ts = []
        for r in range(reps + 1):
            t0 = time.perf_counter()
            for _ in range(inner):
                torch.mm(a, b)
            if r:
                ts.append((time.perf_counter() - t0) / inner)
        rows.append({"shape": name, "m": m, "k": k, "n": n, "threads": threads,
                     "gflops": 2 * m * k * n / float(np.median(ts)) / 1e9})
    return rows


def run_workload(fc, mod, agents: int, guided: bool, sampler: str, rounds: int, scale: float) -> dict | None:
    if not set_sampler(fc, sampler):
        return None
    hist = walkers(agents, fc.info["dt"])
    s = scale if guided else 0.0
    req_of = lambda r: mod.SceneRequest(hist, SAMPLES, TOKENS, s, r)  # noqa: E731
    times = time_calls(fc, req_of, rounds, warmup=2 if agents <= 8 else 1)
    flops = count_flops(fc, req_of(0))
    p50, p99 = float(np.percentile(times, 50)), float(np.percentile(times, 99))
    set_sampler(fc, "ddpm")
    return {"agents": agents, "samples": SAMPLES, "tokens": TOKENS, "guided": guided, "scale": s,
            "sampler": sampler, "steps": DDIM_STEPS if sampler == "ddim" else fc.info["diffusion_steps"],
            "rounds": rounds, "p50_ms": p50, "p99_ms": p99, "agent_forecasts_per_s": agents / (p50 / 1000),
            "samples_per_s": agents * SAMPLES / (p50 / 1000), "gflop_per_forecast": flops / 1e9,
            "achieved_gflops": flops / 1e9 / (p50 / 1000), "times_ms": times}


def profile_table(fc, mod, agents: int, scale: float, calls: int) -> str:
    hist = walkers(agents, fc.info["dt"])
    set_sampler(fc, "ddpm")
    req = mod.SceneRequest(hist, SAMPLES, TOKENS, scale, 0)
    fc.forecast([req])  # warm-up
    t0 = time.perf_counter()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fc.forecast([req])
    wall = (time.perf_counter() - t0) * 1000 / calls
    ops = prof.key_averages()
    self_ms = sum(e.self_cpu_time_total for e in ops) / 1000 / calls
    title = (f"{agents} agent(s) x {SAMPLES} guided (scale {scale}), DDPM, {calls} calls: wall {wall:.1f} ms per call "
             f"(profiled), torch ops' self CPU {self_ms:.1f} ms per call; the rest ({wall - self_ms:.1f} ms) is Python "
             f"and numpy outside torch ops, and profiler overhead")
    return title + "\n" + ops.table(sort_by="self_cpu_time_total", row_limit=15)


def extra_models(mod, specs: list[str], rounds: int, accuracy: dict) -> list[dict]:
    out = []
    for spec in specs:
        name, _, path = spec.partition("=")
        row = {"model": name, "path": path, **accuracy.get(name, {})}
        try:
            fc = mod.Forecaster.load(path)
        except Exception as e:  # an old --source tree may not read a newer bundle
            out.append({**row, "error": f"{type(e).__name__}: {e}"})
            continue
        pc = fc.policy.cfg
        params = sum(p.numel() for p in fc.policy.parameters())
        row.update(denoiser=pc.denoiser, d_model=pc.d_model, policy_params=params)
        scale = fc.info["default_guidance_scale"]
        for guided in (False, True):
            if guided and not scale > 0:
                continue  # no reachable sets (or no default scale): no guided row
            w = run_workload(fc, mod, 64, guided, "ddpm", rounds, scale)
            row["guided" if guided else "unguided"] = {k: w[k] for k in ("scale", "p50_ms", "p99_ms",
                                                                        "agent_forecasts_per_s")}
        out.append(row)
        times = ", ".join(f"{g} p50 {row[g]['p50_ms']:.1f} ms" for g in ("unguided", "guided") if g in row)
        print(f"model {name} ({pc.denoiser}, d_model {pc.d_model}, {params:,} params): {times}", flush=True)
    return out


def load_accuracy(path: str | None) -> dict:
    if not path:
        return {}
    rows = json.loads(Path(path).read_text())
    rows = rows.get("rows", rows) if isinstance(rows, dict) else rows
    return {r["model"]: {"ade": r.get("ade"), "fde": r.get("fde")} for r in rows}


def targets(rows: list[dict], matmul_ref: float, default_sampler: str = "ddpm") -> list[dict]:
    """The issue's speed targets, for each sampler (the bundle's default one is marked)."""
    out = []
    for sampler in ("ddpm", "ddim"):
        def find(agents, sampler=sampler):
            return next((r for r in rows if r["agents"] == agents and r["guided"] and r["sampler"] == sampler), None)
        one, many = find(1), find(64)
        name = f"{sampler.upper()}{' (default)' if default_sampler.startswith(sampler) else ''}"
        if one:
            out.append({"target": f"{name}: 1 agent x 20 guided p50 <= 25 ms", "value": f"{one['p50_ms']:.1f} ms",
                        "met": one["p50_ms"] <= TARGETS["latency_1_ms"]})
        if many:
            pct = 100 * many["achieved_gflops"] / matmul_ref
            out.append({"target": f"{name}: >= 200 agent-forecasts/s at 64 agents guided",
                        "value": f"{many['agent_forecasts_per_s']:.0f}/s", "met": many["agent_forecasts_per_s"] >= 200})
            out.append({"target": f"{name}: achieved FLOP/s >= 30% of matmul at 64 agents guided",
                        "value": f"{pct:.1f}%", "met": pct >= TARGETS["matmul_pct_64"]})
    return out


def yes(flag: bool) -> str:
    return "yes" if flag else "no"


def f1(x) -> str:
    return "—" if x is None else f"{x:.1f}" if abs(x) >= 10 else f"{x:.3g}"


def workload_table(rows: list[dict], ref: float, den: float) -> list[str]:
    out = ["| agents | guided | sampler (steps) | rounds | p50 ms | p99 ms | agent-forecasts/s | samples/s "
           "| GFLOP/forecast | achieved GFLOP/s | % of best matmul | % of denoiser-shape matmul |",
           "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        g = f"yes (s={r['scale']:g})" if r["guided"] else "no"
        out.append(f"| {r['agents']} | {g} | {r['sampler']} ({r['steps']}) | {r['rounds']} | {f1(r['p50_ms'])} "
                   f"| {f1(r['p99_ms'])} | {r['agent_forecasts_per_s']:.0f} | {r['samples_per_s']:.0f} "
                   f"| {r['gflop_per_forecast']:.3f} | {f1(r['achieved_gflops'])} "
                   f"| {100 * r['achieved_gflops'] / ref:.1f}% | {100 * r['achieved_gflops'] / den:.1f}% |")
    return out


def ratio_table(rows: list[dict]) -> list[str]:
    """Guided / unguided p50 for each (agents, sampler) measured both ways."""
    out = ["| agents | sampler | unguided p50 ms | guided p50 ms | guided / unguided |", "|---:|---|---:|---:|---:|"]
    for r in rows:
        if not r["guided"]:
            continue
        u = next((x for x in rows if not x["guided"] and x["agents"] == r["agents"] and x["sampler"] == r["sampler"]),
                 None)
        if u:
            out.append(f"| {r['agents']} | {r['sampler']} | {f1(u['p50_ms'])} | {f1(r['p50_ms'])} "
                       f"| {r['p50_ms'] / u['p50_ms']:.2f} |")
    return out


def models_table(models: list[dict]) -> list[str]:
    out = ["| model | denoiser | d_model | policy params | minADE | minFDE | unguided p50 ms | unguided agent-fc/s "
           "| guided p50 ms | guided agent-fc/s |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for m in models:
        if "error" in m:
            out.append(f"| {m['model']} | error: {m['error']} |||||||||")
            continue
        u, g = m.get("unguided", {}), m.get("guided", {})
        out.append(f"| {m['model']} | {m['denoiser']} | {m['d_model']} | {m['policy_params']:,} | {f1(m.get('ade'))} "
                   f"| {f1(m.get('fde'))} | {f1(u.get('p50_ms'))} | {f1(u.get('agent_forecasts_per_s'))} "
                   f"| {f1(g.get('p50_ms'))} | {f1(g.get('agent_forecasts_per_s'))} |")
    return out


def cpu_busy_share(seconds: float = 3.0) -> float:
    """Share of all cores' time spent busy over the next ``seconds`` (from /proc/stat), before we start.

    The load average is no use here: it counts this benchmark's own threads and decays over minutes.
    """
    def read() -> tuple[int, int]:
        fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        idle = fields[3] + fields[4]  # idle + iowait
        return sum(fields), idle

    try:
        total0, idle0 = read()
        time.sleep(seconds)
        total1, idle1 = read()
    except (OSError, ValueError, IndexError):
        return float("nan")
    return 1.0 - (idle1 - idle0) / max(total1 - total0, 1)


def busy(meta: dict) -> str:
    """A warning when other jobs used the cores just before the run (threads then wait on descheduled
    peers), else ""."""
    share = meta.get("busy_before", float("nan"))
    if not share > 0.15:
        return ""
    return (f"other processes kept {100 * share:.0f}% of the {os.cpu_count()} cores busy just before the run, so "
            f"these numbers include other jobs' time and are not results")


def write_md(res: dict, path: Path) -> None:
    m = res["meta"]
    ref = max(r["gflops"] for r in res["matmul"])
    den = res["matmul"][-1]["gflops"]
    lines = [f"# Speed ({m['date']})", "", f"Command: `{m['command']}`", "",
             f"Machine: {m['machine']}; Python {m['python']}, torch {m['torch']}, {m['threads']} threads. "
             f"CPU busy with other processes just before the run: {100 * m.get('busy_before', float('nan')):.0f}%; "
             f"load average (1/5/15 min) at the start {m['load_start']}, at the end {m['load_end']}. "
             f"Model source `{m['source']}` ({m['commit']}); checkpoint `{m['checkpoint']}`. "
             f"Run time {m['seconds']} s. The bundle samples with {res.get('default_sampler', 'ddpm')} by default.",
             "", "In-process `Forecaster.forecast`, one request per call, 20 samples, 3 tokens (12 steps). FLOPs: "
             "FlopCounterMode (matmul-like ops only, guidance backward included), one call per workload apart from "
             "the timing; achieved = FLOPs / p50.", "", "## fp32 matmul reference", "",
             "| shape | GFLOP/s |", "|---|---:|", *[f"| {r['shape']} | {r['gflops']:.1f} |" for r in res["matmul"]],
             "", "## Workloads", "", *workload_table(res["workloads"], ref, den), "",
             "## Guided / unguided wall time", "", *ratio_table(res["workloads"]), "", "## Targets", "",
             "| target | value | met |", "|---|---:|---|",
             *[f"| {t['target']} | {t['value']} | {'met' if t['met'] else 'missed'} |" for t in res["targets"]]]
    if res["skipped"]:
        lines += ["", "Skipped: " + "; ".join(res["skipped"])]
    if busy(m):
        lines += ["", f"**Warning: {busy(m)}.**"]
    if res["models"]:
        lines += ["", "## Accuracy against speed (64 agents x 20, DDPM)", "", *models_table(res["models"])]
    for name, table in res["profiles"].items():
        lines += ["", f"## Profile: {name}", "", "```", table, "```"]
    path.write_text("\n".join(lines) + "\n")


def compare(before_path: str, after_path: str, md: Path) -> None:
    before, after = (json.loads(Path(p).read_text()) for p in (before_path, after_path))
    def key(r):
        return r["agents"], r["guided"], r["sampler"]
    old = {key(r): r for r in before["workloads"]}
    lines = ["## Before/after", "", f"Before: `{before['meta']['source']}` ({before['meta']['commit']}, load "
             f"{before['meta']['load_start']}); after: `{after['meta']['source']}` ({after['meta']['commit']}, load "
             f"{after['meta']['load_start']}). Ratio = after / before (below 1: faster).", "",
             "| agents | guided | sampler | before p50 ms | after p50 ms | p50 ratio | before p99 ms | after p99 ms "
             "| p99 ratio | before agent-fc/s | after agent-fc/s |",
             "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in after["workloads"]:
        b = old.get(key(r))
        if b is None:
            lines.append(f"| {r['agents']} | {yes(r['guided'])} | {r['sampler']} | — | {f1(r['p50_ms'])} | — | — "
                         f"| {f1(r['p99_ms'])} | — | — | {r['agent_forecasts_per_s']:.0f} |")
            continue
        lines.append(f"| {r['agents']} | {yes(r['guided'])} | {r['sampler']} | {f1(b['p50_ms'])} | {f1(r['p50_ms'])} "
                     f"| {r['p50_ms'] / b['p50_ms']:.2f} | {f1(b['p99_ms'])} | {f1(r['p99_ms'])} "
                     f"| {r['p99_ms'] / b['p99_ms']:.2f} | {b['agent_forecasts_per_s']:.0f} "
                     f"| {r['agent_forecasts_per_s']:.0f} |")
    text = md.read_text() if md.exists() else ""
    text = text.split("## Before/after")[0].rstrip() + "\n\n" if text else ""
    md.write_text(text + "\n".join(lines) + "\n")
    print("\n".join(lines))


def summary(r: dict) -> str:
    return (f"{r['agents']:4d} agents {'guided  ' if r['guided'] else 'unguided'} {r['sampler']}: "
            f"p50 {r['p50_ms']:8.1f} ms  p99 {r['p99_ms']:8.1f}  {r['agent_forecasts_per_s']:7.0f} agent-fc/s  "
            f"{r['gflop_per_forecast']:.3f} GFLOP  {r['achieved_gflops']:.1f} GFLOP/s")


def benchmark(args, mod) -> dict:
    fc = mod.Forecaster.load(args.checkpoint)
    scale = fc.info["default_guidance_scale"]
    ddim = getattr(fc, "ddim_steps", None)  # the bundle's own sampler, before the rows switch it
    res = {"matmul": matmul_gflops(args.threads), "workloads": [], "skipped": [], "profiles": {},
           "default_sampler": f"ddim-{ddim}" if ddim else "ddpm"}
    for agents in args.agents:
        rounds = args.rounds if agents <= 8 else min(args.rounds, args.rounds_large)
        for sampler in ("ddpm", "ddim"):
            for guided in (True, False):
                if guided and not scale > 0:
                    res["skipped"].append(f"{agents} agents guided: the checkpoint has no guidance scale")
                    continue
                row = run_workload(fc, mod, agents, guided, sampler, rounds, scale)
                if row is None:
                    if guided:
                        res["skipped"].append(f"{agents} agents {sampler}: this Forecaster has no ddim_steps")
                    continue
                res["workloads"].append(row)
                print(summary(row), flush=True)
    if args.profile and scale > 0:
        res["profiles"] = {f"{a} agent(s) x {SAMPLES} guided": profile_table(fc, mod, a, scale, c)
                           for a, c in ((64, 2), (1, 10))}
    accuracy = load_accuracy(args.accuracy_json)
    res["models"] = extra_models(mod, args.models, min(args.rounds, args.rounds_large), accuracy)
    res["targets"] = targets(res["workloads"], max(r["gflops"] for r in res["matmul"]), res["default_sampler"])
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", help="checkpoint directory (default: the shipped one)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=20, help="timed calls for <= 8 agents")
    p.add_argument("--rounds-large", type=int, default=5, help="timed calls for > 8 agents (at most --rounds)")
    p.add_argument("--agents", type=int, nargs="+", default=[1, 8, 64, 256])
    p.add_argument("--profile", action="store_true", help="torch.profiler top-15 ops, 64 and 1 agent(s) guided")
    p.add_argument("--source", help="import model from this source tree (e.g. a git worktree of an older commit)")
    p.add_argument("--models", nargs="*", default=[], metavar="NAME=DIR", help="extra checkpoints, 64 agents")
    p.add_argument("--accuracy-json", help='rows {"model": NAME, "ade": .., "fde": ..} for --models')
    p.add_argument("--json", default=str(RESULTS / "speed.json"))
    p.add_argument("--md", help="markdown output (default: scripts/results/speed.md, none with --source)")
    p.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"), help="before/after table of two JSONs")
    args = p.parse_args()
    md = Path(args.md) if args.md else None if args.source else RESULTS / "speed.md"
    if args.compare:
        return compare(*args.compare, md or RESULTS / "speed.md")
    torch.set_num_threads(args.threads)
    mod = import_model(args.source)
    src = Path(mod.__file__).resolve().parents[1]
    busy_before = cpu_busy_share()
    load_start, t0 = os.getloadavg(), time.time()
    res = benchmark(args, mod)
    res["meta"] = {"command": "python scripts/benchmark_speed.py " + " ".join(sys.argv[1:]), "machine": MACHINE,
                   "platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
                   "threads": torch.get_num_threads(), "date": datetime.date.today().isoformat(),
                   "busy_before": round(busy_before, 3), "load_start": [round(x, 2) for x in load_start],
                   "load_end": [round(x, 2) for x in os.getloadavg()],
                   "seconds": round(time.time() - t0), "source": str(src), "commit": git_commit(src),
                   "checkpoint": args.checkpoint or str(mod.DEFAULT_CHECKPOINT)}
    Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    if md:
        write_md(res, md)
    if busy(res["meta"]):
        print("warning: " + busy(res["meta"]))
    for t in res["targets"]:
        print(f"target {t['target']}: {t['value']} ({'met' if t['met'] else 'missed'})")
    print(f"load {res['meta']['load_start']} -> {res['meta']['load_end']}; {res['meta']['seconds']} s; "
          f"json {args.json}" + (f", md {md}" if md else ""))


if __name__ == "__main__":
    main()
