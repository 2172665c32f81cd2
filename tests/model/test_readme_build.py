"""The README's build commands ask for exactly the configs the shipped manifest holds.

Training on ETH/UCY takes half an hour, so this parses the README's commands with the real ``reachcast``
parser and compares what they would write (every config, the train config, the inference config, the name)
with the shipped manifest; the trained numbers, timings and build list are what a rebuild changes.
"""

import dataclasses
import json
import re
import shlex
from pathlib import Path

from model.baselines.cli import baseline_job
from model.baselines.train import BaselineTrainConfig, set_generator_config
from model.cli.main import build_parser, train_job
from model.cli.settings import inference_changes
from model.config import DATA_ADDED_KEYS, INFERENCE_ADDED_KEYS, InferenceConfig, ReachConfig, TrainConfig, to_dict
from model.forecaster import DEFAULT_CHECKPOINT
from model.train import bundle_name, job_configs

README = Path(__file__).resolve().parents[2] / "README.md"


def _build_commands() -> list[list[str]]:
    text = README.read_text()
    section = text[text.index("## The shipped checkpoint"):]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    commands = [shlex.split(line, comments=True) for line in block.splitlines()]
    return [c[1:] for c in commands if c and c[0] == "reachcast"]


def _as_json(value):
    return json.loads(json.dumps(value))  # tuples become lists, as in the manifest


def test_readme_build_commands_reproduce_the_shipped_manifest():
    commands = _build_commands()
    names = [c[0] for c in commands]
    assert names[:2] == ["train", "brs"] and names[-1] == "attach-set-generator"
    first_set = names.index("train-baseline")
    assert all(n == "set-inference" for n in names[2:first_set])  # settings chosen after training (on val)
    assert all(n == "train-baseline" for n in names[first_set:-1])  # the set generators (ensemble members)
    parser = build_parser()
    train_args, brs_args, *rest = (parser.parse_args(c) for c in commands)
    settings, set_args, attach_args = rest[:first_set - 2], rest[first_set - 2:-1], rest[-1]
    train_args.argv = commands[0]
    for args, command in zip(set_args, commands[first_set:-1]):
        args.argv = command
    job = train_job(train_args)
    dc, cc, pc = job_configs(job)
    inference = dataclasses.replace(InferenceConfig(**job.inference_changes), **inference_changes(brs_args))
    for step in settings + [attach_args]:
        inference = dataclasses.replace(inference, **inference_changes(step))
    reach = dataclasses.replace(ReachConfig(), v_max=tuple(sorted(brs_args.v_max)))
    shipped = json.loads((DEFAULT_CHECKPOINT / "manifest.json").read_text())
    # The set generators are trained over the bundle the first commands build, and attached to it in order.
    set_jobs = [baseline_job(a) for a in set_args]
    assert all(j.kind == "set-generator" and Path(a.codec_from) == Path(train_args.out)
               for j, a in zip(set_jobs, set_args))
    assert Path(attach_args.checkpoint) == Path(train_args.out)
    assert [Path(s) for s in attach_args.sources] == [Path(a.out) for a in set_args]
    set_cfgs = [set_generator_config(j.set_generator, dc, cc.chunk_steps) for j in set_jobs]
    assert all(c == set_cfgs[0] for c in set_cfgs)  # members share one config
    configs = {"data": dc, "codec": cc, "policy": pc, "reach": reach, "inference": inference,
               "set_generator": set_cfgs[0]}
    expected = _as_json({k: to_dict(v) for k, v in configs.items()})
    if len(set_jobs) > 1:
        expected["set_generator_members"] = len(set_jobs)
    # Inference and data keys added after the shipped build read as what the bundle did (model.bundle.config_of).
    read = dict(shipped["configs"], inference={**INFERENCE_ADDED_KEYS, **shipped["configs"]["inference"]},
                data={**DATA_ADDED_KEYS, **shipped["configs"]["data"]})
    assert read == expected
    record = shipped["metrics"]["set_generator"]
    members = record["members"] if len(set_jobs) > 1 else [record]
    assert len(members) == len(set_jobs)
    for member, set_job in zip(members, set_jobs):
        trained_from = member["trained_from"]
        set_train = _as_json(to_dict(set_job.train))  # options added after the build: absent there, at defaults
        set_added = {k: v for k, v in set_train.items() if k not in trained_from["train_config"]}
        assert set_added == {k: v for k, v in _as_json(to_dict(BaselineTrainConfig())).items() if k in set_added}
        assert trained_from["train_config"] == {k: v for k, v in set_train.items() if k not in set_added}
        assert trained_from["provenance"]["scene"] == set_job.scene == train_args.scene
    train = _as_json(to_dict(job.train))
    # Recipe options added after the shipped build are absent from its manifest; their defaults are the recipe
    # that built it, so the README's command must leave them there.
    added = {k: v for k, v in train.items() if k not in shipped["train_config"]}
    assert added == {k: v for k, v in _as_json(to_dict(TrainConfig())).items() if k in added}
    assert shipped["train_config"] == {k: v for k, v in train.items() if k not in added}
    assert job.stage == "all" and job.data_dir is not None
    assert shipped["name"] == bundle_name({"source": "eth_ucy", "scene": job.scene})
    assert shipped["provenance"]["scene"] == job.scene


def test_readme_train_times_are_the_manifest_train_seconds():
    # /v1/model reports metrics.train_seconds; the README quotes the same numbers.
    text = " ".join(README.read_text().split())
    metrics = json.loads((DEFAULT_CHECKPOINT / "manifest.json").read_text())["metrics"]
    seconds = metrics["train_seconds"]
    quoted = re.search(r"codec ([\d.]+) s, policy ([\d.]+) s .*?reachable sets ([\d.]+) s", text)
    assert quoted is not None
    assert [float(q) for q in quoted.groups()] == [seconds["codec"], seconds["policy"], seconds["reach"]]
    quoted = re.search(r"set generator ([\d.]+) s", text)
    assert quoted is not None and float(quoted.group(1)) == metrics["set_generator"]["train_seconds"]
