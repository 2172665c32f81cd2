"""``reachcast build``: a real build of a tiny recipe on synthetic walkers (a few batches per stage), its rerun,
a changed recipe, and the refusal of bad recipes, each naming the key."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from model.checkpoint import read_manifest
from model.cli.build_plan import plan_build, planned_bundle
from model.cli.main import build_parser, main
from model.cli.recipe import load_recipe
from model.config import to_dict
from model.forecaster import Forecaster, SceneRequest

TRAIN = """
[train]
codec-epochs = 2
policy-epochs = 1
max-batches = 3
batch-size = 32
d-model = 32
synthetic-recordings = 2
future-steps = 12
val-stride = 4
threads = 1
"""
REACH = """
[reach]
v-max = [1.0]
nx = 11
nv = 5
ntheta = 8
n-v0 = 2
"""
REST = """
[set-generator]
seeds = [0, 1]
set-epochs = 1
max-batches = 2
batch-size = 32
set-d-model = 16
set-hidden = 24
set-draws = 4
synthetic-recordings = 2
threads = 1

[inference]
steps = 2
default-engine = "set"
set-mirror = true
encode-beam = 2
"""
STAGES = ["codec", "policy", "reach", "set-generator-s0", "set-generator-s1", "attach", "inference"]


def _lines(capsys) -> dict[str, str]:
    """Each stage's last line: starting / skipped / done ..."""
    out = {}
    for line in capsys.readouterr().out.splitlines():
        if line.startswith("[") and "] " in line:
            name, _, what = line.split("] ", 1)[1].partition(": ")
            out[name] = what
    return out


def _as_json(value):
    return json.loads(json.dumps(value))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A bundle built from the tiny recipe: (recipe, bundle, work folder)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("build")
    recipe = root / "tiny.toml"
    recipe.write_text(TRAIN + REACH + REST)
    out = root / "bundle"
    assert main(["build", "--recipe", str(recipe), "--out", str(out), "--quiet"]) == 0
    return recipe, out, root / "bundle.build"


def test_a_build_writes_the_bundle_its_recipe_plans_and_it_forecasts(built, capsys):
    recipe, out, work = built
    parser = build_parser()
    planned = planned_bundle(plan_build(load_recipe(recipe, parser), None, work, True), parser)
    m = read_manifest(out)
    assert m["configs"] == _as_json({k: v if isinstance(v, int) else to_dict(v) for k, v in planned.configs.items()})
    assert m["train_config"] == _as_json(to_dict(planned.train)) and m["name"] == planned.name
    assert [r["trained_from"]["train_config"] for r in m["metrics"]["set_generator"]["members"]] == \
        _as_json([to_dict(t) for t in planned.members])
    # The build list: each stage as the command line that redoes it on the bundle.
    assert [s["argv"][1:4] for s in m["build"]] == [["train", "--stage", "codec"], ["train", "--stage", "policy"],
                                                    ["brs", "--checkpoint", "<bundle>"],
                                                    ["attach-set-generator", "--checkpoint", "<bundle>"],
                                                    ["set-inference", "--checkpoint", "<bundle>"]]
    fc = Forecaster.load(out)
    assert fc.info.default_engine == "set" and len(fc.set_generators) == 2
    history = 0.4 * np.arange(8)[:, None] * np.array([1.0, 0.2])
    for engine, scale in ((None, 0.0), ("policy", 1.0)):
        result = fc.forecast([SceneRequest([history, history + [1.0, 0.0]], 3, 2, scale, 7, engine=engine)])[0]
        assert result.trajectories.shape == (2, 3, 8, 2) and np.isfinite(result.trajectories).all()
        assert result.feasibility is not None


def test_the_build_splits_codec_and_policy_as_one_train_command_does(built, tmp_path):
    recipe, _, work = built
    argv = ["train", "--out", str(tmp_path / "all"), "--quiet", *load_recipe(recipe, build_parser()).train]
    assert main(argv) == 0
    whole, staged = load_file(tmp_path / "all" / "weights.safetensors"), load_file(work / "policy" /
                                                                                   "weights.safetensors")
    assert whole.keys() == staged.keys() and all(torch.equal(whole[k], staged[k]) for k in whole)


