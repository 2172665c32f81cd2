"""``reachcast train-baseline``: train Diffusion-BC or Transformer-discrete for the accuracy benchmark."""

from __future__ import annotations

import argparse

from model.baselines.train import KINDS
from model.cli.help import DefaultsHelpFormatter
from model.config import TRAIN_CONTEXTS


def add_train_baseline_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-baseline", help="train a paper baseline (diffusion-bc, autoregressive) for the accuracy "
                       "benchmark (the set generator: train --stage set-generator)",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--kind", required=True, choices=KINDS, help="which model")
    p.add_argument("--codec-from", required=True,
                   help="bundle giving the codec (autoregressive), the data config and the reachable sets")
    p.add_argument("--data-dir", help="ETH/UCY root (<scene>/<split>/*.txt); omit for synthetic walkers")
    p.add_argument("--scene", default="all", help="leave-one-out fold (eth, hotel, univ, zara1, zara2) or 'all'")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--seed", type=int, default=0, help="initial weights, shuffling and validation noise")
    p.add_argument("--epochs", type=int, default=40, help="passes over the training windows (the best is kept)")
    p.add_argument("--batch-size", type=int, default=128, help="windows per training batch")
    p.add_argument("--max-batches", type=int, default=400, help="batches per epoch at most (0: all)")
    p.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate")
    p.add_argument("--d-model", type=int, default=128, help="width of the history encoding and the network")
    p.add_argument("--beam", type=int, default=0,
                   help="closed-loop encoding beam of the autoregressive targets (0: the bundle's)")
    p.add_argument("--val-stride", type=int, default=2, help="use every n-th validation window")
    p.add_argument("--train-context", choices=TRAIN_CONTEXTS, default="recording",
                   help="training windows' social context: every track of the recording, or the service's")
    p.add_argument("--augment-copies", type=int, default=0,
                   help="rotated (half also mirrored) copies of every training recording")
    p.add_argument("--augment-scale", type=float, default=1.0, metavar="S",
                   help="scale those copies' positions (so speeds) log-uniformly in [1/S, S] (1: off)")
    p.add_argument("--ema-decay", type=float, default=0.0, help="EMA of the weights, saved instead (0: off)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_train_baseline)


def baseline_job(args: argparse.Namespace):
    """The ``BaselineJob`` a ``train-baseline`` command line asks for (ValueError for a bad option)."""
    from pathlib import Path

    from model.baselines.autoregressive import ARConfig
    from model.baselines.diffusion_bc import DiffusionBCConfig
    from model.baselines.train import BaselineJob, BaselineTrainConfig
    from model.bundle import command_step

    if args.threads < 0 or args.val_stride < 1 or args.max_batches < 0 or args.beam < 0 or args.d_model < 1:
        raise ValueError("--threads, --max-batches and --beam must be >= 0; --val-stride and --d-model >= 1")
    return BaselineJob(
        kind=args.kind, out=Path(args.out), codec_from=Path(args.codec_from),
        data_dir=Path(args.data_dir) if args.data_dir else None, scene=args.scene,
        diffusion=DiffusionBCConfig(d_model=args.d_model), autoregressive=ARConfig(d_model=args.d_model),
        train=BaselineTrainConfig(seed=args.seed, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                                  max_batches_per_epoch=args.max_batches, train_context=args.train_context,
                                  augment_copies=args.augment_copies, augment_scale=args.augment_scale,
                                  ema_decay=args.ema_decay),
        encode_beam=args.beam, val_stride=args.val_stride, progress=not args.quiet,
        build=command_step(args.argv, args.out))


def run_train_baseline(args: argparse.Namespace) -> int:
    from model.baselines.train import run_baseline_training

    job = baseline_job(args)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    path = run_baseline_training(job)
    print(f"{args.kind} checkpoint written to {path}")
    return 0
