"""Reachability guidance sweep on ETH/UCY: minADE/minFDE@20, multimodality and sample feasibility per
guidance scale, and the guided/unguided wall-time ratio at 64 agents x 20 samples.

    python scripts/benchmark_guidance.py --folds runs/folds --data-dir ../shared/data/eth_ucy \
        --scales 0 1 3 10 30 --max-windows 500
``--checkpoint DIR`` evaluates one checkpoint on every scene instead of one fold per scene.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from model.data.splits import SCENES
from model.evaluate import EvalSpec, average, evaluate_scene
from model.forecaster import Forecaster, SceneRequest

RESULTS = Path(__file__).resolve().parent / "results"


def load(args, scene: str) -> Forecaster:
    return Forecaster.load(args.checkpoint if args.checkpoint else Path(args.folds) / scene)


def sweep(args) -> list[dict]:
    rows = []
    for steps in args.future_steps:
        for scale in args.scales:
            per = []
            for scene in args.scenes:
                spec = EvalSpec(future_steps=steps, seed=args.seed, guidance_scale=scale, max_windows=args.max_windows)
                per.append(evaluate_scene(load(args, scene), args.data_dir, scene, spec))
            avg = average(per)
            for r in per + [avg]:
                r.update(scale=scale, future_steps=steps)
            rows += per + [avg]
            print(json.dumps(avg), flush=True)
    return rows


def timing(fc: Forecaster, scale: float, rounds: int = 3) -> float:
    rng = np.random.default_rng(0)
    hist = [p + rng.uniform(0.3, 0.6, 2) * np.arange(8)[:, None] for p in rng.uniform(-5, 5, (64, 2))]
    req = SceneRequest(hist, 20, 3, scale, 1)
    fc.forecast([req])  # warm-up
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fc.forecast([req])
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--folds")
    p.add_argument("--checkpoint")
    p.add_argument("--data-dir", required=True)
    p.add_argument("--scales", type=float, nargs="+", default=[0.0, 1.0, 3.0, 10.0, 30.0])
    p.add_argument("--future-steps", type=int, nargs="+", default=[12, 24])
    p.add_argument("--scenes", nargs="+", default=list(SCENES))
    p.add_argument("--max-windows", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(RESULTS / "guidance.json"))
    args = p.parse_args()
    if not (args.folds or args.checkpoint):
        p.error("give --folds or --checkpoint")
    torch.set_num_threads(2)
    t0 = time.time()
    rows = sweep(args)
    fc = load(args, args.scenes[0])
    scale = max(args.scales)
    ratio = {"guided_s": timing(fc, scale), "unguided_s": timing(fc, 0.0), "scale": scale}
    ratio["ratio"] = ratio["guided_s"] / ratio["unguided_s"]
    meta = {"args": vars(args), "machine": f"{platform.machine()} CPU sandbox, 2 cores",
            "date": datetime.date.today().isoformat(), "seconds": round(time.time() - t0), "timing_64x20": ratio}
    Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(json.dumps(meta["timing_64x20"]))


if __name__ == "__main__":
    main()