def test_a_rerun_skips_every_stage_and_a_changed_table_reruns_what_reads_it(built, capsys):
    recipe, out, work = built
    identity = read_manifest(out)["bundle_sha256"]
    assert main(["build", "--recipe", str(recipe), "--out", str(out), "--quiet"]) == 0
    lines = _lines(capsys)
    assert list(lines) == STAGES and all(line.startswith("skipped") for line in lines.values())
    assert read_manifest(out)["bundle_sha256"] == identity
    changed = recipe.with_name("changed.toml")
    changed.write_text(TRAIN + REACH.replace("nv = 5", "nv = 3") + REST)
    assert main(["build", "--recipe", str(changed), "--out", str(out), "--quiet", "--dry-run"]) == 0
    planned = _lines(capsys)
    assert main(["build", "--recipe", str(changed), "--out", str(out), "--quiet"]) == 0
    lines = _lines(capsys)
    rerun = ["reach", "attach", "inference"]  # the members read the codec only
    assert [n for n, line in lines.items() if line.startswith("done in")] == rerun
    assert [n for n, line in planned.items() if line.startswith("would run")] == rerun
    assert all(lines[n].startswith("skipped") for n in STAGES if n not in rerun)
    assert read_manifest(out)["configs"]["reach"]["nv"] == 3 and read_manifest(out)["bundle_sha256"] != identity


@pytest.mark.parametrize("text, message", [
    (TRAIN.replace("codec-epochs", "codec-epoch"), r"\[train\] codec-epoch: unknown key; reachcast train has no "
                                                   r"option --codec-epoch \(did you mean codec-epochs\?\)"),
    (TRAIN.replace("codec-epochs = 2", "codec-epochs = 'two'"), r"\[train\] codec-epochs = 'two': expected an integer"),
    (TRAIN.replace("codec-epochs = 2", "codec-epochs = 2.5"), r"\[train\] codec-epochs = 2.5: expected an integer"),
    (TRAIN.replace("codec-epochs = 2", "codec_epochs = 2"), r"did you mean codec-epochs"),
    (TRAIN + "steps = 2\n", r"\[train\] steps: an inference setting; it belongs in \[inference\]"),
    (TRAIN + "out = 'x'\n", r"\[train\] out: given by reachcast build"),
    (TRAIN + "context-sectors = -1\n", r"\[train\] context-sectors = -1: must be >= 0"),
    (TRAIN + "denoiser = 'rnn'\n", r"\[train\] denoiser = 'rnn': must be one of \['transformer', 'mlp'\]"),
    (TRAIN + REACH.replace("[1.0]", "1.0"), r"\[reach\] v-max = 1.0: expected a list of numbers"),
    (TRAIN + REACH.replace("nx = 11", "tube = 'no'"), r"\[reach\] tube = 'no': expected true or false"),
    (TRAIN + REST.replace("seeds = [0, 1]", "seeds = [1, 1]"), r"\[set-generator\] seeds = \[1, 1\]: the members"),
    (TRAIN + REST.replace("set-epochs = 1", "codec-epochs = 1"), r"\[set-generator\] codec-epochs: not read by"),
    (TRAIN + REST.replace("set-draws = 4", "set-draws = 0"), r"draws must be >= 1"),
    (TRAIN + REST.replace("default-engine = \"set\"", "default-engine = \"gan\""),
     r"\[inference\] default-engine = 'gan': must be"),
    (TRAIN + "[inference]\ndefault-engine = 'set'\n", r"default-engine 'set' needs a set generator"),
    (TRAIN + "[inference]\nsteps = 40\n", r"steps must be in \[1, 10\]"),
    ("scene = 3\n" + TRAIN, r"scene = 3: expected a string"),
    ("[trian]\n", r"unknown key 'trian' \(did you mean train\?\)"),
    ("[train\n", r"is not valid TOML"),
])
def test_a_bad_recipe_is_refused_before_any_work_and_names_its_key(tmp_path, capsys, text, message):
    import re

    recipe = tmp_path / "bad.toml"
    recipe.write_text(text)
    assert main(["build", "--recipe", str(recipe), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("reachcast build: error: ") and re.search(message, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_build_refuses_to_replace_a_folder_that_is_not_a_bundle(tmp_path, capsys):
    recipe = tmp_path / "r.toml"
    recipe.write_text(TRAIN)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "notes.txt").write_text("mine")
    assert main(["build", "--recipe", str(recipe), "--out", str(tmp_path / "b")]) == 2
    assert "exists and is not a bundle" in capsys.readouterr().err
    assert main(["build", "--recipe", str(recipe), "--out", str(tmp_path / "c"), "--work", str(tmp_path / "c" / "w")
                 ]) == 2
    assert "must be apart" in capsys.readouterr().err
    assert not Path(tmp_path / "c").exists() and (tmp_path / "b" / "notes.txt").read_text() == "mine"
