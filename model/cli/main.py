"""The model's commands of the ``reachcast`` console script: train, build, eval, data, brs, set-inference,
attach-set-generator, upgrade-checkpoint, train-baseline.

The console script itself is ``service.cli:main``, which adds ``serve`` and ``serve-ray``: model/ never imports
service/.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from model.cli.arg_types import non_negative_float, non_negative_int, parse_bool, share
from model.cli.help import DefaultsHelpFormatter
from model.cli.settings import add_inference_args, build_step, inference_changes


def _add_train(sub: argparse._SubParsersAction) -> None:
    from model.cli.set_generator_stage import STAGE as SET_GENERATOR_STAGE
    from model.cli.set_generator_stage import add_set_generator_args
    from model.config import CONTEXT_KINDS, DataConfig, PolicyConfig, TrainConfig
    from model.train import TrainJob

    p = sub.add_parser("train", help="train the codec and the policy into a checkpoint bundle, or a set generator "
                       "over one", formatter_class=DefaultsHelpFormatter)
    p.add_argument("--data-dir", help="ETH/UCY root (<scene>/<split>/*.txt); omit for synthetic walkers")
    p.add_argument("--scene", default="all", help="leave-one-out fold (eth, hotel, univ, zara1, zara2) or 'all'")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--stage", choices=("all", "codec", "policy", SET_GENERATOR_STAGE), default="all",
                   help="'policy' retrains the policy on the codec already in --out; 'set-generator' trains a set "
                   "generator over the codec of --codec-from into a checkpoint at --out")
    tc = TrainConfig()
    p.add_argument("--seed", type=int, default=tc.seed, help="seed of the data order, init and noise")
    p.add_argument("--codec-epochs", type=int, default=tc.codec_epochs, help="codec training epochs")
    p.add_argument("--policy-epochs", type=int, default=tc.policy_epochs, help="policy training epochs")
    p.add_argument("--batch-size", type=int, default=tc.batch_size, help="windows per batch")
    p.add_argument("--max-batches", type=int, default=tc.max_batches_per_epoch,
                   help="batches per epoch at most (0: all)")
    p.add_argument("--beam", type=int, default=tc.encode_beam,
                   help="beam of the closed-loop encoding that makes the policy's target tokens")
    p.add_argument("--val-stride", type=int, default=tc.val_stride, help="use every n-th validation window")
    pc = PolicyConfig()
    p.add_argument("--denoiser", choices=("transformer", "mlp"), default=pc.denoiser, help="denoiser network")
    p.add_argument("--d-model", type=int, default=pc.d_model, help="width of the history encoding and transformer")
    p.add_argument("--n-layers", type=int, default=pc.n_layers, help="transformer denoiser blocks")
    p.add_argument("--prediction", choices=("codes", "sample", "epsilon"), default=pc.prediction,
                   help="denoiser output: codes (code logits), sample (clean bits) or epsilon")
    p.add_argument("--history-dropout", type=share, default=pc.history_dropout,
                   help="share of the policy's training windows whose history is truncated at random (down to "
                   "min_history), so that it serves short tracks; the benchmark scores full histories")
    p.add_argument("--plain-vq", action="store_true", help="plain VQ-VAE without the top (context) level")
    p.add_argument("--future-steps", type=int, default=DataConfig().future_steps,
                   help="longest training future (steps)")
    p.add_argument("--context-sectors", type=non_negative_int, default=DataConfig().context_sectors,
                   help="angular sectors of the social context (0: no social context; the codec then has no "
                   "top level, and agents sent together do not affect each other)")
    p.add_argument("--context-kind", choices=CONTEXT_KINDS, default=DataConfig().context_kind,
                   help="social context: nearness per angular sector, or the nearest neighbours' offsets and "
                   "relative velocities")
    p.add_argument("--context-neighbors", type=non_negative_int, default=DataConfig().context_neighbors,
                   help="neighbours a 'tracks' context describes, nearest first")
    p.add_argument("--synthetic-recordings", type=int, default=TrainJob.synthetic_recordings,
                   help="recordings of synthetic walkers without --data-dir")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_inference_args(p)
    _add_training_options(p, tc)
    add_set_generator_args(p)
    p.set_defaults(func=run_train)


def _add_training_options(p: argparse.ArgumentParser, tc) -> None:
    """The TrainConfig options of the data, the weights and the epoch kept; all are recorded in the manifest."""
    from model.config import EPOCH_METRICS, LR_SCHEDULES, TRAIN_CONTEXTS

    g = p.add_argument_group("training options")
    g.add_argument("--augment-copies", type=int, default=tc.augment_copies,
                   help="extra copies of every training recording, randomly rotated (and mirrored)")
    g.add_argument("--augment-reflect", type=float, default=tc.augment_reflect,
                   help="share of the copies that are mirrored")
    g.add_argument("--augment-scale", type=float, default=tc.augment_scale, metavar="S",
                   help="scale the copies' positions, hence speeds, by a factor log-uniform in [1/S, S] (1: off)")
    g.add_argument("--history-noise", dest="history_noise_m", type=float, default=tc.history_noise_m,
                   metavar="METRES", help="std of Gaussian noise on every observed history point the policy sees "
                   "(its own and its neighbours', drawn afresh each epoch; the futures stay true; 0: off)")
    g.add_argument("--history-noise-per-track", type=parse_bool, default=tc.history_noise_per_track, metavar="BOOL",
                   help="each track's noise std uniform in [0, --history-noise] instead of --history-noise itself")
    g.add_argument("--train-context", choices=TRAIN_CONTEXTS, default=tc.train_context,
                   help="policy context from every track of the recording, or as the service computes it")
    g.add_argument("--epoch-metric", "--select-by", dest="epoch_metric", choices=EPOCH_METRICS,
                   default=tc.epoch_metric,
                   help="policy epoch kept: lowest val denoising loss, or lowest val minADE@20")
    g.add_argument("--patience", type=int, default=tc.patience,
                   help="early stop after this many epochs without a better one (0: never)")
    g.add_argument("--ema-decay", type=float, default=tc.ema_decay, help="EMA of the policy weights (0: off)")
    g.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=tc.lr_schedule,
                   help="policy learning rate after the warm-up")
    g.add_argument("--lr-warmup-epochs", type=int, default=tc.lr_warmup_epochs,
                   help="linear warm-up epochs of the policy learning rate")
    g.add_argument("--weight-decay", type=non_negative_float, default=tc.weight_decay,
                   help="AdamW's decoupled weight decay, codec and policy (a regulariser for folds that over-fit)")


TRAINING_OPTION_FIELDS = ("augment_copies", "augment_reflect", "augment_scale", "history_noise_m",
                          "history_noise_per_track", "train_context",
                          "epoch_metric", "patience", "ema_decay", "lr_schedule", "lr_warmup_epochs", "weight_decay")


def _data_config(args: argparse.Namespace):
    """The DataConfig a ``reachcast train`` command line asks for (the other fields keep their defaults)."""
    import dataclasses

    from model.config import DataConfig

    return dataclasses.replace(DataConfig(), future_steps=args.future_steps, context_sectors=args.context_sectors,
                               context_kind=args.context_kind, context_neighbors=args.context_neighbors)


def _inference_changes(args: argparse.Namespace, dc) -> dict:
    """The command line's inference settings; a model without social context reads none from its callers."""
    changes = inference_changes(args)
    if dc.context_dim == 0:
        changes.setdefault("context_source", "none")
    return changes


