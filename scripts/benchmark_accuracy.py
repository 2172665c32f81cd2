"""Accuracy tables on ETH/UCY leave-one-scene-out: the shipped configuration, the guided policy and the baselines.

Measured the way a caller gets it: every test instant is one request built as a tracker would send it
(``model.instants``: every pedestrian visible then, short tracks included, the context computed by the
Forecaster from those agents alone, as in the service), through the same ``Forecaster.forecast`` call the
service makes, with a seed per request derived from the base seed. The full windows of those instants are
scored (best of 20, each minimum over the 20 samples taken separately, as Social-GAN does). One subsampling
rule for every row: at most ``--max-instants`` evenly spaced test instants per scene (0: all). Every cell is
run for each base seed of ``--seeds``; the tables give the mean and the spread (standard deviation over the
base seeds).

The rows are data: ``scripts/accuracy_rows.toml`` (``--rows-file``) names each row's per-fold checkpoints
``<folds-root>/<folds>/<scene>``, its guidance scale, its ``draw`` (M samples drawn, 20 representatives
returned; 0: 20 i.i.d. samples), the inference settings it overrides at load and the command that trains a
missing fold. CV and CV-S are computed on the same windows in the same run. Each (row, scene, horizon, seed)
cell is cached in ``<out-dir>/accuracy.json`` (metrics only, no samples), so a re-run resumes; ``--force``
redoes them.

    python scripts/benchmark_accuracy.py --data-dir path/to/eth_ucy [--rows new_ns145 cv] [--train]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from accuracy_report import Report, draw_figures, markdown
from tqdm import tqdm

from model.data.splits import SCENES
from model.evaluate import EvalSpec, forecast_instants, scene_instants, score_windows
from model.forecaster import load_forecaster
from model.metrics import constant_velocity, constant_velocity_sampled, multimodality

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "scripts" / "results"
ROWS_FILE = Path(__file__).resolve().parent / "accuracy_rows.toml"
FIRST_H = 4  # shortest horizon (steps) of the ADE-vs-horizon curve


@dataclass(frozen=True)
class Row:
    key: str  # short name for --rows, and the cache key of its cells
    label: str  # name in the tables
    folds: str = ""  # folder under --folds-root with one checkpoint per scene; "" for CV / CV-S
    guidance_scale: float = 0.0  # the requests' guidance scale
    train: str = ""  # the shell command that trains a missing fold (placeholders: see the rows file)
    train_options: str = ""  # what the command's {options} stands for: the recipe change the row measures
    curve: bool = False  # drawn in the ADE-vs-horizon figure
    draw: int = 0  # samples drawn per agent, of which num_samples representatives are scored (0: i.i.d.)
    inference: dict = field(default_factory=dict)  # InferenceConfig fields overridden when the fold is loaded


def read_rows(path: Path) -> tuple[tuple[Row, ...], tuple[str, ...]]:
    """The rows of a rows file, in table order, and its example rows; ValueError for a malformed one."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: {exc}") from None
    commands = data.get("train", {})
    rows = []
    for entry in data.get("row", []):
        unknown = set(entry) - {f for f in Row.__dataclass_fields__}
        if unknown or "key" not in entry or "label" not in entry:
            raise ValueError(f"{path}: row {entry.get('key', '?')}: needs key and label; unknown {sorted(unknown)}")
        if entry.get("train") and entry["train"] not in commands:
            raise ValueError(f"{path}: row {entry['key']}: no [train] command {entry['train']!r}")
        rows.append(Row(**{**entry, "train": commands.get(entry.get("train", ""), "")}))
    keys = [r.key for r in rows]
    if len(set(keys)) != len(keys):
        raise ValueError(f"{path}: row keys repeat: {keys}")
    examples = tuple(k for k in data.get("examples", []) if k in keys)
    return tuple(rows), examples


def load_model(row: Row, path: Path):
    """A fold checkpoint of any kind, served with the row's inference settings."""
    return load_forecaster(path, **row.inference)


def fold_dir(args: argparse.Namespace, row: Row, scene: str) -> Path:
    return Path(args.folds_root) / row.folds / scene


def checkpoint_id(fold: Path) -> str:
    """Fingerprint of a fold's manifest, so that a retrained checkpoint invalidates its cached cells."""
    return hashlib.sha256((fold / "manifest.json").read_bytes()).hexdigest()[:16]


def present(fold: Path) -> bool:
    return (fold / "manifest.json").is_file()


def cell_key(row: Row, scene: str, steps: int, seed: int, args: argparse.Namespace) -> str:
    return f"{row.key}|{scene}|8-{steps}|seed={seed}|instants={args.max_instants}"


