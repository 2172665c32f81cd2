"""Accuracy parity of the inference variants (precision, compilation) against fp32, same windows and seeds.

For each ETH/UCY scene's test windows (8 -> 12, an evenly spaced subset of ``--max-windows``), every
variant forecasts the same batches with the same seeds as ``model.evaluate`` (64 windows per call,
seed ``seed * 100003 + batch``), 20 samples, the bundle's sampler and guidance scale. Reported per scene
and averaged: minADE/minFDE, sample feasibility, their differences to the reference variant (the first,
``module`` = the nn.Modules in fp32 by default), and token agreement (share of sampled tokens, and of
whole samples, equal to the reference's). ``+compile`` compiles the denoiser, ``+cguide`` guidance's
gradient (``fp32+cguide``; ``module+cguide``: the nn.Modules with the compiled gradient). A variant
``NAME@N`` draws with seed N instead: ``module@1`` shows how much the metrics move with the seed alone,
the yardstick for the others. Issue 14's bar:
|dADE|, |dFDE| <= 0.003 m and |dfeasibility| <= 0.002 on the average (every scene is listed too).

    python scripts/benchmark_precision.py --data-dir /work/shared/data/eth_ucy [--variants module fp32 bf16] \
        [--max-windows 1000] [--seed 0] [--threads 2] [--checkpoint DIR] [--out scripts/results/speed_parity]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.diffusion.inference import InferencePolicy
from model.evaluate import EvalSpec, test_windows
from model.forecaster import DEFAULT_CHECKPOINT, Forecaster, SceneRequest
from model.metrics import min_ade_fde

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
BAR = {"ade": 0.003, "fde": 0.003, "feasibility": 0.002}


def network(fc: Forecaster, name: str):
    name = name.partition("@")[0]  # "@N": the same network drawing with seed N (the metrics' seed noise)
    base, *extra = name.split("+")
    if "cguide" in extra:  # guidance's lookup gradient compiled (compile_guidance), before timing
        fc.reach.compiled_gradient()
    if base == "module":
        return fc.policy
    net = InferencePolicy(fc.policy, base, compile="compile" in extra)
    net.warm_up(fc.policy.cfg.max_tokens)
    return net


def use_guidance(fc: Forecaster, name: str) -> None:
    """Guide with the compiled gradient where the variant's name says ``+cguide``, else the eager one."""
    fc.compile_guidance = "cguide" in name.partition("@")[0].split("+")


