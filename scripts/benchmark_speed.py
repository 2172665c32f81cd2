"""In-process latency, throughput and FLOP efficiency of ``model.forecaster.Forecaster``, per network variant.

Variants (``--variants``), all timed in the same process, round-robin within each workload so that
they see the same machine load (the ratios between them are the result on a shared machine):
``module`` (sampling through the nn.Modules in fp32: the network before issue 14), ``fp32`` (the
hand-written inference forward, model.diffusion.inference), ``bf16`` (its weights cast once to
bfloat16, AMX matmuls) and ``bf16+compile`` / ``fp32+compile`` (torch.compile, inductor CPU, compiled
before timing). Further modifiers, for before/after timings: ``+autograd`` (guidance's gradient by
autograd instead of by hand; without it every variant, ``module`` too, guides by hand) and ``+unpacked``
(bf16 weights not packed for oneDNN): ``bf16+autograd+unpacked`` is the bf16 path before both. ``+cguide``
runs the BRS lookup of guidance's by-hand gradient through torch.compile (the bundle setting
``compile_guidance``), compiled before timing. Workloads: 1, 8, 64 and 256 agents x 20
samples, 3 tokens, guided (the checkpoint's ``default_guidance_scale``) and unguided, with the bundle's
sampler (``--samplers`` for others).
Histories are synthetic walkers (8 points, seeded). After a warm-up, ``--rounds`` timed calls
(``--rounds-large`` above 8 agents) give p50/p99 latency and agent-forecasts/s (agents / p50).
FLOPs per forecast are counted once per workload (``FlopCounterMode``, matmul-like ops, guidance
backward included, on the eager fp32 variant: the same products at every precision); achieved = FLOPs
/ p50, against the bf16 and fp32 matmul peaks measured in the same run. ``--profile`` adds
torch.profiler's top ops for 1 and 64 agents guided (the first and last variants).

    python scripts/benchmark_speed.py [--variants module fp32 bf16 bf16+compile] [--agents 1 8 64 256] \
        [--threads 2] [--rounds 20] [--rounds-large 5] [--profile] [--checkpoint DIR] \
        [--json scripts/results/speed.json] [--md scripts/results/speed.md]

Writes the JSON, speed.md and speed_roofline.png (scripts/speed_report.py renders them; ``--report
JSON`` re-renders a saved run). ``--models NAME=DIR ...`` times 64 x 20 for more checkpoints (fp32
module path, with ``--accuracy-json`` rows ``{"model", "ade", "fde"}`` beside them). About 5 minutes
with the defaults on the idle 2-core machine, compilation included.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from speed_report import render
from torch.utils.flop_counter import FlopCounterMode

from model.diffusion.inference import InferencePolicy, native_bf16
from model.forecaster import DEFAULT_CHECKPOINT, Forecaster, SceneRequest

RESULTS = Path(__file__).resolve().parent / "results"
SAMPLES, TOKENS = 20, 3
MATMUL_SHAPES = {"square 2048": (2048, 2048, 2048), "denoiser FFN (5120,128)@(128,512)": (5120, 128, 512),
                 "denoiser FFN (5120,512)@(512,128)": (5120, 512, 128)}



def machine() -> str:
    """The machine the numbers come from, detected: CPU model (lscpu), usable cores, memory, torch version."""
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired):
        lscpu = ""
    info = dict(line.split(":", 1) for line in lscpu.splitlines() if ":" in line)
    cpu = info.get("Model name", "").strip() or platform.processor() or platform.machine()
    flags = info.get("Flags", "").split()
    amx = " with AMX" if "amx_tile" in flags else ""
    if not native_bf16():  # bf16 variants then time torch's reference path, and bundles serve fp32
        amx += f" (torch CPU capability {torch.backends.cpu.get_cpu_capability()}, no bf16 matrix kernels)"
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}{amx}, {len(os.sched_getaffinity(0))} cores, {memory:.0f} GiB, torch {torch.__version__}"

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


def build_variants(fc: Forecaster, names: list[str]) -> tuple[dict, dict]:
    """The sampling network of each variant, and its build (compile) seconds."""
    nets, build_s = {}, {}
    for name in names:
        t0 = time.perf_counter()
        base, *extra = name.split("+")
        if base == "module":
            nets[name] = fc.policy  # the nn.Modules themselves: the forward before issue 14
        else:
            nets[name] = InferencePolicy(fc.policy, base, compile="compile" in extra, pack="unpacked" not in extra)
            nets[name].warm_up(fc.policy.cfg.max_tokens)
        if "cguide" in extra:  # compile guidance's lookup gradient now (one graph), not while timing
            fc.reach.compiled_gradient()
        build_s[name] = time.perf_counter() - t0
        print(f"variant {name}: ready in {build_s[name]:.1f} s", flush=True)
    return nets, build_s


def matmul_peaks(reps: int = 5) -> list[dict]:
    """bf16 and fp32 matmul GFLOP/s (best of ``reps`` after a warm-up) for the reference shapes."""
    rows = []
    for dtype in (torch.bfloat16, torch.float32):
        for name, (m, k, n) in MATMUL_SHAPES.items():
            slow = dtype == torch.bfloat16 and not native_bf16()  # torch's reference path: ~1 GFLOP/s
            if slow and m * k * n > 1e9:
                continue  # minutes for 2048^3; the denoiser's shapes tell the same
            a, b = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)
            work = 4e9 if dtype == torch.bfloat16 else 1e9  # FLOPs per timed rep: ~2 ms at either peak
            inner = 1 if slow else max(1, int(work / (2 * m * k * n)))
            ts = []
            for r in range(reps + 1):
                t0 = time.perf_counter()
                for _ in range(inner):
                    torch.mm(a, b)
                if r:
                    ts.append((time.perf_counter() - t0) / inner)
                if slow and r >= 1:
                    break  # one timed rep of the slow path
            rows.append({"dtype": str(dtype).removeprefix("torch."), "shape": name, "m": m, "k": k, "n": n,
                         "gflops": 2 * m * k * n / min(ts) / 1e9})
    return rows


def count_flops(fc: Forecaster, req: SceneRequest) -> int:
    # The fused inference path of nn.TransformerEncoderLayer (eager fp32) is invisible to FlopCounterMode;
    # count on the unfused path, which computes the same products.
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with FlopCounterMode(display=False) as counter:
            fc.forecast([req])
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return int(counter.get_total_flops())


def use_variant(fc: Forecaster, name: str, net) -> None:
    """Sample with this variant's network, and with autograd's guidance gradient where its name says so."""
    fc.net = net
    fc.closed_form_guidance = "autograd" not in name.split("+")
    fc.compile_guidance = "cguide" in name.split("+")


def time_workload(fc: Forecaster, nets: dict, agents: int, scale: float,
                  rounds: int) -> dict[str, tuple[list[float], list[float]]]:
    """Wall and process-CPU milliseconds of ``rounds`` calls per variant, the variants taking turns (seed = round).

    With one thread the CPU time is the work itself, whatever else the machine runs (wall time on a shared
    machine includes the time the process waited for a core).
    """
    hist = walkers(agents, fc.info.dt)
    times: dict[str, tuple[list[float], list[float]]] = {v: ([], []) for v in nets}
    warmup = 2 if agents <= 8 else 1
    for r in range(warmup + rounds):
        for name, net in nets.items():
            use_variant(fc, name, net)
            t0, c0 = time.perf_counter(), time.process_time()
            fc.forecast([SceneRequest(hist, SAMPLES, TOKENS, scale, r)])
            if r >= warmup:
                times[name][0].append((time.perf_counter() - t0) * 1000)
                times[name][1].append((time.process_time() - c0) * 1000)
    return times


def run_workloads(fc: Forecaster, nets: dict, args, scale: float) -> list[dict]:
    rows = []
    fp32 = InferencePolicy(fc.policy, "fp32")
    for sampler in args.samplers:
        fc.ddim_steps = None if sampler == "ddpm" else int(sampler.removeprefix("ddim"))
        for agents in args.agents:
            rounds = args.rounds if agents <= 8 else min(args.rounds, args.rounds_large)
            for guided in (True, False):
                s = scale if guided else 0.0
                use_variant(fc, "fp32", fp32)
                flops = count_flops(fc, SceneRequest(walkers(agents, fc.info.dt), SAMPLES, TOKENS, s, 0))
                for name, (ts, cpu) in time_workload(fc, nets, agents, s, rounds).items():
                    p50 = float(np.percentile(ts, 50))
                    rows.append({"variant": name, "agents": agents, "guided": guided, "scale": s, "sampler": sampler,
                                 "rounds": rounds, "p50_ms": p50, "p99_ms": float(np.percentile(ts, 99)),
                                 "min_ms": min(ts), "cpu_p50_ms": float(np.percentile(cpu, 50)),
                                 "agent_forecasts_per_s": agents / (p50 / 1000), "gflop_per_forecast": flops / 1e9,
                                 "achieved_gflops": flops / 1e9 / (p50 / 1000), "times_ms": ts, "cpu_ms": cpu})
                    print(f"{name:14s} {sampler:6s} {agents:4d} agents {'guided  ' if guided else 'unguided'} "
                          f"p50 {p50:8.1f} ms (cpu {rows[-1]['cpu_p50_ms']:8.1f})  "
                          f"{agents / (p50 / 1000):7.0f} agent-fc/s", flush=True)
    return rows


def profile_table(fc: Forecaster, name: str, net, agents: int, scale: float, calls: int) -> str:
    use_variant(fc, name, net)
    req = SceneRequest(walkers(agents, fc.info.dt), SAMPLES, TOKENS, scale, 0)
    fc.forecast([req])
    t0 = time.perf_counter()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fc.forecast([req])
    wall = (time.perf_counter() - t0) * 1000 / calls
    ops = prof.key_averages()
    self_ms = sum(e.self_cpu_time_total for e in ops) / 1000 / calls
    title = (f"wall {wall:.1f} ms per call (profiled, {calls} calls); torch ops' self CPU {self_ms:.1f} ms per call; "
             f"the rest ({wall - self_ms:.1f} ms) is Python and numpy outside torch ops, and profiler overhead")
    return title + "\n" + ops.table(sort_by="self_cpu_time_total", row_limit=15)


def extra_models(specs: list[str], rounds: int, accuracy: dict) -> list[dict]:
    out = []
    for spec in specs:
        name, _, path = spec.partition("=")
        fc = Forecaster.load(path)
        pc = fc.policy.cfg
        row = {"model": name, "path": path, **accuracy.get(name, {}), "denoiser": pc.denoiser, "d_model": pc.d_model,
               "policy_params": sum(p.numel() for p in fc.policy.parameters())}
        for guided in (False, True):
            scale = fc.info.default_guidance_scale if guided else 0.0
            if guided and not scale > 0:
                continue
            ts = time_workload(fc, {"module": fc.policy}, 64, scale, rounds)["module"][0]
            p50 = float(np.percentile(ts, 50))
            row["guided" if guided else "unguided"] = {"p50_ms": p50, "agent_forecasts_per_s": 64 / (p50 / 1000)}
        out.append(row)
    return out


def cpu_busy_share(seconds: float = 3.0) -> float:
    """Share of all cores' time spent busy over the next ``seconds`` (from /proc/stat), before we start."""
    def read() -> tuple[int, int]:
        fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        return sum(fields), fields[3] + fields[4]  # total, idle + iowait

    try:
        total0, idle0 = read()
        time.sleep(seconds)
        total1, idle1 = read()
    except (OSError, ValueError, IndexError):
        return float("nan")
    return 1.0 - (idle1 - idle0) / max(total1 - total0, 1)


