"""recipes/default.toml asks for exactly the bundle that ships (model/weights/default).

Training on ETH/UCY takes most of an hour, so this reads the recipe with the real ``reachcast`` parser, plans its
stages as ``reachcast build`` would, and compares what they would write (every config, the train config, the
inference config, the set generators' configs and train configs and their count, the name) with the shipped
manifest; the trained numbers, timings and build list are what a rebuild changes. ``test_build.py`` checks
on tiny data that a real build writes what ``planned_bundle`` says.
"""

import dataclasses
import json
from pathlib import Path

from model.bundle import config_of
from model.cli.build_plan import plan_build, planned_bundle
from model.cli.main import build_parser
from model.cli.recipe import load_recipe
from model.config import to_dict
from model.fitting import FIT_ADDED_KEYS
from model.forecaster import DEFAULT_CHECKPOINT
from model.train import read_train_config

RECIPE = Path(__file__).resolve().parents[2] / "recipes" / "default.toml"
# FitConfig keys added after the shipped members were trained, and the value that is what their training did.


def _as_json(value):
    return json.loads(json.dumps(value))  # tuples become lists, as in the manifest


def _planned(tmp_path):
    parser = build_parser()
    stages = plan_build(load_recipe(RECIPE, parser), "path/to/eth_ucy", tmp_path / "work", quiet=True)
    return stages, planned_bundle(stages, parser)


def test_the_default_recipe_builds_the_shipped_manifest(tmp_path):
    _, planned = _planned(tmp_path)
    shipped = json.loads((DEFAULT_CHECKPOINT / "manifest.json").read_text())
    expected = _as_json({k: v if isinstance(v, int) else to_dict(v) for k, v in planned.configs.items()})
    # Each config read as the bundle loads it: keys added after the shipped build read as what the bundle did.
    read = {k: to_dict(config_of(shipped, k, type(v), DEFAULT_CHECKPOINT)) if dataclasses.is_dataclass(v) else
            shipped["configs"][k] for k, v in planned.configs.items()}
    assert set(shipped["configs"]) == set(expected)
    assert _as_json(read) == expected
    assert read_train_config(shipped["train_config"]) == planned.train
    assert shipped["name"] == planned.name and shipped["provenance"]["scene"] == "all"
    record = shipped["metrics"]["set_generator"]
    members = record["members"] if len(planned.members) > 1 else [record]
    assert len(members) == len(planned.members) == shipped["configs"]["set_generator_members"]
    for member, train in zip(members, planned.members):
        trained_from = member["trained_from"]
        assert {**FIT_ADDED_KEYS, **trained_from["train_config"]} == _as_json(to_dict(train))
        assert trained_from["provenance"]["scene"] == "all"


def test_the_default_recipe_runs_the_shipped_build_as_stages(tmp_path):
    stages, _ = _planned(tmp_path)
    assert [s.name for s in stages] == ["codec", "policy", "reach", "set-generator-s0", "set-generator-s1", "attach",
                                        "inference"]
    commands = {s.name: s.argv[:3] for s in stages}
    assert commands["codec"] == ("train", "--stage", "codec") and commands["reach"][0] == "brs"
    assert commands["set-generator-s1"] == ("train", "--stage", "set-generator")  # not train-baseline
    seeds = [s.argv[s.argv.index("--seed") + 1] for s in stages if s.kind == "member"]
    assert seeds == ["0", "1"]