# -- training ---------------------------------------------------------------------------------------------
def train_missing(args: argparse.Namespace, rows: list[Row]) -> None:
    """Run each row's training command for its missing folds, in table order."""
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    if args.ray_address:  # train_folds runs the missing folds of a row as Ray tasks there
        env["REACHCAST_RAY_ADDRESS"] = args.ray_address
    done: set[Path] = set()
    for row in rows:  # table order: a fold that others copy (the policy's) comes first
        for scene in args.scenes:
            fold = fold_dir(args, row, scene)
            if fold in done or present(fold) or not row.train:
                continue
            cmd = row.train.format(data=args.data_dir, root=args.folds_root, out=Path(args.folds_root) / row.folds,
                                   fold=fold, scene=scene, py=shlex.quote(sys.executable), threads=args.threads,
                                   options=row.train_options)
            print(f"[train] {row.label} / {scene}: {cmd}", flush=True)
            rc = subprocess.run(cmd, shell=True, cwd=REPO, env=env).returncode
            done.add(fold)
            if rc or not present(fold):
                print(f"[train] {row.label} / {scene}: failed (exit {rc}); the row stays 'not run' there", flush=True)


# -- one cell ---------------------------------------------------------------------------------------------
def ade_by_horizon(samples: np.ndarray, truth: np.ndarray) -> list[float]:
    """minADE@K over the first h steps, h = FIRST_H..T: samples (N, K, T, 2), truth (N, T, 2)."""
    dist = np.linalg.norm(samples - truth[:, None], axis=-1)  # (N, K, T)
    csum = np.cumsum(dist, axis=-1)
    return [float((csum[..., h - 1] / h).min(1).mean()) for h in range(FIRST_H, truth.shape[1] + 1)]


def sample_feasibility(fc, history: np.ndarray, samples: np.ndarray, batch: int = 64) -> float | None:
    """Mean hard feasibility of samples (N, K, T, 2) after their histories (N, H, 2), in batches of windows;
    None for a model without reachable sets."""
    k = samples.shape[1]
    out = []
    for i in range(0, len(history), batch):
        hist = np.repeat(history[i:i + batch], k, axis=0)
        out.append(fc.feasibility(list(hist), samples[i:i + batch].reshape(-1, *samples.shape[2:])))
    if any(part is None for part in out):
        return None
    return float(np.concatenate(out).mean()) if out else float("nan")


def baseline_extras(fc, w, spec: EvalSpec) -> dict:
    """CV / CV-S multimodality, feasibility and ADE-vs-horizon. The CV-S samples are the ones score_windows
    drew (the first draw of default_rng(seed)), so these match its cvs_ade / cvs_fde."""
    truth = w.future[:, :spec.future_steps]
    cv = constant_velocity(w.history, spec.future_steps)[:, None]
    cvs = constant_velocity_sampled(w.history, spec.future_steps, spec.num_samples, np.random.default_rng(spec.seed))
    return {
        "cv_multimodality": 0.0, "cv_feasibility": sample_feasibility(fc, w.history, cv),
        "cvs_multimodality": multimodality(cvs, np.random.default_rng(spec.seed)),
        "cvs_feasibility": sample_feasibility(fc, w.history, cvs),
        "cv_ade_by_horizon": ade_by_horizon(cv, truth), "cvs_ade_by_horizon": ade_by_horizon(cvs, truth),
    }


def run_cell(fc, row: Row, scene: str, steps: int, seed: int, args: argparse.Namespace) -> dict:
    t0 = time.time()
    spec = EvalSpec(future_steps=steps, num_samples=args.num_samples, seed=seed, guidance_scale=row.guidance_scale,
                    draw=row.draw, max_instants=args.max_instants)
    insts = scene_instants(fc, args.data_dir, scene, spec)
    t1 = time.time()
    w, samples, feas = forecast_instants(fc, insts, spec, progress=True)
    seconds = time.time() - t1
    cell = score_windows(fc, w, samples, feas, spec, scene, seconds)
    agents = sum(len(i.histories) for i in insts)  # scored or not: every agent of every request is forecast
    cell.update(instants=len(insts), agents_sent=agents, ms_per_agent=round(1000 * seconds / max(agents, 1), 3),
                weights_sha256=fc.info.checkpoint_sha256)
    cell.update(baseline_extras(fc, w, spec))
    if not np.isclose(cell["cvs_ade"], cell["cvs_ade_by_horizon"][-1]):  # score_windows changed its draws
        raise RuntimeError("CV-S samples differ from score_windows'; update baseline_extras")
    cell.update(ade_by_horizon=ade_by_horizon(samples, w.future[:, :steps]), row=row.key, future_steps=steps,
                checkpoint=str(fold_dir(args, row, scene)), checkpoint_id=checkpoint_id(fold_dir(args, row, scene)),
                spec=asdict(spec), cell_seconds=round(time.time() - t0, 1))
    return cell


