"""Choose a sampler setting on the val split, never on test: the start-noise scale or the guidance scale.

``--setting noise_scale`` (default): ``InferenceConfig.noise_scale``, the std of the reverse loop's start
noise. ``--setting set_noise_scale``: the std of the set generator's noise z (``generator: "set"`` bundles).
``--setting set_mirror``: whether the set generator is made mirror-symmetric (values 0 and 1).
``--setting guidance_scale``: the reachability guidance scale s of the request (the bundle's
``default_guidance_scale``), at the bundle's noise scale or ``--noise-scale``. ``--setting draw``: the number
M of samples drawn per agent, of which the 20 representatives are returned (the request's ``draw``, with the
bundle's selection).

Each checkpoint forecasts its own **val** split (the ``*_val.txt`` parts of the recordings it trained on: it
never trained on them, they only chose its epoch) on the service path (``model.evaluate.forecast_instants``:
one request per instant with every visible pedestrian, a seed per request from the base seed), once per
value of ``--values``, best of 20. The chosen value is the one with the lowest minADE@20 averaged over the
checkpoints and seeds (ties: the value nearest 1, the scales' reference); the test scenes are not read. More
samples to choose from cost time, so the chosen ``draw`` is instead the smallest M whose minADE + minFDE is
within ``DRAW_TOLERANCE`` (1%) of the lowest over the values (the two minima scored together).
Sample feasibility (share of the samples' transitions inside the reachable sets) is reported beside it.

    python scripts/select_sampler_setting.py --data-dir ../shared/data/eth_ucy --folds runs/folds_new \
        [--scenes eth ...] [--values 1.0 1.15 1.3 1.45 1.6] [--seeds 0 1] [--max-instants 100] [--ddim-steps 5]
    python scripts/select_sampler_setting.py --data-dir ../shared/data/eth_ucy --checkpoint model/weights/default
    python scripts/select_sampler_setting.py --data-dir ../shared/data/eth_ucy --folds runs/folds_new \
        --setting guidance_scale --noise-scale 1.45 --values 0 1 2 3
    python scripts/select_sampler_setting.py --data-dir ../shared/data/eth_ucy --folds runs/folds_new_set_ss \
        --setting draw --values 20 200 500 1000

``--folds``: one leave-one-scene-out checkpoint per scene (``DIR/<scene>``, its val split is the other scenes'
val parts). ``--checkpoint``: one bundle trained on every scene's train split (``--scene all``); its val
split is the union of the val parts. Writes ``OUT/<setting>.json`` (cells cached there: a rerun resumes) and
``OUT/<setting>.md``. (This script was ``select_noise_scale.py`` before it chose the guidance scale too; its
``--scales`` is ``--values``.)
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
from model.representatives import SELECTIONS

RESULTS = Path(__file__).resolve().parent / "results"
SETTINGS = {"noise_scale": "start-noise scale", "guidance_scale": "guidance scale",
            "set_noise_scale": "set generator's noise scale", "draw": "draw (samples drawn per agent)",
            "set_mirror": "set generator made mirror-symmetric (1: on)"}
DEFAULT_VALUES = {"noise_scale": [1.0, 1.15, 1.3, 1.45, 1.6], "guidance_scale": [0.0, 0.5, 1.0, 2.0, 3.0],
                  "set_noise_scale": [0.8, 0.9, 1.0, 1.1, 1.2], "draw": [20, 200, 500, 1000],
                  "set_mirror": [0.0, 1.0]}
DRAW_TOLERANCE = 0.01  # --setting draw: the smallest M within this share of the lowest minADE + minFDE
COLUMNS = ("ade", "fde", "endpoint_spread", "sample_feasibility", "seconds")  # averaged per value


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", required=True, help="ETH/UCY root (<scene>/<split>/*.txt)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--folds", help="folder with one leave-one-scene-out checkpoint per scene")
    src.add_argument("--checkpoint", help="one bundle trained on every scene (--scene all)")
    p.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES), help="folds to use (--folds)")
    p.add_argument("--setting", choices=list(SETTINGS), default="noise_scale", help="the sampler setting chosen")
    p.add_argument("--values", "--scales", type=float, nargs="+", default=None,
                   help=f"values tried (default: {DEFAULT_VALUES})")
    p.add_argument("--noise-scale", type=float, default=None,
                   help="with --setting guidance_scale: the start-noise scale of every cell (default: the bundle's)")
    p.add_argument("--draw", type=int, default=0,
                   help="other settings: every cell returns 20 representatives of this many samples (0: i.i.d.)")
    p.add_argument("--selection", default=None, choices=SELECTIONS,
                   help="with --setting draw or --draw: how the representatives are chosen (default: the bundle's)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="base seeds")
    p.add_argument("--max-instants", type=int, default=100, help="evenly spaced val instants per checkpoint")
    p.add_argument("--num-samples", type=int, default=20)
    p.add_argument("--ddim-steps", type=int, default=5, help="DDIM steps (0: the bundle's own sampler)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--out-dir", default=None, help="where <setting>.json/.md go (default: scripts/results/<setting>)")
    args = p.parse_args(argv)
    if args.out_dir is None:  # each setting's own folder: a guidance run must not land among the noise scale's files
        args.out_dir = str(RESULTS / args.setting)
    if args.values is None:
        args.values = DEFAULT_VALUES[args.setting]
    if args.setting == "noise_scale" and any(not v > 0 for v in args.values):
        p.error("--values must all be > 0 for the noise scale")
    if any(not v >= 0 for v in args.values):
        p.error("--values must all be >= 0")
    if args.draw and (args.setting == "draw" or args.draw < args.num_samples):
        p.error(f"--draw is >= --num-samples ({args.num_samples}), and not with --setting draw")
    if args.selection is not None and args.setting != "draw" and not args.draw:
        p.error("--selection is only for --setting draw or with --draw")
    if args.setting == "draw":
        if any(v != int(v) or v < args.num_samples for v in args.values):
            p.error(f"--values must be whole numbers of samples >= --num-samples ({args.num_samples}) for draw")
    elif args.setting == "set_mirror" and sorted(set(args.values)) != [0.0, 1.0]:
        p.error("--values are 0 (off) and 1 (on) for set_mirror")
    elif 1.0 not in args.values:
        p.error("--values must include 1.0, the reference (the model's own prior; the default guidance scale)")
    if args.noise_scale is not None and (args.setting != "guidance_scale" or not args.noise_scale > 0):
        p.error("--noise-scale is a value > 0, and only with --setting guidance_scale")
    return args


def checkpoints(args: argparse.Namespace) -> dict[str, tuple[Path, str]]:
    """Name -> (bundle, the scene argument of its val split)."""
    if args.checkpoint:
        return {"all": (Path(args.checkpoint), "all")}
    return {s: (Path(args.folds) / s, s) for s in args.scenes}


def cell_key(name: str, bundle: str, value: float, seed: int, args: argparse.Namespace) -> str:
    """A cell's cache key; the noise scale's keeps the form it had before the guidance scale was added."""
    if args.setting == "noise_scale":
        return f"{name}|{bundle}|scale={value:g}|seed={seed}|instants={args.max_instants}"
    if args.setting == "draw":
        return (f"{name}|{bundle}|draw={value:g}|selection={args.selection or 'bundle'}|seed={seed}|"
                f"instants={args.max_instants}")
    ns = "bundle" if args.noise_scale is None else f"{args.noise_scale:g}"
    pool = f"|draw={args.draw}|selection={args.selection or 'bundle'}" if args.draw else ""
    if args.setting == "set_mirror":
        return f"{name}|{bundle}|set_mirror={value:g}{pool}|seed={seed}|instants={args.max_instants}"
    return f"{name}|{bundle}|guidance={value:g}|noise={ns}{pool}|seed={seed}|instants={args.max_instants}"


def val_cell(fc, scene: str, value: float, seed: int, args: argparse.Namespace) -> dict:
    """minADE/minFDE@K and sample feasibility of one checkpoint on its val instants at one value and base seed."""
    guidance, draw = None, args.draw
    if args.selection is not None:
        fc.inference = dataclasses.replace(fc.inference, selection=args.selection)
    if args.setting in ("noise_scale", "set_noise_scale"):
        fc.inference = dataclasses.replace(fc.inference, **{args.setting: value})
    elif args.setting == "set_mirror":
        fc.inference = dataclasses.replace(fc.inference, set_mirror=bool(value))
    elif args.setting == "draw":
        draw = int(value)
    else:
        guidance = value
        if args.noise_scale is not None:
            fc.inference = dataclasses.replace(fc.inference, noise_scale=args.noise_scale)
    spec = EvalSpec(num_samples=args.num_samples, seed=seed, max_instants=args.max_instants, split="val",
                    guidance_scale=guidance, draw=draw)
    insts = scene_instants(fc, args.data_dir, scene, spec)
    t0 = time.time()
    w, samples, feas = forecast_instants(fc, insts, spec)
    ade, fde = min_ade_fde(samples, w.future[:, :spec.future_steps])
    spread = float(np.linalg.norm(samples[:, :, -1] - samples[:, :, -1].mean(1, keepdims=True), axis=-1).mean())
    return {"ade": ade, "fde": fde, "endpoint_spread": spread, "windows": len(w), "instants": len(insts),
            "sample_feasibility": None if feas is None else float(feas.mean()), "seconds": round(time.time() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cache_path = out / f"{args.setting}.json"
    cache = json.loads(cache_path.read_text()).get("cells", {}) if cache_path.is_file() else {}
    started = time.time()
    bundles = {}
    for name, (bundle, scene) in checkpoints(args).items():
        fc = load_forecaster(bundle)
        fc.ddim_steps = args.ddim_steps or fc.ddim_steps
        bundles[name] = fc.info.checkpoint_sha256[:16]
        for value in args.values:
            for seed in args.seeds:
                key = cell_key(name, bundles[name], value, seed, args)
                if key not in cache:
                    cache[key] = val_cell(fc, scene, value, seed, args)
                    cache_path.write_text(json.dumps({"cells": cache}, indent=1, sort_keys=True) + "\n")
                c = cache[key]
                print(f"{name} {args.setting} {value:g} seed {seed}: {c['ade']:.3f}/{c['fde']:.3f}", flush=True)
    table = {}
    for value in args.values:
        per = {}
        for name in bundles:
            cells = [cache[cell_key(name, bundles[name], value, s, args)] for s in args.seeds]
            per[name] = {k: _mean([c.get(k) for c in cells]) for k in COLUMNS}
        table[value] = {"per": per, **{k: _mean([v[k] for v in per.values()]) for k in COLUMNS}}
    chosen = choose(table, args.setting)
    meta = {"command": shlex.join(["python", *sys.argv]), "commit": provenance.commit(), "bundles": bundles,
            "machine": f"{platform.machine()}, {args.threads} torch threads", "setting": args.setting,
            "noise_scale": args.noise_scale,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "seconds": round(time.time() - started),
            "chosen": chosen, "table": {f"{v:g}": t for v, t in table.items()}}
    cache_path.write_text(json.dumps({**meta, "cells": cache}, indent=1, sort_keys=True) + "\n")
    (out / f"{args.setting}.md").write_text(report(meta, table, list(bundles), args) + "\n")
    print(report(meta, table, list(bundles), args))
    return 0


def choose(table: dict, setting: str) -> float:
    """The chosen value of ``table`` (value -> its averages): the lowest minADE (ties: nearest 1), or for
    ``draw`` the smallest M whose minADE + minFDE is within ``DRAW_TOLERANCE`` of the lowest."""
    if setting == "draw":
        best = min(t["ade"] + t["fde"] for t in table.values())
        return min(v for v, t in table.items() if t["ade"] + t["fde"] <= best * (1 + DRAW_TOLERANCE))
    return min(table, key=lambda v: (round(table[v]["ade"], 4), abs(v - 1.0)))


def _mean(values: list) -> float | None:
    """The mean, or None where a value is missing (a cell without reachable sets, or from before a column)."""
    return None if any(v is None for v in values) else float(np.mean(values))


def report(meta: dict, table: dict, names: list[str], args: argparse.Namespace) -> str:
    """The markdown table of every value, per checkpoint and on average, with the chosen one marked."""
    what = SETTINGS[args.setting]
    sampler = f"DDIM-{args.ddim_steps}" if args.ddim_steps else "the bundle's sampler"
    chosen_by = f"representatives chosen by {args.selection or 'the bundle selection'}"
    if args.setting in ("noise_scale", "set_noise_scale", "draw", "set_mirror"):
        held = "the bundle's default guidance"
    else:
        held = ("the bundle's start-noise scale" if args.noise_scale is None
                else f"start-noise scale {args.noise_scale:g}")
    if args.setting == "draw":
        held += f", {chosen_by}"
    elif args.draw:
        held += f", {args.num_samples} of {args.draw} samples, {chosen_by}"
    lines = [f"# The sampler's {what}, chosen on the val split (generated)", "",
             f"Command: `{meta['command']}`  ",
             f"Commit {meta['commit']}, {meta['machine']}, {meta['date']}, {meta['seconds']} s for this invocation. "
             f"Bundles (first 16 hex digits of checkpoint_sha256): {meta['bundles']}.", "",
             f"Each checkpoint on its **val** split (never the test scene), the service path, at most "
             f"{args.max_instants} evenly spaced instants, 8→12, best of {args.num_samples}, {sampler}, {held}; "
             f"mean over base seeds {args.seeds}. Endpoint spread: mean distance of a sample's endpoint from the mean "
             "endpoint of its agent's samples. Sample feasibility: share of the samples' transitions inside the "
             "reachable sets.", "",
             f"| {what} | " + " | ".join(names) + " | average minADE/minFDE | endpoint spread | sample feasibility "
             "| s per checkpoint and seed |", "|---|" + "---|" * (len(names) + 4)]
    for v, t in table.items():
        cells = " | ".join(f"{t['per'][n]['ade']:.3f}/{t['per'][n]['fde']:.3f}" for n in names)
        feas = "n/a" if t["sample_feasibility"] is None else f"{t['sample_feasibility']:.3f}"
        mark = " **(chosen)**" if v == meta["chosen"] else ""
        secs = "n/a" if t["seconds"] is None else f"{t['seconds']:.0f}"
        lines.append(f"| {v:g}{mark} | {cells} | {t['ade']:.3f}/{t['fde']:.3f} | {t['endpoint_spread']:.2f} | {feas} "
                     f"| {secs} |")
    rule = (f"the smallest M whose average val minADE + minFDE is within {DRAW_TOLERANCE:.0%} of the lowest"
            if args.setting == "draw" else f"the lowest average val minADE@{args.num_samples} (ties: nearest 1)")
    lines += ["", f"Chosen: **{meta['chosen']:g}**, {rule}. Seconds are shared-machine times of one cell (every "
              "val instant of one checkpoint at one seed)."]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