def train_job(args: argparse.Namespace):
    """The ``model.train.TrainJob`` a ``reachcast train`` command line asks for."""
    from pathlib import Path

    from model.cli.set_generator_stage import refuse_own_options
    from model.config import CodecConfig, PolicyConfig, TrainConfig
    from model.train import TrainJob

    refuse_own_options(args)
    dc = _data_config(args)
    return TrainJob(
        out=Path(args.out), data_dir=Path(args.data_dir) if args.data_dir else None, scene=args.scene, data=dc,
        codec=CodecConfig(hierarchical=not args.plain_vq),
        policy=PolicyConfig(denoiser=args.denoiser, d_model=args.d_model, n_layers=args.n_layers,
                            prediction=args.prediction, history_dropout=args.history_dropout),
        train=TrainConfig(seed=args.seed, batch_size=args.batch_size, codec_epochs=args.codec_epochs,
                          policy_epochs=args.policy_epochs, max_batches_per_epoch=args.max_batches,
                          encode_beam=args.beam, val_stride=args.val_stride,
                          **{k: getattr(args, k) for k in TRAINING_OPTION_FIELDS}),
        inference_changes=_inference_changes(args, dc), stage=args.stage,
        synthetic_recordings=args.synthetic_recordings, progress=not args.quiet, build=build_step(args, args.out))


def run_train(args: argparse.Namespace) -> int:
    from model.train import run_training

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from model.cli.set_generator_stage import STAGE, run_set_generator_stage

    if args.stage == STAGE:
        return run_set_generator_stage(args)
    path = run_training(train_job(args))
    print(f"checkpoint written to {path}")
    return 0


def build_parser(*more_commands: Callable[[argparse._SubParsersAction], object]) -> argparse.ArgumentParser:
    """The parser of the model's commands, then those that ``more_commands`` add to its sub-parsers."""
    parser = argparse.ArgumentParser(prog="reachcast", description="reachcast: human trajectory forecasting")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_train(sub)
    from model.cli.build import add_build_parser

    add_build_parser(sub)
    from model.cli.eval import add_eval_parser

    add_eval_parser(sub)
    from model.cli.data import add_data_parser

    add_data_parser(sub)
    from model.cli.brs import add_brs_parser

    add_brs_parser(sub)
    from model.cli.bundle_tools import add_bundle_tool_parsers

    add_bundle_tool_parsers(sub)
    from model.cli.train_baseline import add_train_baseline_parser

    add_train_baseline_parser(sub)
    for add in more_commands:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None, *more_commands: Callable[[argparse._SubParsersAction], object]) -> int:
    parser = build_parser(*more_commands)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv  # recorded in the manifest by the commands that write a bundle
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (FileNotFoundError, ValueError, RuntimeError) as err:
        print(f"reachcast {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
