"""Accuracy tables on ETH/UCY leave-one-scene-out: our variants, the paper's ablations and baselines.

The protocol of DESIGN §5, measured the way a caller gets it: every test instant is one request built as
a tracker would send it (``model.instants``: every pedestrian visible then, short tracks included, the
context computed by the Forecaster from those agents alone, as in the service), through the same
``Forecaster.forecast`` call the service makes, with a seed per request derived from the base seed. The
full windows of those instants are scored (best of 20, each minimum over the 20 samples taken separately,
as Social-GAN does). One subsampling rule for every row: at most ``--max-instants`` evenly spaced test
instants per scene (0: all). Every cell is run for each base seed of ``--seeds``; the tables give the mean
and the spread (standard deviation over the base seeds).

Every row is a per-fold checkpoint directory ``<folds-root>/<dir>/<scene>`` plus a guidance scale, a
sampler and a ``draw`` (M samples drawn, 20 representatives returned; 0: 20 i.i.d. samples). CV and CV-S
are computed on the same windows in the same run. Each (row, scene, horizon, seed) cell is cached in
``<out-dir>/accuracy.json`` (metrics only, no samples), so a re-run resumes; ``--force`` redoes them.

    python scripts/benchmark_accuracy.py --data-dir ../shared/data/eth_ucy [--rows ours cv] [--train]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.data.splits import SCENES
from model.evaluate import EvalSpec, forecast_instants, scene_instants, score_windows
from model.loading import load_forecaster
from model.metrics import constant_velocity, constant_velocity_sampled, multimodality
from model.reports.accuracy import Report, draw_figures, markdown

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "scripts" / "results"
FIRST_H = 4  # shortest horizon (steps) of the ADE-vs-horizon curve

# Training commands of the rows (run by --train for missing folds, from the repository root). Placeholders:
# {data} data dir, {root} folds root, {out} the row's folder, {fold} the fold's folder, {scene} the scene,
# {py} this interpreter (python -m model.cli.main is the `reachcast` of this checkout), {threads} --threads.
_OURS = ("PYTHON={py} REACH_FROM=model/weights/default bash scripts/train_folds.sh {data} {out} --codec-epochs 20 "
         "--max-batches 300 --policy-epochs 8 --beam 1 --threads {threads}")  # trains every missing fold of {out}
# The measured recipe options (scripts/results/accuracy.md), on the same budget.
_NEW_RECIPE = "--train-context request --augment-copies 1 --select-by val_min_ade --ema-decay 0.995"
_NEW = f"{_OURS} {_NEW_RECIPE}"
# The new recipe on about four times the policy steps (16 epochs of at most 600 batches, early stop after 5
# without a better val minADE, one warm-up epoch) and the default codec epochs: about 15 minutes a fold.
_LONG = ("PYTHON={py} REACH_FROM=model/weights/default bash scripts/train_folds.sh {data} {out} --codec-epochs 40 "
         f"--max-batches 600 --policy-epochs 16 --patience 5 --lr-warmup-epochs 1 --beam 1 --threads {{threads}} "
         f"{_NEW_RECIPE}")
# The new recipe with its augmented copies also rescaled in speed (TrainConfig.augment_scale), codec and policy.
_NEW_SCALE = f"{_NEW} --augment-scale {{scale}}"
REP_DRAW = 200  # M of the representatives' rows: 20 representatives of 200 drawn samples
# The selections of the representatives' rows (the folds' bundles say "none"): the shipped bundle's until
# 2026-12-21 23:37 UTC, and its selection since (greedy-ade-fde's K improved by swaps; model.representatives).
GREEDY_SELECTION = "greedy-ade-feasible"
SWAP_SELECTION = "swap-ade-fde-feasible"


def _retrained_policy(source: str, options: str) -> str:
    """A training command that copies the fold ``{root}/<source>/{scene}`` (its codec and data config) and
    retrains only its policy, 8 epochs of at most 300 batches, with ``options``."""
    return ("rm -rf {fold}.tmp && mkdir -p {out} && cp -r {root}/" + source + "/{scene} {fold}.tmp && {py} -m "
            "model.cli.main train --data-dir {data} --scene {scene} --out {fold}.tmp --stage policy --policy-epochs 8 "
            "--max-batches 300 --beam 1 --threads {threads} --quiet " + options + " && {py} -m model.cli.main brs "
            "--checkpoint {fold}.tmp --copy-from model/weights/default --default-guidance-scale 1.0 && "
            "mv {fold}.tmp {fold}")


_MLP = _retrained_policy("folds", "--denoiser mlp")
_D64 = _retrained_policy("folds", "--d-model 64")
# The new recipe's policy, retrained on the codec of its fold with history noise (TrainConfig.history_noise_m).
NOISE_M = 0.05  # metres: the tracker jitter of scripts/check_unseen.py
_NOISE = _retrained_policy("folds_new", f"{_NEW_RECIPE} --history-noise {NOISE_M}")
# The new recipe's policy wider (capacity), retrained on the codec of its fold.
_NEW_D192 = _retrained_policy("folds_new", f"{_NEW_RECIPE} --d-model 192")
# Deeper (capacity) and more strongly regularised (AdamW's decay, 500x the default) policies on the same codecs.
_NEW_L4 = _retrained_policy("folds_new", f"{_NEW_RECIPE} --n-layers 4")
_NEW_WD = _retrained_policy("folds_new", f"{_NEW_RECIPE} --weight-decay 0.05")
# A fifth of the training histories truncated instead of half: the benchmark scores full histories only.
_NEW_HD = _retrained_policy("folds_new", f"{_NEW_RECIPE} --history-dropout 0.2")
_BASELINE = ("{py} -m model.cli.main train-baseline --kind {kind} --codec-from {root}/folds/{scene} "
             "--data-dir {data} --scene {scene} --out {fold} --epochs 8 --max-batches 300 --threads {threads} --quiet")
# A baseline on the new recipe's codec, context, augmentation and EMA (epochs still chosen by the val loss:
# the baselines have no val-minADE selection).
_BASELINE_NEW = (_BASELINE.replace("/folds/", "/folds_new/")
                 + " --train-context request --augment-copies 1 --ema-decay 0.995")
_AR_NEW = _BASELINE_NEW.replace("{kind}", "autoregressive")
_DBC_NEW = _BASELINE_NEW.replace("{kind}", "diffusion-bc")
# The best-of-K set generator (model.set_generator) over the codec and context of the new recipe's fold, trained
# with the new recipe's windows (12 full passes, epoch by its best-of-K val loss), then attached to a copy of that
# fold's bundle and switched on (--generator set): the fold then serves as the shipped model does.
_SET_TRAIN = ("{py} -m model.cli.main train-baseline --kind set-generator --codec-from {root}/{codec}/{scene} "
              "--data-dir {data} --scene {scene} --out {root}/folds_setgen{suffix}/{scene} --epochs 12 --max-batches 0 "
              "--batch-size 256 --train-context request --augment-copies 1 --threads {threads} --quiet{options}")
_SET_ATTACH = ("rm -rf {fold}.tmp && mkdir -p {out} && cp -r {root}/{codec}/{scene} {fold}.tmp && {py} -m "
               "model.cli.main attach-set-generator --checkpoint {fold}.tmp --from {root}/folds_setgen{suffix}/{scene} "
               "--generator set && mv {fold}.tmp {fold}")


def _set_generator(suffix: str = "", options: str = "", codec: str = "folds_new") -> str:
    """Training command of a set-generator row: train over the folds ``codec`` (into folds_setgen<suffix>),
    then attach to a copy of that fold."""
    return (_SET_TRAIN + " && " + _SET_ATTACH).replace("{suffix}", suffix).replace("{options}", options).replace(
        "{codec}", codec)


def _set_ensemble(seeds: tuple[int, ...]) -> str:
    """Training command of an ensemble row: the shipped recipe's set generator from each training seed
    (folds_setgen_ss for seed 0, folds_setgen_ss_s<seed> for the others), all attached to one copy of the fold
    (attach-set-generator --from A B ...): each draw is made by one of them."""
    suffixes = ["_ss" if seed == 0 else f"_ss_s{seed}" for seed in seeds]
    train = [_SET_TRAIN.replace("{suffix}", suffix).replace("{options}", f" --seed {seed}" if seed else "")
             for suffix, seed in zip(suffixes, seeds)]
    sources = " ".join(f"{{root}}/folds_setgen{suffix}/{{scene}}" for suffix in suffixes)
    attach = _SET_ATTACH.replace("{root}/folds_setgen{suffix}/{scene}", sources)
    return " && ".join([*train, attach]).replace("{codec}", "folds_new")


_SET_ENSEMBLE = _set_ensemble((0, 1))


@dataclass(frozen=True)
class Row:
    key: str  # short name for --rows
    label: str  # name in the tables
    folds: str = ""  # folder under --folds-root with one checkpoint per scene; "" for CV / CV-S
    scale: float = 0.0  # guidance scale at sampling time
    train: str = ""  # shell template that trains a missing fold (see the placeholders above)
    curve: bool = False  # drawn in the ADE-vs-horizon figure
    ddim_steps: int = 0  # our sampler: 0 for DDPM over all K steps (the paper), else DDIM with this many
    draw: int = 0  # samples drawn per agent, of which num_samples representatives are scored (0: i.i.d.)
    final_tokens: str = "threshold"  # our sampler's last step (InferenceConfig.final_tokens)
    noise_scale: float = 1.0  # our sampler's start-noise std (InferenceConfig.noise_scale), chosen on val
    selection: str = ""  # how representatives are chosen (InferenceConfig.selection) with draw; "": the fold's
    set_mirror: bool = False  # the set generator made mirror-symmetric (InferenceConfig.set_mirror)

    def configure(self, fc) -> None:
        """Set this row's sampler on a loaded model (rows sharing a fold share it); baselines have none."""
        if self.selection:
            fc.inference = dataclasses.replace(fc.inference, selection=self.selection)
        if hasattr(fc, "inference"):  # every row sets it: rows sharing a fold must not inherit another's
            fc.inference = dataclasses.replace(fc.inference, set_mirror=self.set_mirror)
        if hasattr(fc, "ddim_steps"):  # our Forecaster
            fc.ddim_steps = self.ddim_steps or None
            fc.inference = dataclasses.replace(fc.inference, final_tokens=self.final_tokens,
                                               noise_scale=self.noise_scale)


