"""Choose the sampler's start-noise scale (InferenceConfig.noise_scale) on the val split, never on test.

Each checkpoint forecasts its own **val** split (the ``*_val.txt`` parts of the recordings it trained on: it
never trained on them, they only chose its epoch) on the service path (``model.evaluate.forecast_instants``:
one request per instant with every visible pedestrian, a seed per request from the base seed), once per
scale of ``--scales``, best of 20. The chosen scale is the one with the lowest minADE@20 averaged over the
checkpoints and seeds; the test scenes are not read.

    python scripts/select_noise_scale.py --data-dir ../shared/data/eth_ucy --folds runs/folds_new \\
        [--scenes eth ...] [--scales 1.0 1.15 1.3 1.45 1.6] [--seeds 0 1] [--max-instants 100] [--ddim-steps 5]
    python scripts/select_noise_scale.py --data-dir ../shared/data/eth_ucy --checkpoint model/weights/default

``--folds``: one leave-one-scene-out checkpoint per scene (``DIR/<scene>``, its val split is the other scenes'
val parts). ``--checkpoint``: one bundle trained on every scene's train split (``--scene all``); its val
split is the union of the val parts. Writes ``OUT/noise_scale.json`` (cells cached there: a rerun resumes)
and ``OUT/noise_scale.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

from model.data.splits import SCENES
from model.evaluate import EvalSpec, forecast_instants, scene_instants
from model.loading import load_forecaster
from model.metrics import min_ade_fde
from model.reports import provenance

RESULTS = Path(__file__).resolve().parent / "results"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", required=True, help="ETH/UCY root (<scene>/<split>/*.txt)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--folds", help="folder with one leave-one-scene-out checkpoint per scene")
    src.add_argument("--checkpoint", help="one bundle trained on every scene (--scene all)")
    p.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES), help="folds to use (--folds)")
    p.add_argument("--scales", type=float, nargs="+", default=[1.0, 1.15, 1.3, 1.45, 1.6])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="base seeds")
    p.add_argument("--max-instants", type=int, default=100, help="evenly spaced val instants per checkpoint")
    p.add_argument("--num-samples", type=int, default=20)
    p.add_argument("--ddim-steps", type=int, default=5, help="DDIM steps (0: the bundle's own sampler)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--out-dir", default=str(RESULTS / "noise_scale"))
    args = p.parse_args(argv)
    if any(not s > 0 for s in args.scales):
        p.error("--scales must all be > 0")
    if 1.0 not in args.scales:
        p.error("--scales must include 1.0, the model's own prior, as the reference")
    return args


def checkpoints(args: argparse.Namespace) -> dict[str, tuple[Path, str]]:
    """Name -> (bundle, the scene argument of its val split)."""
    if args.checkpoint:
        return {"all": (Path(args.checkpoint), "all")}
    return {s: (Path(args.folds) / s, s) for s in args.scenes}


def val_cell(fc, scene: str, scale: float, seed: int, args: argparse.Namespace) -> dict:
    """minADE/minFDE@K of one checkpoint on its val instants at one noise scale and base seed."""
    fc.inference = dataclasses.replace(fc.inference, noise_scale=scale)
    spec = EvalSpec(num_samples=args.num_samples, seed=seed, max_instants=args.max_instants, split="val")
    insts = scene_instants(fc, args.data_dir, scene, spec)
    t0 = time.time()
    w, samples, _ = forecast_instants(fc, insts, spec)
    ade, fde = min_ade_fde(samples, w.future[:, :spec.future_steps])
    spread = float(np.linalg.norm(samples[:, :, -1] - samples[:, :, -1].mean(1, keepdims=True), axis=-1).mean())
    return {"ade": ade, "fde": fde, "endpoint_spread": spread, "windows": len(w), "instants": len(insts),
            "seconds": round(time.time() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cache_path = out / "noise_scale.json"
    cache = json.loads(cache_path.read_text()).get("cells", {}) if cache_path.is_file() else {}
    started = time.time()
    bundles = {}
    for name, (bundle, scene) in checkpoints(args).items():
        fc = load_forecaster(bundle)
        fc.ddim_steps = args.ddim_steps or fc.ddim_steps
        bundles[name] = fc.info.checkpoint_sha256[:16]
        for scale in args.scales:
            for seed in args.seeds:
                key = f"{name}|{bundles[name]}|scale={scale:g}|seed={seed}|instants={args.max_instants}"
                if key not in cache:
                    cache[key] = val_cell(fc, scene, scale, seed, args)
                    cache_path.write_text(json.dumps({"cells": cache}, indent=1, sort_keys=True) + "\n")
                c = cache[key]
                print(f"{name} scale {scale:g} seed {seed}: {c['ade']:.3f}/{c['fde']:.3f}", flush=True)
    table = {}
    for scale in args.scales:
        per = {}
        for name in bundles:
            cells = [cache[f"{name}|{bundles[name]}|scale={scale:g}|seed={s}|instants={args.max_instants}"]
                     for s in args.seeds]
            per[name] = {k: float(np.mean([c[k] for c in cells])) for k in ("ade", "fde", "endpoint_spread")}
        table[scale] = {"per": per, "ade": float(np.mean([v["ade"] for v in per.values()])),
                        "fde": float(np.mean([v["fde"] for v in per.values()]))}
    chosen = min(args.scales, key=lambda s: (round(table[s]["ade"], 4), abs(s - 1.0)))
    meta = {"command": shlex.join(["python", *sys.argv]), "commit": provenance.commit(), "bundles": bundles,
            "machine": f"{platform.machine()}, {args.threads} torch threads",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "seconds": round(time.time() - started),
            "chosen": chosen, "table": {f"{s:g}": v for s, v in table.items()}}
    cache_path.write_text(json.dumps({**meta, "cells": cache}, indent=1, sort_keys=True) + "\n")
    names = list(bundles)
    lines = ["# The sampler's start-noise scale, chosen on the val split (generated)", "",
             f"Command: `{meta['command']}`  ",
             f"Commit {meta['commit']}, {meta['machine']}, {meta['date']}, {meta['seconds']} s for this invocation. "
             f"Bundles (first 16 hex digits of checkpoint_sha256): {bundles}.", "",
             f"Each checkpoint on its **val** split (never the test scene), the service path, at most "
             f"{args.max_instants} evenly spaced instants, 8→12, best of {args.num_samples}, DDIM-{args.ddim_steps}, "
             f"the bundle's default guidance; mean over base seeds {args.seeds}. Endpoint spread: mean distance of "
             "a sample's endpoint from the mean endpoint of its agent's samples.", "",
             "| noise scale | " + " | ".join(names) + " | average minADE/minFDE | endpoint spread |",
             "|---|" + "---|" * (len(names) + 2)]
    for s in args.scales:
        t = table[s]
        cells = " | ".join(f"{t['per'][n]['ade']:.3f}/{t['per'][n]['fde']:.3f}" for n in names)
        spread = np.mean([t["per"][n]["endpoint_spread"] for n in names])
        mark = " **(chosen)**" if s == chosen else ""
        lines.append(f"| {s:g}{mark} | {cells} | {t['ade']:.3f}/{t['fde']:.3f} | {spread:.2f} |")
    lines += ["", f"Chosen: **{chosen:g}**, the lowest average val minADE@{args.num_samples} (ties: nearest 1)."]
    (out / "noise_scale.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
