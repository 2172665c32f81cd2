"""minADE/minFDE@20 against M and against the way the 20 are chosen, from one pool of samples per agent.

For every test instant one request (``model.evaluate.forecast_instants``: every visible pedestrian, the
context computed by the Forecaster, a seed per request from the base seed) draws a pool of ``--pool``
i.i.d. samples per agent. The first M of a pool are an i.i.d. draw of M, so every M of ``--draws`` and
every selection method is scored on the same samples without drawing again:

- ``i.i.d.``: the first 20 (what ``draw = 20`` returns);
- each selection of ``model.representatives`` (``k-medoids``, ``k-means``, ``k-means-endpoint``,
  ``greedy-ade``) on the M: what ``draw = M`` returns with that ``selection`` in the bundle;
- the same ``-feasible``: on the M samples the reachable sets call feasible (feasibility >= 0.5), when
  at least 20 are; else on all M;
- ``oracle`` (only when ``--methods`` names it): minADE and minFDE over all M, found with the truth. It is
  not a forecast; it says how close the pool itself comes, the floor under every choice of 20 from it.

The selection never sees the ground truth. Checkpoints: one per scene (``--folds DIR``: leave-one-scene-out,
so the scene is unseen). The latency of each M is measured by ``scripts/benchmark_draw.py``; compute grows
about linearly in M.

    python scripts/benchmark_selection.py --data-dir ../shared/data/eth_ucy --folds runs/folds_long \\
        [--scenes eth hotel] [--pool 1000] [--draws 20 50 100 200 500 1000] [--max-instants 100] [--seeds 0 1 2]

Writes ``scripts/results/selection.json``, ``selection.md`` and ``selection_minfde.png`` (``selection_24.*``
for ``--future-steps 24``).

``--union-folds DIR`` scores an ensemble: each agent's pool is the first half of the ``--folds`` pool and the
first half of a pool drawn the same way by the checkpoint of ``DIR/<scene>`` (at ``--union-noise-scale``),
e.g. our policy and the autoregressive baseline on the same codec.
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

from model.config import FINAL_TOKENS
from model.data.splits import SCENES
from model.evaluate import EvalSpec, forecast_instants, scene_instants
from model.loading import load_forecaster
from model.metrics import min_ade_fde, multimodality
from model.reports import provenance
from model.representatives import SELECTIONS, representatives

RESULTS = Path(__file__).resolve().parent / "results"
K = 20
VAL_NOTE = " (each fold on its own val split: the val parts of the scenes it trained on)"
FINAL_TAG = {"threshold": "", "sample": "_fs"}  # in a pool's cache name: how its last step made the tokens


def _split_tag(split: str) -> str:
    """A pool's cache-name part for its split ("" for test, so older pools stay valid)."""
    return "" if split == "test" else f"_{split}"


def _scale_tag(noise_scale: float) -> str:
    """A pool's cache-name part for its start-noise scale ("" at 1, so older pools stay valid)."""
    return "" if noise_scale == 1.0 else f"_ns{noise_scale:g}"


ORACLE = "oracle"  # not a forecast: the best of all M, found with the truth (how far the pool reaches)
METHODS = ("i.i.d.", *SELECTIONS, ORACLE)


def choose(method: str, traj: np.ndarray, feas: np.ndarray | None) -> np.ndarray:
    """Indices (K,) of the K samples ``method`` keeps out of one agent's M (M, T, 2); the oracle keeps all M,
    so its minima are the floor any choice of 20 from this pool sits above."""
    if method == ORACLE:
        return np.arange(len(traj))
    return np.arange(K) if method == "i.i.d." else representatives(traj, K, method, feas)[0]


def pools(fc, scene: str, bundle: str, args: argparse.Namespace, seed: int):
    """(truth (N, T, 2), pool trajectories (N, P, T, 2), pool feasibility (N, P) or None) of a scene.

    With ``--pool-cache`` a pool is drawn once and kept (keyed by everything that makes it), so a new
    selection method is scored on the same samples in seconds. ``bundle``: the fold's bundle hash."""
    cache = None
    if args.pool_cache:
        cache = Path(args.pool_cache) / (f"{scene}_{bundle}_p{args.pool}_i{args.max_instants}_t{args.future_steps}"
                                         f"_d{args.ddim_steps}{FINAL_TAG[args.final_tokens]}{_scale_tag(args.noise_scale)}"
                                         f"{_split_tag(args.split)}_s{seed}.npz")
        if cache.is_file():
            got = np.load(cache)
            return got["truth"], got["traj"], got["feas"] if "feas" in got else None
    truth, traj, feas = _draw_pools(fc, scene, args, seed)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        extra = {} if feas is None else {"feas": feas}
        np.savez(cache.with_suffix(".tmp.npz"), truth=truth, traj=traj, **extra)
        cache.with_suffix(".tmp.npz").replace(cache)  # a killed run leaves no half-written pool
    return truth, traj, feas