def draw(fc: Forecaster, w, spec: EvalSpec, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples (N, K, T, 2), tokens (N, K, tau) and feasibility (N, K), batched and seeded as model.evaluate."""
    obs, tau = fc.data_cfg.obs_steps, spec.future_steps // fc.geo.chunk_steps
    traj, tokens, feas = [], [], []
    for b, i in enumerate(range(0, len(w), spec.batch_windows)):
        sl = slice(i, i + spec.batch_windows)
        req = SceneRequest(list(w.history[sl]), spec.num_samples, tau, scale, spec.seed * 100003 + b,
                           contexts=list(w.context[sl, :obs]))
        out = fc.forecast([req])[0]
        traj.append(out.trajectories)
        tokens.append(out.tokens)
        feas.append(out.feasibility)
    return np.concatenate(traj), np.concatenate(tokens), np.concatenate(feas)


def scene_rows(fc: Forecaster, nets: dict, data_dir: str, scene: str, spec: EvalSpec) -> list[dict]:
    w = test_windows(fc, data_dir, scene, spec)
    truth = w.future[:, :spec.future_steps]
    scale = fc.info.default_guidance_scale
    rows, ref = [], None
    for name, net in nets.items():
        fc.net = net
        use_guidance(fc, name)
        t0 = time.perf_counter()
        seed = name.partition("@")[2]
        traj, tokens, feas = draw(fc, w, dataclasses.replace(spec, seed=int(seed)) if seed else spec, scale)
        ade, fde = min_ade_fde(traj, truth)
        row = {"scene": scene, "variant": name, "windows": len(w), "ade": float(ade), "fde": float(fde),
               "feasibility": float(feas.mean()), "seconds": round(time.perf_counter() - t0, 1)}
        if ref is None:
            ref = tokens
        row["token_agreement"] = float((tokens == ref).mean())
        row["sample_agreement"] = float((tokens == ref).all(-1).mean())
        rows.append(row)
        print(f"{scene:6s} {name:14s} minADE {ade:.4f} minFDE {fde:.4f} feas {row['feasibility']:.4f} tokens "
              f"{row['token_agreement']:.4f} ({row['seconds']} s)", flush=True)
    return rows


def averages(rows: list[dict], variants: list[str]) -> list[dict]:
    out = []
    for v in variants:
        rs = [r for r in rows if r["variant"] == v]
        n = sum(r["windows"] for r in rs)
        out.append({"scene": "average", "variant": v, "windows": n,
                    **{k: float(np.mean([r[k] for r in rs])) for k in ("ade", "fde", "feasibility")},
                    **{k: float(sum(r[k] * r["windows"] for r in rs) / n)
                       for k in ("token_agreement", "sample_agreement")}})
    return out


def table(rows: list[dict], ref_name: str) -> list[str]:
    ref = {r["scene"]: r for r in rows if r["variant"] == ref_name}
    out = ["| scene | windows | variant | minADE | minFDE | sample feasibility | dADE | dFDE | dfeas | token agreement "
           "| whole-sample agreement | within the bar |", "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        b = ref[r["scene"]]
        d = {k: r[k] - b[k] for k in ("ade", "fde", "feasibility")}
        ok = all(abs(d[k]) <= BAR[k] for k in BAR)
        out.append(f"| {r['scene']} | {r['windows']} | {r['variant']} | {r['ade']:.4f} | {r['fde']:.4f} "
                   f"| {r['feasibility']:.4f} | {d['ade']:+.4f} | {d['fde']:+.4f} | {d['feasibility']:+.4f} "
                   f"| {r['token_agreement']:.4f} | {r['sample_agreement']:.4f} | {'yes' if ok else 'no'} |")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", required=True)
    p.add_argument("--checkpoint")
    p.add_argument("--variants", nargs="+", default=["module", "fp32", "bf16"])
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    p.add_argument("--max-windows", type=int, default=1000, help="evenly spaced subset per scene (0: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "speed_parity"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    fc = Forecaster.load(args.checkpoint)
    spec = EvalSpec(seed=args.seed, max_windows=args.max_windows)
    nets = {v: network(fc, v) for v in tqdm(args.variants, desc="variants")}
    rows = [r for scene in args.scenes for r in scene_rows(fc, nets, args.data_dir, scene, spec)]
    rows += averages(rows, args.variants)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parent).stdout.strip()
    meta = {"command": "python scripts/benchmark_precision.py " + " ".join(sys.argv[1:]), "commit": commit,
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="minutes"),
            "checkpoint": args.checkpoint or str(DEFAULT_CHECKPOINT), "checkpoint_sha256": fc.info.checkpoint_sha256,
            "sampler": f"ddim{fc.ddim_steps}" if fc.ddim_steps else "ddpm", "seed": args.seed,
            "max_windows": args.max_windows, "threads": args.threads}
    Path(args.out + ".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    lines = [f"# Accuracy parity of the inference variants ({meta['date']})", "", f"Command: `{meta['command']}`", "",
             f"Commit {commit}; checkpoint `{meta['checkpoint']}` (sha256 {meta['checkpoint_sha256'][:12]}); sampler "
             f"{meta['sampler']}, the bundle's guidance scale, 20 samples, 8 -> 12; seed {args.seed} (batch b of 64 "
             f"windows draws with seed {args.seed} * 100003 + b, as model.evaluate); test windows: an evenly spaced "
             f"subset of at most {args.max_windows} per scene (0: all). Differences are against `{args.variants[0]}`; "
             f"the bar (issue 14): |dADE|, |dFDE| <= 0.003 m, |dfeasibility| <= 0.002.", "",
             *table(rows, args.variants[0])]
    Path(args.out + ".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[-len(rows) - 2:]))


if __name__ == "__main__":
    main()