def benchmark(args) -> dict:
    fc = Forecaster.load(args.checkpoint)
    scale = fc.info.default_guidance_scale
    default_sampler = f"ddim{fc.ddim_steps}" if fc.ddim_steps else "ddpm"
    args.samplers = args.samplers or [default_sampler]
    nets, build_s = build_variants(fc, args.variants)
    res = {"matmul": matmul_peaks(), "default_sampler": default_sampler, "build_s": build_s,
           "checkpoint_sha256": fc.info.checkpoint_sha256, "variants": args.variants}
    res["workloads"] = run_workloads(fc, nets, args, scale)
    fc.ddim_steps = None if default_sampler == "ddpm" else int(default_sampler.removeprefix("ddim"))
    res["profiles"] = {}
    if args.profile and scale > 0:
        for name in dict.fromkeys([args.variants[0], args.variants[-1]]):
            for agents, calls in ((1, 10), (64, 2)):
                key = f"{name}: {agents} agent(s) x {SAMPLES} guided, {default_sampler}"
                res["profiles"][key] = profile_table(fc, name, nets[name], agents, scale, calls)
    accuracy = {}
    if args.accuracy_json:
        rows = json.loads(Path(args.accuracy_json).read_text())
        rows = rows.get("rows", rows) if isinstance(rows, dict) else rows
        accuracy = {r["model"]: {"ade": r.get("ade"), "fde": r.get("fde")} for r in rows}
    res["models"] = extra_models(args.models, min(args.rounds, args.rounds_large), accuracy)
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", help="checkpoint directory (default: the shipped one)")
    p.add_argument("--variants", nargs="+", default=["module", "fp32", "bf16", "bf16+compile"])
    p.add_argument("--samplers", nargs="*", help="ddpm and/or ddimN (default: the bundle's own)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=20, help="timed calls per variant for <= 8 agents")
    p.add_argument("--rounds-large", type=int, default=5, help="timed calls per variant above 8 agents")
    p.add_argument("--agents", type=int, nargs="+", default=[1, 8, 64, 256])
    p.add_argument("--profile", action="store_true", help="torch.profiler top ops, 1 and 64 agents guided")
    p.add_argument("--models", nargs="*", default=[], metavar="NAME=DIR", help="extra checkpoints, 64 agents")
    p.add_argument("--accuracy-json", help='rows {"model": NAME, "ade": .., "fde": ..} for --models')
    p.add_argument("--json", default=str(RESULTS / "speed.json"))
    p.add_argument("--md", default=str(RESULTS / "speed.md"))
    p.add_argument("--report", metavar="JSON", help="only re-render speed.md and the figure from a saved JSON")
    args = p.parse_args()
    if args.report:
        return render(json.loads(Path(args.report).read_text()), Path(args.md))
    torch.set_num_threads(args.threads)
    busy_before = cpu_busy_share()
    load_start, t0 = os.getloadavg(), time.time()
    res = benchmark(args)
    src = Path(__file__).resolve().parents[1]
    res["meta"] = {"command": "python scripts/benchmark_speed.py " + " ".join(sys.argv[1:]), "machine": machine(),
                   "platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
                   "threads": torch.get_num_threads(), "date": datetime.datetime.now(datetime.UTC).isoformat(
                       timespec="minutes"), "busy_before": round(busy_before, 3),
                   "load_start": [round(x, 2) for x in load_start], "load_end": [round(x, 2) for x in os.getloadavg()],
                   "seconds": round(time.time() - t0), "commit": git_commit(src),
                   "checkpoint": args.checkpoint or str(DEFAULT_CHECKPOINT)}
    Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    render(res, Path(args.md))
    print(f"load {res['meta']['load_start']} -> {res['meta']['load_end']}; {res['meta']['seconds']} s; "
          f"json {args.json}, md {args.md}")


if __name__ == "__main__":
    main()
