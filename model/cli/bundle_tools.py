"""``reachcast set-inference``, ``attach-set-generator`` and ``upgrade-checkpoint``: rewrite a bundle by command.

They copy the tensor files byte for byte (``attach-set-generator`` adds one of its own), record themselves in
the manifest's build list and write a new identity hash: the manifest is never edited by hand.
"""

from __future__ import annotations

import argparse
import shlex

from model.cli.help import DefaultsHelpFormatter
from model.cli.settings import add_inference_args, build_step, inference_changes


def add_bundle_tool_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("set-inference", help="change a bundle's serving settings (sampler, guidance, beam...)",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="checkpoint directory (rewritten atomically)")
    p.add_argument("--out", help="write the changed bundle here instead, leaving --checkpoint as it is")
    add_inference_args(p)
    p.set_defaults(func=run_set_inference)

    a = sub.add_parser("attach-set-generator", formatter_class=DefaultsHelpFormatter,
                       help="add a trained set generator to a bundle (train it with train --stage set-generator "
                       "--codec-from the bundle)")
    a.add_argument("--checkpoint", required=True, help="checkpoint directory (rewritten atomically)")
    a.add_argument("--from", dest="sources", required=True, nargs="+", metavar="SOURCE",
                   help="the set-generator checkpoint, trained over this bundle's codec; several (trained alike "
                   "from different seeds) make an ensemble, each draw made by one of them")
    a.add_argument("--out", help="write the changed bundle here instead, leaving --checkpoint as it is")
    add_inference_args(a)
    a.set_defaults(func=run_attach_set_generator)

    u = sub.add_parser("upgrade-checkpoint", help="convert a format-1 bundle to the current format",
                       formatter_class=DefaultsHelpFormatter)
    u.add_argument("src", help="format-1 checkpoint directory")
    u.add_argument("--out", help="write the converted bundle here (default: convert SRC in place)")
    u.add_argument("--built-with", action="append", default=[], metavar="COMMAND",
                   help="a command that built SRC, shell-quoted, in order (format 1 recorded none); repeatable")
    u.add_argument("--train-beam", type=int, default=None,
                   help="beam of the policy's training targets (default: SRC's encode_beam, as format 1 wrote it)")
    u.add_argument("--train-seconds", action="append", default=[], metavar="STAGE=SECONDS",
                   help="replace metrics.train_seconds with these measured stage times; repeatable")
    u.set_defaults(func=run_upgrade)


def run_set_inference(args: argparse.Namespace) -> int:
    from model.bundle import set_inference

    changes = inference_changes(args)
    if not changes:
        raise ValueError("no inference setting given (see reachcast set-inference --help)")
    own = args.out or args.checkpoint
    path = set_inference(args.checkpoint, changes, build_step(args, own), args.out)
    print(f"inference settings {changes} written to {path}")
    return 0


def run_attach_set_generator(args: argparse.Namespace) -> int:
    from model.bundle import attach_set_generator
    from model.engines.registry import KINDS
    from model.set_generator import KIND

    sources = [KINDS[KIND].load(s) for s in args.sources]
    metrics = [{**src.manifest.get("metrics", {}),
                "trained_from": {"checkpoint_sha256": src.identity,
                                 "train_config": src.manifest.get("train_config", {}),
                                 "provenance": src.manifest.get("provenance", {}),
                                 "build": src.manifest.get("build", [])}} for src in sources]
    changes = inference_changes(args)
    own = args.out or args.checkpoint
    path = attach_set_generator(args.checkpoint, [src.networks["model"] for src in sources],
                                [src.codec.state_dict() for src in sources], metrics, changes,
                                build_step(args, own), args.out)
    what = "set generator of " if len(sources) == 1 else f"{len(sources)} set generators (an ensemble) of "
    settings = f"; inference settings {changes}" if changes else ""
    print(f"{what}{', '.join(args.sources)} attached to {path}{settings}")
    return 0


def _seconds(items: list[str]) -> dict[str, float] | None:
    if not items:
        return None
    out = {}
    for item in items:
        stage, sep, value = item.partition("=")
        try:
            out[stage] = float(value)
        except ValueError:
            sep = ""
        if not sep or not stage:
            raise ValueError(f"--train-seconds takes STAGE=SECONDS, got {item!r}")
    return out


def run_upgrade(args: argparse.Namespace) -> int:
    from model.forecaster import load_forecaster
    from model.upgrade import Format1Facts, upgrade_checkpoint

    facts = Format1Facts(tuple(tuple(shlex.split(c)) for c in args.built_with), args.train_beam,
                         _seconds(args.train_seconds))
    own = args.out or args.src
    path = upgrade_checkpoint(args.src, args.out, facts, build_step(args, own))
    fc = load_forecaster(path)  # the converted bundle must load, or the command fails
    print(f"converted to format 2 at {path}; checkpoint_sha256 {fc.info.checkpoint_sha256}")
    return 0