# -- the run ----------------------------------------------------------------------------------------------
def load_cache(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def save_cache(path: Path, cache: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(cache, indent=1, sort_keys=True) + "\n")
    tmp.replace(path)


def cached(cache: dict, row: Row, scene: str, steps: int, seed: int, args: argparse.Namespace) -> dict | None:
    cell = cache.get(cell_key(row, scene, steps, seed, args))
    fold = fold_dir(args, row, scene)
    if cell is None or args.force or not present(fold) or cell.get("checkpoint_id") != checkpoint_id(fold):
        return None
    return cell


def evaluate_rows(args: argparse.Namespace, rows: list[Row], cache_path: Path) -> tuple[dict, dict[str, str]]:
    """Fill the cache for every present (row, scene, horizon); returns the cache and the reasons rows are not run."""
    cache = load_cache(cache_path)
    missing: dict[str, str] = {}
    todo = []
    for row in rows:
        absent = [s for s in args.scenes if not present(fold_dir(args, row, s))]
        if absent:
            hint = "" if args.train else " (train it with --train)"
            missing[row.key] = f"no checkpoint in {Path(args.folds_root) / row.folds} for {', '.join(absent)}{hint}"
            print(f"[skip] {row.label}: {missing[row.key]}", flush=True)
        todo += [(row, s, t, seed) for s in args.scenes if s not in absent for t in args.future_steps
                 for seed in args.seeds if cached(cache, row, s, t, seed, args) is None]
    bar = tqdm(todo, desc="cells", unit="cell")
    model_key, fc = None, None
    for row, scene, steps, seed in bar:
        bar.set_postfix_str(f"{row.key} {scene} 8→{steps} seed {seed}")
        if model_key != (row.key, scene):
            model_key, fc = (row.key, scene), load_model(row, fold_dir(args, row, scene))
        cache[cell_key(row, scene, steps, seed, args)] = run_cell(fc, row, scene, steps, seed, args)
        save_cache(cache_path, cache)
    return cache, missing


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    selected = [r for r in args.all_rows if r.key in args.rows]  # table order
    model_rows = [r for r in selected if r.folds]
    if selected and not model_rows:  # CV / CV-S come from a model row's windows: the first of the file
        model_rows = [next(r for r in args.all_rows if r.folds)]
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if args.train:
        train_missing(args, model_rows)
    if args.report_only:  # tables from the cached cells alone; a cell never run shows as "not run"
        cache = load_cache(out / "accuracy.json")
        missing = {r.key: "cells not run (--report-only)" for r in model_rows
                   if not any(cached(cache, r, s, t, seed, args) for s in args.scenes for t in args.future_steps
                              for seed in args.seeds)}
    else:
        cache, missing = evaluate_rows(args, model_rows, out / "accuracy.json")
    report = Report(args=args, rows=selected, model_rows=model_rows, cache=cache, missing=missing,
                    cell_key=cell_key, seconds=0.0, argv=sys.argv[1:] if argv is None else argv)
    figures = draw_figures(report, out, example_model=_example_model(args, selected))
    report.seconds = time.time() - t0
    text = markdown(report, figures)
    (out / "accuracy.md").write_text(text)
    print(text)
    return 0


def _example_model(args: argparse.Namespace, selected: list[Row]):
    """(loader, row) for the example-forecast figure: the first selected of the file's examples, or None."""
    row = next((r for k in args.examples for r in selected if r.key == k), None)
    if row is None:
        return None
    return (lambda scene: load_model(row, fold_dir(args, row, scene)) if present(fold_dir(args, row, scene))
            else None, row)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", required=True, help="ETH/UCY root (<scene>/<split>/*.txt)")
    p.add_argument("--folds-root", default="runs", help="folder holding the rows' fold folders")
    p.add_argument("--rows-file", type=Path, default=ROWS_FILE, help="the rows (default: scripts/accuracy_rows.toml)")
    p.add_argument("--rows", nargs="+", default=None, help="rows by key (default: every row of the rows file)")
    p.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    p.add_argument("--future-steps", type=int, nargs="+", choices=(12, 24), default=[12, 24])
    p.add_argument("--max-instants", type=int, default=300,
                   help="evenly spaced test instants (one request each) per scene, the same for every row (0: all)")
    p.add_argument("--num-samples", type=int, default=20)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="base seeds (mean and spread)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--train", action="store_true", help="train missing folds with each row's command first")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="with --train: our rows' folds as Ray tasks on this cluster (HOST:PORT, auto or local)")
    p.add_argument("--force", action="store_true", help="recompute the selected cells even when cached")
    p.add_argument("--report-only", action="store_true",
                   help="write the tables from the cached cells, computing none (missing cells: 'not run')")
    p.add_argument("--out-dir", default=str(RESULTS), help="where accuracy.json/.md and the PNGs go")
    args = p.parse_args(argv)
    try:
        args.all_rows, args.examples = read_rows(args.rows_file)
    except (OSError, ValueError) as exc:
        p.error(str(exc))
    keys = [r.key for r in args.all_rows]
    args.rows = keys if args.rows is None else args.rows
    if unknown := [k for k in args.rows if k not in keys]:
        p.error(f"unknown rows {unknown}; {args.rows_file} has {keys}")
    return args


if __name__ == "__main__":
    sys.exit(main())
