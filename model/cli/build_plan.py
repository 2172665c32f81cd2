"""The stages ``reachcast build`` runs for a recipe, and what the bundle they build will hold.

Every stage is one command line of a reachcast command, with the recipe's options, writing its own folder
under the work folder; a stage that changes a bundle first copies the bundle of the stage before:

==================  ==========================================================  ====================
stage               command                                                     reads
==================  ==========================================================  ====================
codec               train --stage codec                                         (the data)
policy              train --stage policy                                        codec
reach               brs                                                         policy
set-generator-s<S>  train --stage set-generator --codec-from <work>/codec --seed S  codec
attach              attach-set-generator --from <the members>                   reach (or policy), members
inference           set-inference                                               the stage before
==================  ==========================================================  ====================

The tables a recipe leaves out are stages not run. ``planned_bundle`` says what the built manifest will hold
(configs, train configs, name) through the same functions the commands use, and checks it before any training.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

from model.cli.recipe import Recipe, RecipeError


@dataclass(frozen=True)
class Stage:
    name: str  # also its folder under the work folder
    kind: str  # codec, policy, reach, member, attach, inference
    argv: tuple[str, ...]  # its command line after ``reachcast``
    output: Path  # the bundle or checkpoint it writes
    inputs: tuple[str, ...]  # the stages whose outputs it reads: a rerun of one reruns it
    start_from: str | None = None  # the stage whose bundle it copies to ``output`` first, then changes there


def plan_build(recipe: Recipe, data_dir: str | None, work: Path, quiet: bool) -> list[Stage]:
    """The stages of ``recipe``, in order, writing under ``work``; ``data_dir`` None: synthetic walkers."""
    data = ["--scene", recipe.scene, *(["--data-dir", str(data_dir)] if data_dir is not None else [])]
    progress = ["--quiet"] if quiet else []

    def out(name: str) -> str:
        return str(work / name)

    stages = [
        Stage("codec", "codec", ("train", "--stage", "codec", "--out", out("codec"), *data, *progress, *recipe.train),
              work / "codec", ()),
        Stage("policy", "policy", ("train", "--stage", "policy", "--out", out("policy"), *data, *progress,
                                   *recipe.train), work / "policy", ("codec",), "codec"),
    ]
    if recipe.reach is not None:
        stages.append(Stage("reach", "reach", ("brs", "--checkpoint", out("reach"), *progress, *recipe.reach),
                            work / "reach", ("policy",), "policy"))
    bundle = stages[-1].name  # the stage whose bundle the next one starts from
    members = []
    for seed in recipe.seeds:
        name = f"set-generator-s{seed}"
        members.append(Stage(name, "member", ("train", "--stage", "set-generator", "--codec-from", out("codec"),
                                              "--out", out(name), "--seed", str(seed), *data, *progress,
                                              *recipe.set_generator), work / name, ("codec",)))
    if members:
        stages += members
        stages.append(Stage("attach", "attach", ("attach-set-generator", "--checkpoint", out("attach"), "--from",
                                                 *(str(m.output) for m in members)),
                            work / "attach", (bundle, *(m.name for m in members)), bundle))
        bundle = "attach"
    if recipe.inference is not None:
        stages.append(Stage("inference", "inference", ("set-inference", "--checkpoint", out("inference"),
                                                       *recipe.inference), work / "inference", (bundle,), bundle))
    return stages


def stage_args(stage: Stage, parser: argparse.ArgumentParser) -> argparse.Namespace:
    """The parsed command line of ``stage``, as ``reachcast`` would run it."""
    try:
        args = parser.parse_args(list(stage.argv))
    except SystemExit:  # the recipe's options were checked one by one; together they still must parse
        raise RecipeError(f"stage {stage.name}: reachcast {' '.join(stage.argv)} does not parse (see above)") from None
    args.argv = list(stage.argv)  # recorded in the manifest's build list, as model.cli.main.main sets it
    return args


@dataclass(frozen=True)
class PlannedBundle:
    """What the built bundle's manifest will hold, but for what training measures (metrics, times, dates)."""

    name: str
    configs: dict  # manifest key -> config dataclass (set_generator_members: an int), as the manifest's configs
    train: object  # the TrainConfig of the codec and the policy
    members: tuple  # the FitConfig of each set generator, in order


def planned_bundle(stages: list[Stage], parser: argparse.ArgumentParser) -> PlannedBundle:
    """The bundle ``stages`` build, from the same functions their commands call; ValueError (a recipe value that
    a config refuses) or CheckpointError (settings the bundle cannot serve) before any training."""
    from model.bundle import check_inference, config_of
    from model.checkpoint import read_manifest
    from model.cli.brs import reach_config
    from model.cli.main import train_job
    from model.cli.set_generator_stage import set_generator_job
    from model.cli.settings import inference_changes
    from model.config import InferenceConfig, ReachConfig
    from model.set_generator_train import set_generator_config
    from model.train import bundle_name, job_configs

    by_kind = {}
    for stage in stages:
        by_kind.setdefault(stage.kind, []).append(stage_args(stage, parser))
    job = train_job(by_kind["codec"][0])
    dc, cc, pc = job_configs(job)
    configs: dict = {"data": dc, "codec": cc, "policy": pc}
    inference = InferenceConfig(**job.inference_changes)
    members = [set_generator_job(args) for args in by_kind.get("member", [])]
    for args in by_kind.get("reach", []):
        configs["reach"] = reach_config(args) if not args.copy_from else \
            config_of(read_manifest(args.copy_from), "reach", ReachConfig, args.copy_from)
    if members:
        configs["set_generator"] = set_generator_config(members[0].model, dc, cc.chunk_steps)
        if len(members) > 1:
            configs["set_generator_members"] = len(members)
    for kind in ("reach", "attach", "inference"):  # the commands that change the inference settings, in order
        for args in by_kind.get(kind, []):
            inference = dataclasses.replace(inference, **inference_changes(args))
    check_inference(inference, pc, "the recipe's bundle")
    if inference.default_engine == "set" and not members:
        raise RecipeError("the recipe's [inference] default-engine 'set' needs a set generator: a [set-generator] "
                          "table")
    configs["inference"] = inference
    provenance = {"source": "eth_ucy", "scene": job.scene} if job.data_dir is not None else {"source": "synthetic"}
    return PlannedBundle(bundle_name(provenance), configs, job.train, tuple(m.train for m in members))
