"""``reachcast train --stage set-generator``: its own options and the ``SetGeneratorJob`` a command line asks for.

The stage trains a best-of-K set generator over the codec of ``--codec-from`` into a set-generator checkpoint
at ``--out`` (``reachcast attach-set-generator`` adds it to that bundle). It reads the options every network of
``train`` shares (data, seed, batches, the windows' context, augmentation, EMA, weight decay, validation
stride, threads) and its own ``--set-*`` ones; the codec's and the policy's are not read, and its data config
is the codec bundle's.
"""

from __future__ import annotations

import argparse

from model.cli.settings import build_step, inference_changes

STAGE = "set-generator"
# Its own options: dest -> (the config that holds it, its field there, type, help). None when not given, so that
# the config's default holds and another stage can refuse them.
MODEL, FIT = "model", "fit"
OWN = {
    "set_epochs": (FIT, "epochs", int, "passes over the training windows (the best is kept)"),
    "set_lr": (FIT, "lr", float, "AdamW learning rate"),
    "set_d_model": (MODEL, "d_model", int, "width of its history encoding"),
    "set_hidden": (MODEL, "hidden", int, "width of its history encoder's and decoder's hidden layers"),
    "set_decoder_layers": (MODEL, "decoder_layers", int, "hidden layers of its decoder"),
    "set_noise_dim": (MODEL, "noise_dim", int, "width of the noise of one draw"),
    "set_draws": (MODEL, "draws", int, "draws per training window, of which the nearest learns (best-of-K's K)"),
    "set_horizons": (MODEL, "horizons", int, "steps at which the best of the draws is scored in training"),
    "set_fde_weight": (MODEL, "fde_weight", float, "weight of a draw's final displacement next to its average one"),
    "set_history_dropout": (MODEL, "history_dropout", float,
                            "share of the training windows whose history is truncated at random"),
}
RESIDUALS = ("steps", "meters")  # speed_scaled True / False
# The options of train it reads besides its own (dests); --out, --data-dir, --scene and --quiet too.
READS = ("seed", "batch_size", "max_batches", "val_stride", "train_context", "augment_copies", "augment_scale",
         "history_noise_m", "history_noise_per_track", "ema_decay", "weight_decay", "synthetic_recordings", "threads")


def _defaults() -> dict:
    from model.fitting import FitConfig
    from model.set_generator import SetGeneratorConfig

    return {MODEL: SetGeneratorConfig(), FIT: FitConfig()}


def add_set_generator_args(p: argparse.ArgumentParser) -> None:
    """The set-generator stage's own options (defaults: ``SetGeneratorConfig``'s and ``FitConfig``'s)."""
    defaults = _defaults()
    g = p.add_argument_group("set generator (--stage set-generator only)")
    g.add_argument("--codec-from", help="the bundle whose codec (and data config, reachable sets) it is trained over")
    for dest, (config, name, kind, text) in OWN.items():
        default = getattr(defaults[config], name)
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        g.add_argument("--" + dest.replace("_", "-"), type=kind, default=None,
                       nargs="+" if isinstance(default, tuple) else None, help=f"{text} (default: {shown})")
    g.add_argument("--set-residuals", choices=RESIDUALS, default=None,
                   help="its draws' departures from constant velocity in units of the walker's last step length, or "
                   "in meters (default: steps)")


def refuse_own_options(args: argparse.Namespace) -> None:
    """ValueError when a set-generator option is given to another stage of ``train``."""
    own = ("codec_from", *OWN, "set_residuals")
    given = ["--" + name.replace("_", "-") for name in own if getattr(args, name, None) is not None]
    if given:
        raise ValueError(f"{', '.join(given)} go with --stage {STAGE} only (this is --stage {args.stage})")


def _own(args: argparse.Namespace, config: str) -> dict:
    """The given options of one config, by field."""
    values = {name: getattr(args, dest) for dest, (cfg, name, _, _) in OWN.items() if cfg == config}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if v is not None}


def set_generator_job(args: argparse.Namespace):
    """The ``SetGeneratorJob`` a ``train --stage set-generator`` command line asks for (ValueError if bad)."""
    from pathlib import Path

    from model.fitting import FitConfig
    from model.set_generator import SetGeneratorConfig
    from model.set_generator_train import SetGeneratorJob

    if not args.codec_from:
        raise ValueError(f"--stage {STAGE} needs --codec-from BUNDLE: the bundle whose codec it is trained over")
    model = _own(args, MODEL)
    if args.set_residuals is not None:
        model["speed_scaled"] = args.set_residuals == "steps"
    if not model.get("fde_weight", 0) >= 0 or not 0 <= model.get("history_dropout", 0) <= 1 or args.val_stride < 1:
        raise ValueError("--set-fde-weight must be >= 0, --set-history-dropout in [0, 1] and --val-stride >= 1")
    train = FitConfig(**_own(args, FIT), seed=args.seed, batch_size=args.batch_size, weight_decay=args.weight_decay,
                      max_batches_per_epoch=args.max_batches, train_context=args.train_context,
                      augment_copies=args.augment_copies, augment_scale=args.augment_scale, ema_decay=args.ema_decay,
                      history_noise_m=args.history_noise_m,
                      history_noise_per_track=args.history_noise_per_track)
    return SetGeneratorJob(
        out=Path(args.out), codec_from=Path(args.codec_from), data_dir=Path(args.data_dir) if args.data_dir else None,
        scene=args.scene, model=SetGeneratorConfig(**model), train=train, val_stride=args.val_stride,
        synthetic_recordings=args.synthetic_recordings, inference_changes=inference_changes(args),
        progress=not args.quiet, build=build_step(args, args.out))


def run_set_generator_stage(args: argparse.Namespace) -> int:
    from model.set_generator_train import run_set_generator_training

    path = run_set_generator_training(set_generator_job(args))
    print(f"set generator written to {path} (add it to {args.codec_from} with reachcast attach-set-generator)")
    return 0