def _set_row(suffix: str, what: str, options: str) -> Row:
    """A set-generator ablation: the shipped recipe with ``options``; row set<suffix>, folds folds_new_set<suffix>."""
    return Row(f"set{suffix}", f"best-of-K set generator (20 draws), residuals in step lengths, {what}",
               f"folds_new_set{suffix}", 0.0, _set_generator(suffix, options))


ROWS = (
    Row("cv", "CV (constant velocity)", curve=False),
    Row("cvs", "CV-S (σ = 25°)", curve=True),
    Row("dbc", "Diffusion-BC", "folds_dbc", 0.0, _BASELINE.replace("{kind}", "diffusion-bc"), curve=True),
    Row("dbc_g", "Diffusion-BC + guidance", "folds_dbc", 1.0, _BASELINE.replace("{kind}", "diffusion-bc")),
    Row("ar", "Transformer-discrete (AR)", "folds_ar", 0.0, _BASELINE.replace("{kind}", "autoregressive"),
        curve=True),
    Row("ar_new", "Transformer-discrete (AR), new recipe (epoch by val loss)", "folds_ar_new", 0.0, _AR_NEW),
    Row("dbc_new", "Diffusion-BC, new recipe (epoch by val loss)", "folds_dbc_new", 0.0, _DBC_NEW),
    Row("dbc_new_g", "Diffusion-BC + guidance, new recipe (epoch by val loss)", "folds_dbc_new", 1.0, _DBC_NEW),
    Row("mlp", "ours, MLP denoiser", "folds_mlp", 1.0, _MLP),
    Row("ours_ng", "ours, no guidance", "folds", 0.0, _OURS, curve=True),
    Row("plainvq", "ours, plain VQ-VAE", "folds_plainvq", 1.0, _OURS + " --plain-vq"),
    Row("d64", "ours, d_model 64", "folds_d64", 1.0, _D64),
    Row("ours_ng_ddim", "ours, no guidance, DDIM-5", "folds", 0.0, _OURS, ddim_steps=5),
    Row("ours_ddim", "old recipe (full), DDIM-5", "folds", 1.0, _OURS, curve=True, ddim_steps=5),
    Row("ours", "ours (full)", "folds", 1.0, _OURS, curve=True),
    Row("ours_rep", f"ours (full), DDIM-5, 20 representatives of {REP_DRAW} (selection from M samples)", "folds",
        1.0, _OURS, ddim_steps=5, draw=REP_DRAW),
    Row("new_ddim", "new recipe (full), DDIM-5 (the shipped recipe and sampler)", "folds_new", 1.0, _NEW,
        curve=True, ddim_steps=5),
    Row("new_ng_ddim", "new recipe, no guidance, DDIM-5", "folds_new", 0.0, _NEW, ddim_steps=5),
    Row("new_ddim4", "new recipe (full), DDIM-4", "folds_new", 1.0, _NEW, ddim_steps=4),
    Row("new_ddim3", "new recipe (full), DDIM-3", "folds_new", 1.0, _NEW, ddim_steps=3),
    Row("new_ddim10", "new recipe (full), DDIM-10", "folds_new", 1.0, _NEW, ddim_steps=10),
    Row("new_d192", "new recipe, d_model 192 (full), DDIM-5", "folds_new_d192", 1.0, _NEW_D192, ddim_steps=5),
    Row("new_l4", "new recipe, 4 transformer blocks (full), DDIM-5", "folds_new_l4", 1.0, _NEW_L4, ddim_steps=5),
    Row("new_wd05", "new recipe, weight decay 0.05 (full), DDIM-5", "folds_new_wd05", 1.0, _NEW_WD, ddim_steps=5),
    Row("new_hd02", "new recipe, history dropout 0.2 (full), DDIM-5, start noise x1.45", "folds_new_hd02", 1.0,
        _NEW_HD, ddim_steps=5, noise_scale=1.45),
    Row("new_scale15", "new recipe + speed scaling x[1/1.5, 1.5] (full), DDIM-5", "folds_scale15", 1.0,
        _NEW_SCALE.replace("{scale}", "1.5"), ddim_steps=5),
    Row("new_scale20", "new recipe + speed scaling x[1/2, 2] (full), DDIM-5", "folds_scale20", 1.0,
        _NEW_SCALE.replace("{scale}", "2.0"), ddim_steps=5),
    Row("new_ns145", "new recipe (full), DDIM-5, start noise x1.45 (chosen on val)", "folds_new", 1.0, _NEW,
        ddim_steps=5, noise_scale=1.45),
    Row("noctx_ns145", "new recipe without social context (full), DDIM-5, start noise x1.45", "folds_noctx", 1.0,
        f"{_NEW} --context-sectors 0", ddim_steps=5, noise_scale=1.45),
    Row("tracks_ns145", "new recipe, the 4 nearest neighbours' tracks as context (full), DDIM-5, start noise x1.45",
        "folds_tracks", 1.0, f"{_NEW} --context-kind tracks --context-neighbors 4", ddim_steps=5, noise_scale=1.45),
    Row("new_s1_ns145", "new recipe, training seed 1 (full), DDIM-5, start noise x1.45", "folds_new_s1", 1.0,
        f"{_NEW} --seed 1", ddim_steps=5, noise_scale=1.45),
    Row("tracks_s1_ns145", "new recipe, the 4 nearest neighbours' tracks as context, training seed 1 (full), DDIM-5, "
        "start noise x1.45", "folds_tracks_s1", 1.0, f"{_NEW} --context-kind tracks --context-neighbors 4 --seed 1",
        ddim_steps=5, noise_scale=1.45),
    Row("new_s2_ns145", "new recipe, training seed 2 (full), DDIM-5, start noise x1.45", "folds_new_s2", 1.0,
        f"{_NEW} --seed 2", ddim_steps=5, noise_scale=1.45),
    Row("tracks_s2_ns145", "new recipe, the 4 nearest neighbours' tracks as context, training seed 2 (full), DDIM-5, "
        "start noise x1.45", "folds_tracks_s2", 1.0, f"{_NEW} --context-kind tracks --context-neighbors 4 --seed 2",
        ddim_steps=5, noise_scale=1.45),
    Row("new_scale20_ns16", "new recipe + speed scaling x[1/2, 2] (full), DDIM-5, start noise x1.6 (chosen on val)",
        "folds_scale20", 1.0, _NEW_SCALE.replace("{scale}", "2.0"), ddim_steps=5, noise_scale=1.6),
    Row("set_new", "best-of-K set generator (20 draws), residuals in meters, new recipe's codec, context and "
        "windows", "folds_new_set", 0.0, _set_generator(options=" --residuals meters")),
    Row("set_tracks", "best-of-K set generator (20 draws), residuals in step lengths, the tracks context's codec "
        "and windows", "folds_tracks_set", 0.0, _set_generator("_tr", codec="folds_tracks")),
    Row("set_ss_ema", "best-of-K set generator (20 draws), residuals in step lengths, EMA of the weights (0.995)",
        "folds_new_set_ema", 0.0, _set_generator("_ema", " --ema-decay 0.995")),
    Row("set_h12", "best-of-K set generator (20 draws), residuals in step lengths, scored at 12 steps only in "
        "training", "folds_new_set_h12", 0.0, _set_generator("_h12", " --horizons 12")),
    Row("set_ss", "best-of-K set generator (20 draws), residuals in step lengths, new recipe's codec, context and "
        "windows", "folds_new_set_ss", 0.0, _set_generator("_ss")),
    _set_row("_h512", "hidden width 512", " --hidden 512"),
    _set_row("_e20", "20 epochs", " --epochs 20"),
    _set_row("_as2", "copies speed-scaled x[1/2, 2]", " --augment-scale 2"),
    _set_row("_f2", "FDE weight 2 in training", " --fde-weight 2"),
    _set_row("_ss_s1", "training seed 1", " --seed 1"),
    _set_row("_h128", "hidden width 128", " --hidden 128"),
    _set_row("_e8", "8 epochs", " --epochs 8"),
    Row("set_ss_rep", f"best-of-K set generator, 20 representatives of {REP_DRAW} draws, {GREEDY_SELECTION} "
        "(selection from M samples)", "folds_new_set_ss", 0.0, _set_generator("_ss"), draw=REP_DRAW,
        selection=GREEDY_SELECTION),
    Row("set_f2_rep", f"best-of-K set generator, FDE weight 2 in training, 20 representatives of {REP_DRAW} draws, "
        f"{GREEDY_SELECTION} (selection from M samples)", "folds_new_set_f2", 0.0,
        _set_generator("_f2", " --fde-weight 2"), draw=REP_DRAW, selection=GREEDY_SELECTION),
    Row("set_ss_rep500", f"best-of-K set generator, 20 representatives of 500 draws, {GREEDY_SELECTION} (selection "
        "from M samples)", "folds_new_set_ss", 0.0, _set_generator("_ss"), draw=500, selection=GREEDY_SELECTION),
    Row("set_ss_mirror", "best-of-K set generator (20 draws), mirror-symmetric (each draw mirrored with p = 1/2)",
        "folds_new_set_ss", 0.0, _set_generator("_ss"), set_mirror=True),
    Row("set_ss_s1_mirror", "best-of-K set generator (20 draws), training seed 1, mirror-symmetric",
        "folds_new_set_ss_s1", 0.0, _set_generator("_ss_s1", " --seed 1"), set_mirror=True),
    Row("set_ss_rep_mirror", f"best-of-K set generator, mirror-symmetric, 20 representatives of {REP_DRAW} draws, "
        f"{GREEDY_SELECTION} (selection from M samples)", "folds_new_set_ss", 0.0, _set_generator("_ss"),
        draw=REP_DRAW, selection=GREEDY_SELECTION, set_mirror=True),
    Row("set_ens", "best-of-K set generator (20 draws), ensemble of training seeds 0 and 1", "folds_new_set_ens", 0.0,
        _SET_ENSEMBLE),
    Row("set_ens_mirror", "best-of-K set generator (20 draws), ensemble of training seeds 0 and 1, mirror-symmetric",
        "folds_new_set_ens", 0.0, _SET_ENSEMBLE, set_mirror=True, curve=True),
    Row("set_ens_rep", f"best-of-K set generator, ensemble of training seeds 0 and 1, 20 representatives of "
        f"{REP_DRAW} draws, {GREEDY_SELECTION} (selection from M samples)", "folds_new_set_ens", 0.0, _SET_ENSEMBLE,
        draw=REP_DRAW, selection=GREEDY_SELECTION),
    Row("set_ens_rep_mirror", f"best-of-K set generator, ensemble of training seeds 0 and 1, mirror-symmetric, 20 "
        f"representatives of {REP_DRAW} draws, {GREEDY_SELECTION} (selection from M samples)", "folds_new_set_ens",
        0.0, _SET_ENSEMBLE, draw=REP_DRAW, selection=GREEDY_SELECTION, set_mirror=True),
    Row("set_ens_rep_mirror_swap", f"best-of-K set generator, ensemble of training seeds 0 and 1, mirror-symmetric, "
        f"20 representatives of {REP_DRAW} draws, {SWAP_SELECTION} (selection from M samples)", "folds_new_set_ens",
        0.0, _SET_ENSEMBLE, draw=REP_DRAW, selection=SWAP_SELECTION, set_mirror=True, curve=True),
    Row("set_ens3_mirror", "best-of-K set generator (20 draws), ensemble of training seeds 0, 1 and 2, "
        "mirror-symmetric", "folds_new_set_ens3", 0.0, _set_ensemble((0, 1, 2)), set_mirror=True),
    Row("set_ens3_rep_mirror", f"best-of-K set generator, ensemble of training seeds 0, 1 and 2, mirror-symmetric, "
        f"20 representatives of {REP_DRAW} draws, {GREEDY_SELECTION} (selection from M samples)",
        "folds_new_set_ens3", 0.0, _set_ensemble((0, 1, 2)), draw=REP_DRAW, selection=GREEDY_SELECTION,
        set_mirror=True),
    Row("set_ens3_rep_mirror_swap", f"best-of-K set generator, ensemble of training seeds 0, 1 and 2, "
        f"mirror-symmetric, 20 representatives of {REP_DRAW} draws, {SWAP_SELECTION} (selection from M samples)",
        "folds_new_set_ens3", 0.0, _set_ensemble((0, 1, 2)), draw=REP_DRAW, selection=SWAP_SELECTION,
        set_mirror=True),
    Row("new_sample", "new recipe (full), DDIM-5, last step samples its codes", "folds_new", 1.0, _NEW,
        ddim_steps=5, final_tokens="sample"),
    Row("new_ddpm", "new recipe (full), DDPM-10", "folds_new", 1.0, _NEW),
    Row("new_plainvq", "new recipe, plain VQ-VAE (full), DDIM-5", "folds_new_plainvq", 1.0, f"{_NEW} --plain-vq",
        ddim_steps=5),
    Row("long_ddim", "new recipe, 4x steps (full), DDIM-5", "folds_long", 1.0, _LONG, ddim_steps=5),
    Row("long_ng_ddim", "new recipe, 4x steps, no guidance, DDIM-5", "folds_long", 0.0, _LONG, ddim_steps=5),
    Row("long_rep", f"new recipe, 4x steps (full), DDIM-5, 20 representatives of {REP_DRAW} (selection from M "
        "samples)", "folds_long", 1.0, _LONG, ddim_steps=5, draw=REP_DRAW),
    Row("new_rep", f"new recipe (full), DDIM-5, 20 representatives of {REP_DRAW} (selection from M samples)",
        "folds_new", 1.0, _NEW, ddim_steps=5, draw=REP_DRAW),
    Row("noise_ddim", f"new recipe + history noise σ={NOISE_M} m, DDIM-5", "folds_noise", 1.0, _NOISE, ddim_steps=5),
)
BY_KEY = {r.key: r for r in ROWS}
BASELINE_KEYS = ("cv", "cvs")  # computed inside every model row's cells
# whose samples the example figure shows: the first of these selected (the shipped configuration first)
EXAMPLE_ROWS = ("set_ens_rep_mirror_swap", "new_ddim", "long_ddim", "ours_ddim", "ours")