def _draw_pools(fc, scene: str, args: argparse.Namespace, seed: int):
    spec = EvalSpec(future_steps=args.future_steps, num_samples=args.pool, seed=seed, max_instants=args.max_instants,
                    batch_agents=max(1, 256 * K // args.pool), split=args.split)
    w, samples, feas = forecast_instants(fc, scene_instants(fc, args.data_dir, scene, spec), spec, progress=True)
    return w.future[:, :args.future_steps], samples, feas


def score(truth: np.ndarray, traj: np.ndarray, feas: np.ndarray | None, method: str, m: int, seed: int) -> dict:
    picks = np.stack([choose(method, t[:m], None if feas is None else feas[a, :m]) for a, t in enumerate(traj)])
    rows = np.arange(len(traj))[:, None]
    chosen = traj[rows, picks]
    ade, fde = min_ade_fde(chosen, truth)
    return {"ade": ade, "fde": fde, "multimodality": multimodality(chosen, np.random.default_rng(seed)),
            "sample_feasibility": None if feas is None else float(feas[rows, picks].mean())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", required=True, help="ETH/UCY root (<scene>/<split>/*.txt)")
    parser.add_argument("--folds", required=True, help="folder of leave-one-scene-out checkpoints (<scene>/)")
    parser.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    parser.add_argument("--pool", type=int, default=1000, help="i.i.d. samples drawn per agent")
    parser.add_argument("--draws", type=int, nargs="+", default=[20, 50, 100, 200, 500, 1000])
    parser.add_argument("--max-instants", type=int, default=100, help="evenly spaced test instants per scene")
    parser.add_argument("--future-steps", type=int, default=12)
    parser.add_argument("--split", choices=("test", "val"), default="test",
                        help="the split scored: test (the benchmark) or val (to choose a selection's setting)")
    parser.add_argument("--ddim-steps", type=int, default=5, help="0: the checkpoint's sampler")
    parser.add_argument("--final-tokens", choices=FINAL_TOKENS, default="threshold",
                        help="the sampler's last step (InferenceConfig.final_tokens), for every fold")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--noise-scale", type=float, default=1.0,
                        help="the sampler's start-noise std (InferenceConfig.noise_scale), for every fold")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out-dir", default=str(RESULTS))
    parser.add_argument("--methods", nargs="+", choices=METHODS[1:], default=list(SELECTIONS),
                        help=f"selections scored beside i.i.d. ({ORACLE!r}: the best of all M, which sees the truth)")
    parser.add_argument("--pool-cache", default="", help="folder that keeps drawn pools for later runs (\"\": none)")
    parser.add_argument("--union-folds", default="", help="a second fold set: half of each pool is its draws")
    parser.add_argument("--union-noise-scale", type=float, default=1.0, help="the second fold set's start-noise std")
    args = parser.parse_args()
    if max(args.draws) > args.pool or min(args.draws) < K:
        parser.error(f"--draws must lie in [{K}, --pool]")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)  # before the pools: a new --out-dir must not lose an hour's work
    torch.set_num_threads(args.threads)
    started = time.time()
    cells: dict[str, dict] = {}
    hashes = _bundle_hashes(args.folds, args.scenes)
    union_hashes = _bundle_hashes(args.union_folds, args.scenes) if args.union_folds else {}
    scored = ("i.i.d.", *args.methods)
    for scene in args.scenes:
        fc = _pool_forecaster(args.folds, scene, args, args.noise_scale)
        for seed in args.seeds:
            truth, traj, feas = pools(fc, scene, hashes[scene], args, seed)
            if args.union_folds:
                truth, traj, feas = _union((truth, traj, feas), scene, union_hashes[scene], args, seed)
            for m in args.draws:
                for method in scored:
                    if (method == "i.i.d.") != (m == K):  # at M = K every selection keeps all K
                        continue
                    cells[f"{scene}|{method}|M={m}|seed={seed}"] = score(truth, traj, feas, method, m, seed)
            print(f"{scene} seed {seed}: " + ", ".join(f"{k.split('|', 1)[1]} {v['ade']:.3f}/{v['fde']:.3f}"
                                                      for k, v in cells.items() if k.startswith(f"{scene}|")
                                                      and k.endswith(f"seed={seed}")), flush=True)
    rows = []
    for method in scored:
        for m in ([K] if method == "i.i.d." else [d for d in args.draws if d > K]):
            per_scene = {}
            for scene in args.scenes:
                got = [cells[f"{scene}|{method}|M={m}|seed={s}"] for s in args.seeds]
                per_scene[scene] = {k: None if got[0][k] is None else float(np.mean([g[k] for g in got]))
                                    for k in got[0]}
            mean = {k: None if any(v[k] is None for v in per_scene.values())
                    else float(np.mean([v[k] for v in per_scene.values()])) for k in ("ade", "fde", "multimodality",
                                                                                       "sample_feasibility")}
            rows.append({"method": method, "M": m, "per_scene": per_scene, "average": mean})
    commit = provenance.commit()
    meta = {"command": shlex.join(["python", *sys.argv]), "commit": commit, "bundles": hashes,
            **({"union_bundles": union_hashes} if union_hashes else {}),
            "machine": f"{platform.machine()}, {args.threads} torch threads",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "seconds": round(time.time() - started)}
    stem = "selection" if args.future_steps == 12 else f"selection_{args.future_steps}"
    union_line = [f"Each agent's pool: the first {args.pool // 2} samples of these folds' pool and the first "
                  f"{args.pool // 2} of `{args.union_folds}`'s (start-noise scale {args.union_noise_scale:g}; "
                  f"bundles {union_hashes}), drawn the same way."] if union_hashes else []
    (out / f"{stem}.json").write_text(json.dumps({**meta, "rows": rows, "cells": cells}, indent=1))
    lines = ["# minADE/minFDE@20 against M and the selection of the 20 (generated)", "",
             f"`{meta['command']}`  ",
             f"Commit {commit}, {meta['machine']}, {meta['date']}, {meta['seconds']} s. Fold bundles {hashes}. "
             f"8→{args.future_steps}, the service path, at most {args.max_instants} evenly spaced {args.split} "
             f"instants per scene{VAL_NOTE if args.split == 'val' else ''}, a pool of {args.pool} i.i.d. samples "
             f"per agent (DDIM-{args.ddim_steps}, last step "
             f"{args.final_tokens}, the fold's default guidance), mean over base seeds {args.seeds}. Rows with M > 20 "
             "are selection from M samples.", *union_line, "",
             "| selection | M | " + " | ".join(args.scenes) + " | average | multimodality | sample feasibility |",
             "|---|---|" + "---|" * (len(args.scenes) + 3)]
    for r in rows:
        cellv = " | ".join(f"{r['per_scene'][s]['ade']:.3f}/{r['per_scene'][s]['fde']:.3f}" for s in args.scenes)
        a = r["average"]
        feas = "n/a" if a["sample_feasibility"] is None else f"{a['sample_feasibility']:.3f}"
        lines.append(f"| {r['method']} | {r['M']} | {cellv} | {a['ade']:.3f}/{a['fde']:.3f} | "
                     f"{a['multimodality']:.2f} | {feas} |")
    figure = _figure(rows, out / f"{stem}_minfde.png")
    if figure:
        lines += ["", f"![minFDE@20 against M]({figure})"]
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def _bundle_hashes(folds: str, scenes: list[str]) -> dict[str, str]:
    """Each scene's fold bundle hash (first 16 hex digits), as the results and the pool cache name them."""
    return {s: json.loads((Path(folds) / s / "manifest.json").read_text())["bundle_sha256"][:16] for s in scenes}


def _pool_forecaster(folds: str, scene: str, args: argparse.Namespace, noise_scale: float):
    """The fold's Forecaster with the sampler the pools are drawn with (pools() draws only when its cache misses)."""
    fc = load_forecaster(Path(folds) / scene)
    fc.ddim_steps = args.ddim_steps or None
    fc.inference = dataclasses.replace(fc.inference, final_tokens=args.final_tokens, noise_scale=noise_scale)
    return fc


def _union(first: tuple, scene: str, bundle: str, args: argparse.Namespace, seed: int) -> tuple:
    """The first half of ``first``'s pool (truth, traj, feas) and of the ``--union-folds`` checkpoint's pool."""
    fc = _pool_forecaster(args.union_folds, scene, args, args.union_noise_scale)
    truth, traj, feas = pools(fc, scene, bundle, argparse.Namespace(**{**vars(args), "noise_scale":
                                                                       args.union_noise_scale}), seed)
    if not np.allclose(truth, first[0]):
        raise RuntimeError(f"{scene}: the two fold sets' pools are not of the same instants")
    half = args.pool // 2
    feas = None if feas is None or first[2] is None else np.concatenate([first[2][:, :half], feas[:, :half]], 1)
    return truth, np.concatenate([first[1][:, :half], traj[:, :half]], 1), feas


def _figure(rows: list[dict], path: Path) -> str | None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the figure is optional; the table is the result
        return None
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for method in sorted({r["method"] for r in rows} - {"i.i.d."}):
        pts = [(r["M"], r["average"]["fde"]) for r in rows if r["method"] == method]
        ax.plot(*zip(*pts), marker="o", label=method)
    iid = next(r for r in rows if r["method"] == "i.i.d.")
    ax.axhline(iid["average"]["fde"], color="gray", ls="--", label="20 i.i.d.")
    ax.set(xscale="log", xlabel="M (samples drawn per agent)", ylabel="minFDE@20 (m), scene average")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path.name


if __name__ == "__main__":
    raise SystemExit(main())
