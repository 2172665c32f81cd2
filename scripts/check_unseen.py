"""Does the model generalise past ETH/UCY's own statistics? Real recordings it has never seen, changed in ways
a deployment meets and the benchmark does not: a mirrored world, motion run backwards in time, a world frame
rotated and moved kilometres from the origin, tracker jitter, a tracker that delivers half the frame rate
(so every step covers twice the ground: fast walkers), and crowds thinned to single agents.

Each variant is scored on the service path (``model.evaluate.forecast_instants``: one request per instant,
every visible agent, context computed by the Forecaster) beside CV-S on the same windows, so a row says
whether the model still beats the physics baseline once the data stops looking like its training set. Two
kinds of unseen data:

- ``fold``: each leave-one-scene-out fold checkpoint on its held-out scene (``--folds DIR``, one
  checkpoint per scene: the recordings of that scene were never in its training or validation files);
- ``shipped``: the shipped checkpoint on the ``*_val.txt`` parts of every recording, which its weights were
  never trained on (they chose its epoch only; the manifest's ``provenance`` names both lists).

    python scripts/check_unseen.py --data-dir path/to/eth_ucy [--folds runs/folds_new] \\
        [--checkpoint model/weights/default] [--max-instants 150] [--seeds 0 1 2]

Writes ``scripts/results/unseen.json`` and ``unseen.md`` (command, commit, checkpoint hashes, machine, date).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import provenance
import torch

from model.data.reader import Recording, Track
from model.data.splits import SCENES, load_split
from model.evaluate import EvalSpec, forecast_instants
from model.forecaster import Forecaster, load_forecaster
from model.instants import instants
from model.metrics import constant_velocity_sampled, min_ade_fde

RESULTS = Path(__file__).resolve().parent.parent / "scripts" / "results"


def map_tracks(rec: Recording, fn: Callable[[np.ndarray], np.ndarray]) -> Recording:
    """The recording with every track's (T, 2) positions replaced by fn(positions)."""
    return dataclasses.replace(rec, tracks=tuple(dataclasses.replace(t, positions=fn(t.positions))
                                                 for t in rec.tracks))


def reversed_in_time(rec: Recording) -> Recording:
    """Every track walked backwards: step s becomes last - s, so the tracks keep their overlaps."""
    last = max(t.start_step + len(t.positions) for t in rec.tracks) - 1
    return dataclasses.replace(rec, tracks=tuple(
        Track(t.ped_id, last - (t.start_step + len(t.positions) - 1), t.positions[::-1].copy()) for t in rec.tracks))


