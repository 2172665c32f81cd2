"""``reachcast brs``: compute the backward reachable sets and add them to a checkpoint bundle."""

from __future__ import annotations

import argparse
import time

from model.cli.arg_types import non_negative_float, parse_bool, positive_float, positive_int
from model.cli.help import DefaultsHelpFormatter
from model.cli.settings import add_inference_args, build_step, inference_changes

# What the grid flags say; every ReachConfig field has one (v_max: one set of grids per speed).
HELP = {
    "v_max": "maximum speeds, m/s, one set of grids each",
    "a_max": "bound on the acceleration |dv/dt|, m/s^2",
    "omega_max": "bound on the turn rate |dtheta/dt|, rad/s",
    "nx": "grid points along x and y (odd)",
    "nv": "grid points along speed",
    "ntheta": "grid points along heading (even)",
    "n_v0": "target-speed bins per set",
    "target_radius": "meters around the target position",
    "substeps": "solver steps per time step",
    "tube": "reach within the time, not exactly at it",
    "softness": "epsilon of the soft indicator sigmoid(-V / eps), meters",
}


def add_reach_args(p: argparse.ArgumentParser) -> None:
    """One ``--flag`` per ``ReachConfig`` field, defaulting to its value there."""
    import dataclasses
    import typing

    from model.config import ReachConfig

    g = p.add_argument_group("reachable sets (the solver's grids and dynamics)")
    default, hints = ReachConfig(), typing.get_type_hints(ReachConfig)
    for f in dataclasses.fields(ReachConfig):
        flag, text, value = "--" + f.name.replace("_", "-"), HELP.get(f.name, f.name.replace("_", " ")), \
            getattr(default, f.name)
        if f.name == "v_max":
            g.add_argument(flag, type=positive_float, nargs="+", default=list(value), help=text)
        elif hints[f.name] is bool:
            g.add_argument(flag, type=parse_bool, default=value, metavar="BOOL", help=text)
        else:  # a margin or tolerance of 0 is allowed; none is negative
            g.add_argument(flag, type=positive_int if hints[f.name] is int else non_negative_float, default=value,
                           help=text)


def reach_config(args: argparse.Namespace):
    """The ``ReachConfig`` a ``reachcast brs`` command line asks for (its speeds in ascending order)."""
    import dataclasses

    from model.config import ReachConfig

    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(ReachConfig)}
    return ReachConfig(**dict(values, v_max=tuple(sorted(values["v_max"]))))


def add_brs_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("brs", help="compute the backward reachable sets into a checkpoint bundle",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="checkpoint directory to extend (rewritten atomically)")
    p.add_argument("--copy-from", help="reuse the reachable sets of this other bundle instead of solving them")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_reach_args(p)
    add_inference_args(p)
    p.set_defaults(func=run_brs)


def run_brs(args: argparse.Namespace) -> int:
    import dataclasses

    from model.bundle import add_reach, load_model
    from model.reach.solver import build_cache

    step = build_step(args, args.checkpoint)
    changes = inference_changes(args)
    loaded = load_model(args.checkpoint)
    cfg = reach_config(args)
    solve_seconds = None
    if args.copy_from:
        source = load_model(args.copy_from)
        if source.reach_tensors is None or abs(source.data_cfg.dt - loaded.data_cfg.dt) > 1e-9:
            raise ValueError(f"{args.copy_from} has no reachable sets for dt={loaded.data_cfg.dt}")
        cfg, cache = source.reach_cfg, {k: v.numpy() for k, v in source.reach_tensors.items()}
    else:
        dataclasses.replace(loaded.inference, **changes)  # a bad setting fails before minutes of solving
        t0 = time.time()
        cache = build_cache(cfg, loaded.data_cfg.dt, loaded.codec.cfg.chunk_steps, progress=not args.quiet)
        solve_seconds = round(time.time() - t0, 1)
    path = add_reach(args.checkpoint, cfg, cache, changes, step, solve_seconds)
    took = f"built in {solve_seconds:.0f} s" if solve_seconds is not None else f"copied from {args.copy_from}"
    print(f"reachable sets for v_max={list(cfg.v_max)} {took}, written to {path}")
    return 0
