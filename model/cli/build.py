"""``reachcast build --recipe FILE --out DIR [--data-dir D]``: a bundle from a recipe, stage by stage, resumable.

The stages (``model.cli.build_plan``) run in order, each a call of its own command's function with the recipe's
options, so each is recorded in the bundle's build list as the command line that would redo it. Every stage
writes its own folder in the work folder (``--work``, default ``DIR.build``), kept after the build with
``build-state.json``: each finished stage's settings key (its full parsed options and the identities of the
outputs it read) and the identity of what it wrote. A rerun skips a stage whose key and output are unchanged,
so a changed recipe reruns from the first stage it changes, with the stages that read that one. The last
stage's bundle is then copied to ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import shlex
import time
from pathlib import Path

from model.cli.help import DefaultsHelpFormatter

STATE_FILE = "build-state.json"
NOT_SETTINGS = ("func", "argv", "quiet")  # parsed options that change nothing a stage writes


def add_build_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("build", help="build a bundle from a recipe file, resumably (recipes/default.toml: the shipped "
                       "bundle)", formatter_class=DefaultsHelpFormatter)
    p.add_argument("--recipe", required=True, help="the recipe (TOML): each stage's command options")
    p.add_argument("--data-dir", help="ETH/UCY root (<scene>/<split>/*.txt, as reachcast data eth-ucy writes it); "
                   "omit for synthetic walkers")
    p.add_argument("--out", required=True, help="the bundle to write (replaced if it is one)")
    p.add_argument("--work", help="folder of the stages' outputs and the build state, kept for a rerun "
                   "(default: OUT.build beside OUT)")
    p.add_argument("--dry-run", action="store_true", help="print the stages and which of them a run would skip")
    p.add_argument("--quiet", action="store_true", help="no progress bars (the lines of the stages stay)")
    p.set_defaults(func=run_build)


class BuildState:
    """``build-state.json`` of a work folder: for each finished stage, its settings key and output identity."""

    def __init__(self, path: Path):
        self.path = path
        self.stages: dict[str, dict] = {}
        if path.is_file():
            try:
                self.stages = dict(json.loads(path.read_text(encoding="utf-8"))["stages"])
            except (ValueError, KeyError, TypeError):
                print(f"build: {path} is unreadable; every stage runs again", flush=True)

    def finished(self, name: str, key: str, output: Path) -> str | None:
        """The identity of stage ``name``'s output when it finished with ``key`` and the output is still that."""
        from model.checkpoint import IDENTITY, CheckpointError, read_manifest

        record = self.stages.get(name)
        if not isinstance(record, dict) or record.get("key") != key:
            return None
        try:
            identity = read_manifest(output)[IDENTITY]
        except CheckpointError:  # gone, or changed since
            return None
        return identity if identity == record.get("bundle_sha256") else None

    def record(self, name: str, key: str, identity: str, argv: tuple[str, ...], seconds: float) -> None:
        """Record stage ``name`` as finished, atomically (an interrupted write leaves the previous state)."""
        self.stages[name] = {"key": key, "bundle_sha256": identity, "argv": list(argv), "seconds": seconds,
                             "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        tmp.write_text(json.dumps({"stages": self.stages}, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, self.path)


def settings_key(name: str, args: argparse.Namespace, inputs: dict[str, str], work: Path) -> str:
    """A stage's settings key: every parsed option (defaults included) and the identities of its inputs; the work
    folder's own path is left out, so that a moved work folder still resumes."""
    settings = {k: v for k, v in vars(args).items() if k not in NOT_SETTINGS}
    text = json.dumps({"stage": name, "settings": settings, "inputs": inputs}, sort_keys=True, default=str)
    return hashlib.sha256(text.replace(str(work), "<work>").encode()).hexdigest()


def _check_paths(out: Path, work: Path) -> None:
    from model.checkpoint import MANIFEST

    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MANIFEST).is_file())):
        raise ValueError(f"--out {out} exists and is not a bundle; refusing to replace it")
    o, w = out.resolve(), work.resolve()
    if o == w or o in w.parents or w in o.parents:
        raise ValueError(f"--work {work} and --out {out} must be apart (the bundle at --out is replaced)")


def _run_stage(stage, args: argparse.Namespace, work: Path) -> str:
    """Run ``stage`` (copying the bundle it starts from first); the identity of what it wrote."""
    import torch

    from model.checkpoint import IDENTITY, read_manifest, rewrite_bundle

    if stage.start_from is not None:
        source = work / stage.start_from
        rewrite_bundle(source, read_manifest(source), stage.output)  # a verified copy
    threads = torch.get_num_threads()
    try:
        args.func(args)
    except (FileNotFoundError, ValueError, RuntimeError) as err:
        raise RuntimeError(f"stage {stage.name} (reachcast {shlex.join(stage.argv[:3])} ...): {err}") from err
    finally:
        torch.set_num_threads(threads)  # a stage's --threads is its own
    return read_manifest(stage.output)[IDENTITY]


def _publish(source: Path, out: Path, identity: str) -> bool:
    """Copy the bundle ``source`` to ``out`` unless it already is that bundle; whether it copied."""
    from model.checkpoint import IDENTITY, CheckpointError, read_manifest, rewrite_bundle

    try:
        if read_manifest(out)[IDENTITY] == identity:
            return False
    except CheckpointError:
        pass
    rewrite_bundle(source, read_manifest(source), out)
    return True


def run_build(args: argparse.Namespace) -> int:
    from model.cli.build_plan import plan_build, planned_bundle, stage_args
    from model.cli.main import build_parser
    from model.cli.recipe import load_recipe

    parser = build_parser()
    recipe = load_recipe(args.recipe, parser)
    out = Path(args.out)
    work = Path(args.work) if args.work else out.with_name(out.name + ".build")
    _check_paths(out, work)
    stages = plan_build(recipe, args.data_dir, work, args.quiet)
    planned_bundle(stages, parser)  # a value the configs refuse fails now, not after an hour of training
    state, identities = BuildState(work / STATE_FILE), {}
    print(f"build: {len(stages)} stages of recipe {recipe.path}, in {work}", flush=True)
    for i, stage in enumerate(stages, 1):
        tag, stage_options = f"[{i}/{len(stages)}] {stage.name}", stage_args(stage, parser)
        if any(name not in identities for name in stage.inputs):  # only in a dry run: an input has not run yet
            print(f"{tag}: would run, after {', '.join(n for n in stage.inputs if n not in identities)}", flush=True)
            continue
        key = settings_key(stage.name, stage_options, {n: identities[n] for n in stage.inputs}, work)
        done = state.finished(stage.name, key, stage.output)
        if done is not None:
            identities[stage.name] = done
            print(f"{tag}: skipped (finished before with the same settings and inputs)", flush=True)
            continue
        if args.dry_run:
            print(f"{tag}: would run: reachcast {shlex.join(stage.argv)}", flush=True)
            continue
        print(f"{tag}: starting: reachcast {shlex.join(stage.argv)}", flush=True)
        t0 = time.time()
        identities[stage.name] = _run_stage(stage, stage_options, work)
        seconds = round(time.time() - t0, 1)
        state.record(stage.name, key, identities[stage.name], stage.argv, seconds)
        print(f"{tag}: done in {seconds:.0f} s", flush=True)
    if args.dry_run:
        return 0
    copied = _publish(stages[-1].output, out, identities[stages[-1].name])
    print(f"bundle {'written to' if copied else 'already at'} {out} (the stages' outputs stay in {work}: a rerun "
          "skips the finished ones)", flush=True)
    return 0