def half_rate(rec: Recording) -> Recording:
    """Every other step kept (a tracker at half the rate, read as if it were at the model's dt)."""
    tracks = []
    for t in rec.tracks:
        off = t.start_step % 2  # keep the recording's even steps, so tracks stay aligned in time
        pos = t.positions[off::2]
        if len(pos):
            tracks.append(Track(t.ped_id, (t.start_step + off) // 2, pos))
    return dataclasses.replace(rec, tracks=tuple(tracks), frame_step=rec.frame_step * 2)


def rotate_and_move(theta: float, offset: tuple[float, float]) -> Callable[[np.ndarray], np.ndarray]:
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return lambda p: p @ rot.T + np.asarray(offset)


# name -> (what it is, the recording transform)
VARIANTS: dict[str, tuple[str, Callable[[Recording], Recording]]] = {
    "as recorded": ("the recordings unchanged", lambda r: r),
    "mirrored": ("x -> -x: a world that walks on the other side", lambda r: map_tracks(r, lambda p: p * [-1.0, 1.0])),
    "time-reversed": ("every track played backwards", reversed_in_time),
    "rotated 90°, +5 km": ("world frame rotated and moved 5 km from the origin",
                           lambda r: map_tracks(r, rotate_and_move(np.pi / 2, (5000.0, -5000.0)))),
    "half rate": ("every other frame (0.8 s read as 0.4 s: twice the speed)", half_rate),
}
K = 20  # samples returned per agent (best of K)
NOISE_SIGMA = 0.05  # m; a good tracker's jitter (histories only; the truth stays clean)


def score(fc: Forecaster, recs: list[Recording], spec: EvalSpec, noisy: bool, single: bool) -> dict:
    """minADE/minFDE of the model and CV-S on the instants of ``recs`` (meters)."""
    dc = fc.data_cfg
    insts = instants(recs, dc.obs_steps, dc.min_history, spec.future_steps, spec.max_instants)
    if single:  # each scored agent sent alone: no neighbours at all
        insts = [dataclasses.replace(i, histories=[i.histories[k]], scored=np.array([0]), futures=i.futures[j:j + 1],
                                     future_len=i.future_len[j:j + 1])
                 for i in insts for j, k in enumerate(i.scored)]
    if noisy:
        rng = np.random.default_rng(spec.seed + 7)
        insts = [dataclasses.replace(i, histories=[h + rng.normal(0, NOISE_SIGMA, h.shape) for h in i.histories])
                 for i in insts]
    w, samples, feas = forecast_instants(fc, insts, spec)
    truth = w.future[:, :spec.future_steps]
    ade, fde = min_ade_fde(samples, truth)
    cvs = constant_velocity_sampled(w.history, spec.future_steps, spec.num_samples, np.random.default_rng(spec.seed))
    cvs_ade, cvs_fde = min_ade_fde(cvs, truth)
    return {"windows": len(w), "ade": ade, "fde": fde, "cvs_ade": cvs_ade, "cvs_fde": cvs_fde,
            "sample_feasibility": None if feas is None else float(feas.mean())}


def rows_for(fc: Forecaster, recs: list[Recording], spec: EvalSpec, seeds: list[int]) -> dict[str, dict]:
    """Every variant (plus jitter and single agents) on ``recs``: the mean over the base seeds."""
    cases = [(name, fn, False, False) for name, (_, fn) in VARIANTS.items()]
    cases += [(f"tracker jitter σ = {NOISE_SIGMA:g} m", lambda r: r, True, False),
              ("each agent alone (no neighbours)", lambda r: r, False, True)]
    out = {}
    for name, fn, noisy, single in cases:
        changed = [fn(r) for r in recs]
        cells = [score(fc, changed, dataclasses.replace(spec, seed=s), noisy, single) for s in seeds]
        out[name] = {k: (cells[0][k] if k == "windows" else
                         None if cells[0][k] is None else float(np.mean([c[k] for c in cells]))) for k in cells[0]}
        print(f"  {name:38s} ours {out[name]['ade']:.3f}/{out[name]['fde']:.3f}   "
              f"CV-S {out[name]['cvs_ade']:.3f}/{out[name]['cvs_fde']:.3f}   ({out[name]['windows']} windows)",
              flush=True)
    return out


def average(per_scene: dict[str, dict[str, dict]]) -> dict[str, dict]:
    names = next(iter(per_scene.values())).keys()
    keys = ("ade", "fde", "cvs_ade", "cvs_fde")
    return {n: {k: float(np.mean([per_scene[s][n][k] for s in per_scene])) for k in keys} for n in names}


def table(rows: dict[str, dict]) -> list[str]:
    lines = ["| variant | ours minADE/minFDE@20 | CV-S minADE/minFDE@20 | ours / CV-S (FDE) |", "|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['ade']:.3f}/{r['fde']:.3f} | {r['cvs_ade']:.3f}/{r['cvs_fde']:.3f} | "
                     f"{r['fde'] / r['cvs_fde']:.2f} |")
    return lines


def bundle_hash(path: str | Path) -> str:
    return json.loads((Path(path) / "manifest.json").read_text())["bundle_sha256"][:16]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", required=True, help="ETH/UCY root (<scene>/<split>/*.txt)")
    parser.add_argument("--checkpoint", default="model/weights/default", help="the shipped checkpoint")
    parser.add_argument("--folds", default="", help="folder of leave-one-scene-out checkpoints (<scene>/)")
    parser.add_argument("--fold-scenes", nargs="+", choices=SCENES, default=list(SCENES),
                        help="with --folds: the folds to check (univ's 40 agents an instant make it the slow one)")
    parser.add_argument("--max-instants", type=int, default=150, help="evenly spaced instants per data set")
    parser.add_argument("--future-steps", type=int, default=12)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--draw", type=int, default=0,
                        help="samples drawn per agent, of which the bundle's selection returns 20 (0: 20 i.i.d.)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out-dir", default=str(RESULTS))
    args = parser.parse_args()
    if args.draw and args.draw < K:
        parser.error(f"--draw is 0 or >= {K}")
    Path(args.out_dir).mkdir(parents=True, exist_ok=True)  # before the work: a new folder must not lose the run
    torch.set_num_threads(args.threads)
    spec = EvalSpec(future_steps=args.future_steps, num_samples=K, max_instants=args.max_instants, draw=args.draw)
    started, result = time.time(), {"command": shlex.join(["python", *sys.argv])}
    print(f"shipped {args.checkpoint} on the val parts of every recording", flush=True)
    shipped = load_forecaster(args.checkpoint)
    result["shipped"] = {"bundle": bundle_hash(args.checkpoint),
                         "rows": rows_for(shipped, load_split(args.data_dir, "all", "val"), spec, args.seeds)}
    if args.folds:
        per_scene, hashes = {}, {}
        for scene in args.fold_scenes:
            print(f"fold {scene} on its held-out test scene", flush=True)
            fold = Path(args.folds) / scene
            hashes[scene] = bundle_hash(fold)
            per_scene[scene] = rows_for(load_forecaster(fold), load_split(args.data_dir, scene, "test"), spec,
                                        args.seeds)
        result["folds"] = {"dir": args.folds, "bundles": hashes, "per_scene": per_scene, "average": average(per_scene)}
    commit = provenance.commit()
    result.update(commit=commit, machine=f"{platform.machine()}, {torch.get_num_threads()} torch threads",
                  date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), seconds=round(time.time() - started))
    out = Path(args.out_dir)
    (out / "unseen.json").write_text(json.dumps(result, indent=1))
    drawn = f" representatives of {args.draw} draws (the bundle's selection)" if args.draw else ""
    lines = ["# The model on real data it has never seen, changed as deployments change it (generated)", "",
             f"`{result['command']}`  ", f"Commit {commit}, {result['machine']}, {result['date']}, "
             f"{result['seconds']} s. 8→{args.future_steps}, best of {K}{drawn}, the service path "
             f"(one request per instant, context computed by the Forecaster), at most {args.max_instants} evenly "
             f"spaced instants per data set, mean over base seeds {args.seeds}. Variants: "
             + "; ".join(f"**{n}**: {d}" for n, (d, _) in VARIANTS.items())
             + f"; **tracker jitter**: N(0, {NOISE_SIGMA} m) on every history point (the truth stays clean); "
             "**each agent alone**: one request per scored agent, so no neighbour context.", ""]
    lines += [f"## Shipped checkpoint ({result['shipped']['bundle']}) on the val parts of every recording", ""]
    lines += table(result["shipped"]["rows"])
    if args.folds:
        lines += ["", f"## Leave-one-scene-out folds ({args.folds}) on their held-out scenes "
                  f"({', '.join(args.fold_scenes)}), average", ""]
        lines += table(result["folds"]["average"])
    (out / "unseen.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'unseen.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
