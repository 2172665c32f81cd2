"""Latency against M (`draw`): one forecast of A walkers returning 20 samples, drawn i.i.d. or chosen from M.

The accuracy with ``draw`` is the accuracy benchmark's (``scripts/benchmark_accuracy.py``, rows with a draw);
this script measures what the M costs a caller, through the Forecaster call the service makes for one
request (the HTTP layer adds its parsing and transport on top).
The selection is the bundle's unless ``--selection`` names another. Calls of each (A, M) are warmed up
first, then interleaved over the draws round by round, so a slow spell on a shared machine hits every M.

    python scripts/benchmark_draw.py [--checkpoint model/weights/default] [--draws 20 50 100 200] \\
        [--agents 1 8 64] [--selection greedy-ade-feasible] [--repeats 30] [--threads 2]

Writes ``scripts/results/draw.json`` and ``draw.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import provenance
import torch

from model.config import SELECTIONS
from model.forecaster import SceneRequest, load_forecaster
from model.host import machine_summary

RESULTS = Path(__file__).resolve().parent / "results"
K = 20
WARMUP = 3  # calls of each (A, M) before timing: the bf16 path builds a kernel per new row count once


def walkers(agents: int) -> list[np.ndarray]:
    """Histories (8, 2) of ``agents`` walkers spread over a 10 m square, 1 m/s with a little noise."""
    rng = np.random.default_rng(0)
    return [np.cumsum(rng.normal(0.4, 0.05, (8, 2)), 0) + rng.uniform(-5, 5, 2) for _ in range(agents)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=str(Path(__file__).resolve().parent.parent / "model/weights/default"))
    p.add_argument("--draws", type=int, nargs="+", default=[20, 50, 100, 200])
    p.add_argument("--agents", type=int, nargs="+", default=[1, 8, 64])
    p.add_argument("--selection", choices=SELECTIONS[1:], default=None, help="default: the bundle's")
    p.add_argument("--repeats", type=int, default=30, help="timed calls of each (A, M)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out-dir", default=str(RESULTS))
    args = p.parse_args()
    if min(args.draws) < K:
        p.error(f"--draws must be >= {K}")
    torch.set_num_threads(args.threads)
    fc = load_forecaster(args.checkpoint, **({"selection": args.selection} if args.selection else {}))
    scale = fc.info.default_guidance_scale
    load = os.getloadavg()[0]  # other jobs on the cores: absolute times compare only at the same load
    started = time.time()
    times: dict[tuple[int, int], list[float]] = {(a, m): [] for a in args.agents for m in args.draws}
    for a in args.agents:
        hist = walkers(a)
        for m in args.draws:
            for r in range(WARMUP):
                fc.forecast([SceneRequest(hist, K, 3, scale, r, draw=m)])
        for r in range(args.repeats):
            for m in args.draws:
                t0 = time.perf_counter()
                fc.forecast([SceneRequest(hist, K, 3, scale, 1000 + r, draw=m)])
                times[(a, m)].append(1000 * (time.perf_counter() - t0))
    med = {f"A={a}|M={m}": float(np.median(t)) for (a, m), t in times.items()}
    meta = {"command": shlex.join(["python", *sys.argv]), "commit": provenance.commit(),
            "checkpoint_sha256": fc.info.checkpoint_sha256[:16], "selection": fc.info.selection,
            "machine": f"{machine_summary()}, {args.threads} torch threads, load average "
                       f"{load:.1f} at the start", "guidance_scale": scale,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "seconds": round(time.time() - started)}
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)  # a new --out-dir, not only scripts/results
    (out / "draw.json").write_text(json.dumps({**meta, "median_ms": med}, indent=1) + "\n")
    lines = ["# Latency against M (draw) (generated)", "", f"`{meta['command']}`  ",
             f"Commit {meta['commit']}, checkpoint {meta['checkpoint_sha256']}, selection {meta['selection']}, "
             f"guidance scale {scale}, {meta['machine']}, {meta['date']}, {meta['seconds']} s. In-process "
             f"Forecaster.forecast of one request, 20 samples returned, median of {args.repeats} calls per cell, "
             "the draws interleaved.", "",
             "| M (drawn) | " + " | ".join(f"{a} agent{'s' * (a > 1)} (ms)" for a in args.agents) + " | "
             + " | ".join(f"× M=20 at {a}" for a in args.agents) + " |",
             "|---" * (1 + 2 * len(args.agents)) + "|"]
    for m in args.draws:
        label = "20 (i.i.d.)" if m == K else f"{m} → 20 representatives"
        ms = [med[f"A={a}|M={m}"] for a in args.agents]
        ratios = [med[f"A={a}|M={m}"] / med[f"A={a}|M={args.draws[0]}"] for a in args.agents]
        lines.append(f"| {label} | " + " | ".join(f"{v:.1f}" for v in ms) + " | "
                     + " | ".join(f"{r:.1f}×" for r in ratios) + " |")
    (out / "draw.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