def load_model(path: Path):
    """Any fold checkpoint: ours, or a baseline's (by its manifest's kind)."""
    return load_forecaster(path)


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
    """Run each row's training template for its missing folds; our own folds first (others copy their codec)."""
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    if args.ray_address:  # train_folds runs the missing folds of a row as Ray tasks there
        env["REACHCAST_RAY_ADDRESS"] = args.ray_address
    done: set[Path] = set()
    for row in sorted(rows, key=lambda r: r.folds != "folds"):
        for scene in args.scenes:
            fold = fold_dir(args, row, scene)
            if fold in done or present(fold) or not row.train:
                continue
            cmd = row.train.format(data=args.data_dir, root=args.folds_root, out=Path(args.folds_root) / row.folds,
                                   fold=fold, scene=scene, py=shlex.quote(sys.executable), threads=args.threads)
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


def sample_feasibility(fc, history: np.ndarray, samples: np.ndarray, batch: int = 64) -> float:
    """Mean hard feasibility of samples (N, K, T, 2) after their histories (N, H, 2), in batches of windows."""
    k = samples.shape[1]
    out = []
    for i in range(0, len(history), batch):
        hist = np.repeat(history[i:i + batch], k, axis=0)
        out.append(fc.feasibility(list(hist), samples[i:i + batch].reshape(-1, *samples.shape[2:])))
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
    row.configure(fc)
    spec = EvalSpec(future_steps=steps, num_samples=args.num_samples, seed=seed, guidance_scale=row.scale,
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
        if model_key != (row.folds, scene):
            model_key, fc = (row.folds, scene), load_model(fold_dir(args, row, scene))
        cache[cell_key(row, scene, steps, seed, args)] = run_cell(fc, row, scene, steps, seed, args)
        save_cache(cache_path, cache)
    return cache, missing


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    selected = [r for r in ROWS if r.key in args.rows]  # table order
    model_rows = [r for r in selected if r.folds]
    if any(r.key in BASELINE_KEYS for r in selected) and not model_rows:
        model_rows = [BY_KEY["ours"]]  # CV / CV-S come from a model row's windows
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
    """(loader, row) for the example-forecast figure: the first selected of EXAMPLE_ROWS, or None."""
    row = next((BY_KEY[k] for k in EXAMPLE_ROWS if BY_KEY[k] in selected), None)
    if row is None:
        return None
    return (lambda scene: load_model(fold_dir(args, row, scene)) if present(fold_dir(args, row, scene)) else None,
            row)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", required=True, help="ETH/UCY root (<scene>/<split>/*.txt)")
    p.add_argument("--folds-root", default="runs", help="folder holding the rows' fold folders")
    p.add_argument("--rows", nargs="+", choices=list(BY_KEY), default=list(BY_KEY), help="rows by short key")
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
    return p.parse_args(argv)


if __name__ == "__main__":
    sys.exit(main())
