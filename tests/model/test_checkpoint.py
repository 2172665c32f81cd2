"""Checkpoint bundles: save and load, the identity hash, refusals, permissions, set-inference, format 1."""

import json
import shlex
import shutil
import stat

import numpy as np
import pytest
import torch

from model.bundle import load_model, save_model, set_inference
from model.checkpoint import FORMAT_VERSION, CheckpointError, identity_of, sha256_file
from model.cli.main import main
from model.config import InferenceConfig
from model.forecaster import Forecaster, SceneRequest

FORMAT1_MANIFEST = "tests/model/data/shipped_format1_manifest.json"  # a real format-1 manifest: its key layout


@pytest.fixture
def copy_ckpt(tiny_checkpoint, tmp_path):
    dst = tmp_path / "ckpt"
    shutil.copytree(tiny_checkpoint, dst)
    return dst


def _forecast(fc):
    hist = [np.cumsum(np.full((8, 2), 0.3), 0)]
    return fc.forecast([SceneRequest(hist, 5, 2, 0.0, 3)])[0]


def _manifest(path):
    return json.loads((path / "manifest.json").read_text())


def _write_sealed(path, manifest):
    """Write a manifest with a matching identity hash, so that a later check is the one that speaks."""
    (path / "manifest.json").write_text(json.dumps(dict(manifest, bundle_sha256=identity_of(manifest))))


def test_save_then_load_gives_identical_weights_and_outputs(tiny_checkpoint, tmp_path):
    first = load_model(tiny_checkpoint)
    info = {k: v for k, v in first.manifest.items() if k not in ("configs", "files", "format_version", "normalizer")}
    inference = InferenceConfig(encode_beam=3, sampler="ddim", steps=4)
    path = save_model(tmp_path / "saved", first.data_cfg, first.codec, first.policy, info, inference)
    again = load_model(path)
    assert again.inference == inference and again.data_cfg == first.data_cfg
    for a, b in ((first.codec, again.codec), (first.policy, again.policy)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    fa = Forecaster.load(tiny_checkpoint, sampler="ddim", steps=4)  # the same sampler as the saved bundle's
    fb = Forecaster.load(path)
    a, b = _forecast(fa), _forecast(fb)
    np.testing.assert_array_equal(a.tokens, b.tokens)
    np.testing.assert_array_equal(a.trajectories, b.trajectories)


def test_manifest_carries_configs_stats_provenance_hashes_and_build(tiny_checkpoint):
    m = _manifest(tiny_checkpoint)
    assert {"data", "codec", "policy", "inference"} <= set(m["configs"])
    assert m["format_version"] == FORMAT_VERSION == 2
    assert m["files"]["weights.safetensors"]["sha256"] == sha256_file(tiny_checkpoint / "weights.safetensors")
    assert m["bundle_sha256"] == identity_of(m) and len(m["bundle_sha256"]) == 64
    assert m["provenance"]["source"] == "synthetic" and "normalizer" in m and "metrics" in m
    assert Forecaster.load(tiny_checkpoint).info.checkpoint_sha256 == m["bundle_sha256"]


def test_bundle_files_get_ordinary_permissions(tiny_checkpoint):
    import os

    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(tiny_checkpoint.stat().st_mode) == 0o777 & ~umask
    for item in tiny_checkpoint.iterdir():
        assert stat.S_IMODE(item.stat().st_mode) == 0o666 & ~umask, item.name


def test_identity_covers_the_manifest_not_only_the_weights(copy_ckpt, tmp_path):
    before = _manifest(copy_ckpt)
    weights = (copy_ckpt / "weights.safetensors").read_bytes()
    assert main(["set-inference", "--checkpoint", str(copy_ckpt), "--sampler", "ddim", "--steps", "3"]) == 0
    after = _manifest(copy_ckpt)
    assert (copy_ckpt / "weights.safetensors").read_bytes() == weights  # copied byte for byte
    assert after["files"] == before["files"] and after["bundle_sha256"] != before["bundle_sha256"]
    assert after["configs"]["inference"]["sampler"] == "ddim" and after["configs"]["inference"]["steps"] == 3
    assert after["build"][-1]["argv"] == ["reachcast", "set-inference", "--checkpoint", "<bundle>",
                                          "--sampler", "ddim", "--steps", "3"]
    assert Forecaster.load(copy_ckpt).info.checkpoint_sha256 == after["bundle_sha256"]


def test_set_inference_refuses_bad_settings_and_keeps_the_bundle(copy_ckpt, capsys):
    before = (copy_ckpt / "manifest.json").read_bytes()
    assert main(["set-inference", "--checkpoint", str(copy_ckpt), "--default-tokens", "99"]) == 2
    assert "default_tokens must be <= max_tokens" in capsys.readouterr().err
    assert main(["set-inference", "--checkpoint", str(copy_ckpt), "--sampler", "ddim"]) == 2
    assert "steps must be >= 1 with sampler 'ddim'" in capsys.readouterr().err
    assert main(["set-inference", "--checkpoint", str(copy_ckpt)]) == 2
    assert "no inference setting given" in capsys.readouterr().err
    assert (copy_ckpt / "manifest.json").read_bytes() == before


def test_a_hand_edited_manifest_is_refused(copy_ckpt):
    m = _manifest(copy_ckpt)
    m["configs"]["inference"]["encode_beam"] = 7
    (copy_ckpt / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CheckpointError, match="does not match its bundle_sha256.*reachcast set-inference"):
        Forecaster.load(copy_ckpt)


def test_reformatting_the_manifest_keeps_its_identity(copy_ckpt):
    # The identity is of the manifest's content (canonical JSON), not of its whitespace.
    m = _manifest(copy_ckpt)
    (copy_ckpt / "manifest.json").write_text(json.dumps(m, indent=None))
    assert Forecaster.load(copy_ckpt).checkpoint_sha256 == m["bundle_sha256"]


def test_corrupted_weights_are_refused(copy_ckpt):
    path = copy_ckpt / "weights.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        Forecaster.load(copy_ckpt)


def test_truncated_weights_are_refused(copy_ckpt):
    path = copy_ckpt / "weights.safetensors"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="truncated"):
        Forecaster.load(copy_ckpt)


@pytest.mark.parametrize("edit, needle", [
    (lambda m: m.update(format_version=99), "format version 99"),
    (lambda m: m["configs"]["codec"].update(code_dim=7), "do not match"),
    (lambda m: m["configs"]["codec"].update(bogus=1), "unknown config keys"),
    (lambda m: m["configs"]["codec"].pop("beta"), r"missing config keys \['beta'\]"),
    (lambda m: m["configs"]["inference"].pop("encode_beam"), r"missing config keys \['encode_beam'\]"),
    (lambda m: m["configs"].pop("inference"), "bad or missing config 'inference'"),
    (lambda m: m["configs"]["inference"].update(sampler="euler"), "sampler must be one of"),
])
def test_mismatched_manifest_is_refused(copy_ckpt, edit, needle):
    m = _manifest(copy_ckpt)
    edit(m)
    _write_sealed(copy_ckpt, m)
    with pytest.raises(CheckpointError, match=needle):
        Forecaster.load(copy_ckpt)


def test_missing_and_garbage_checkpoints_are_refused(copy_ckpt, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        Forecaster.load(tmp_path / "nope")
    (copy_ckpt / "manifest.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        Forecaster.load(copy_ckpt)


@pytest.fixture(scope="module")
def format2_source(tiny_reach_checkpoint, tmp_path_factory):
    """The tiny bundle with reachable sets, serving with DDIM and a beam unlike its training beam."""
    out = tmp_path_factory.mktemp("format2") / "source"
    return set_inference(tiny_reach_checkpoint, {"sampler": "ddim", "steps": 4, "encode_beam": 3}, None, out)


def _as_format1(manifest):
    """Format-2 ``manifest`` written as format 1 wrote it: the key layout of the recorded format-1 manifest.

    Format 1 held the serving settings as loose keys, the guidance plan in the reach config, no history_keep,
    no build list, and a train config of fewer keys.
    """
    layout = json.loads(open(FORMAT1_MANIFEST).read())
    configs, inference = manifest["configs"], manifest["configs"]["inference"]
    old = {key: manifest[key] for key in ("created", "files", "metrics", "name", "normalizer", "provenance",
                                          "version")}
    old["configs"] = {section: {k: configs[section].get(k, inference.get(k)) for k in keys}
                      for section, keys in layout["configs"].items()}
    old["train_config"] = {k: manifest["train_config"][k] for k in layout["train_config"]}
    old.update(format_version=1, context_source=inference["context_source"],
               ddim_steps=inference["steps"] if inference["sampler"] == "ddim" else 0,
               default_guidance_scale=inference["default_guidance_scale"],
               default_tokens=inference["default_tokens"], encode_beam=inference["encode_beam"])
    assert old.keys() == layout.keys() and configs["reach"].keys() < old["configs"]["reach"].keys()
    return old


@pytest.fixture
def format1(format2_source, tmp_path):
    """``format2_source`` as a format-1 bundle: the same tensor files with a format-1 manifest."""
    path = tmp_path / "format1"
    path.mkdir()
    for name in ("weights.safetensors", "reach.safetensors"):
        shutil.copyfile(format2_source / name, path / name)
    (path / "manifest.json").write_text(json.dumps(_as_format1(_manifest(format2_source)), indent=2))
    return path


def test_format1_is_refused_with_the_command_to_run(format1):
    with pytest.raises(CheckpointError, match="format version 1.*reachcast upgrade-checkpoint"):
        Forecaster.load(format1)


BUILT_WITH = ["reachcast train --out <bundle> --beam 1", "reachcast brs --checkpoint <bundle> --ddim-steps 4"]


def test_upgrade_checkpoint_restores_the_bundle_and_its_recorded_command_reproduces_it(format1, format2_source,
                                                                                         tmp_path):
    source_manifest = (format1 / "manifest.json").read_text()
    out = tmp_path / "v2"
    flags = [a for c in BUILT_WITH for a in ("--built-with", c)]
    flags += ["--train-beam", "1", "--train-seconds", "codec=4", "--train-seconds", "reach=2.5"]
    assert main(["upgrade-checkpoint", str(format1), "--out", str(out), *flags]) == 0
    converted, source = _manifest(out), _manifest(format2_source)
    # Configs, serving settings and files come back as the format-2 bundle had them (format 1's history_keep
    # and plan were its defaults); the train config gets the declared beam and format 1's val_stride (2, the
    # tiny bundle used 1), and the declared stage times replace the recorded ones.
    expected = {k: v for k, v in source.items() if k not in ("build", "bundle_sha256")}
    expected["train_config"] = dict(_as_format1(source)["train_config"], encode_beam=1, val_stride=2)
    expected["metrics"] = dict(source["metrics"], train_seconds={"codec": 4.0, "reach": 2.5})
    assert {k: v for k, v in converted.items() if k not in ("build", "bundle_sha256")} == expected
    declared = "at upgrade from format 1, which recorded no commands"
    assert converted["build"][:-1] == [{"argv": shlex.split(c), "declared": declared} for c in BUILT_WITH]
    upgrade = converted["build"][-1]
    assert upgrade["argv"] == ["reachcast", "upgrade-checkpoint", str(format1), "--out", "<bundle>", *flags]
    for name in ("weights.safetensors", "reach.safetensors"):
        assert (out / name).read_bytes() == (format2_source / name).read_bytes()
    assert (format1 / "manifest.json").read_text() == source_manifest  # --out: SRC kept
    a, b = _forecast(Forecaster.load(out)), _forecast(Forecaster.load(format2_source))
    np.testing.assert_array_equal(a.tokens, b.tokens)
    np.testing.assert_array_equal(a.trajectories, b.trajectories)
    # Rerunning the recorded command gives the same manifest, but for the command's own date and duration.
    again = tmp_path / "again"
    assert main([str(again) if a == "<bundle>" else a for a in upgrade["argv"][1:]]) == 0
    rerun = _manifest(again)
    for m in (converted, rerun):
        m.pop("bundle_sha256"), m["build"][-1].pop("at"), m["build"][-1].pop("seconds")
    assert rerun == converted


def test_upgrade_fills_what_format1_left_implicit(format1):
    m = _manifest(format1)
    assert (m["ddim_steps"], m["encode_beam"], m["default_guidance_scale"]) == (4, 3, 1.0)
    for key in ("ddim_steps", "encode_beam", "default_guidance_scale"):
        m.pop(key)
    (format1 / "manifest.json").write_text(json.dumps(m))
    assert main(["upgrade-checkpoint", str(format1)]) == 0  # in place
    inference = Forecaster.load(format1).inference
    # what the format-1 reader did without those keys: DDPM, greedy encoding, no default guidance
    assert (inference.sampler, inference.steps, inference.encode_beam, inference.default_guidance_scale) == \
        ("ddpm", 0, 1, 0.0)
    assert _manifest(format1)["train_config"]["encode_beam"] == 1  # the train beam: format 1's encode_beam
    assert main(["upgrade-checkpoint", str(format1)]) == 2  # already format 2


def test_upgrade_refuses_a_damaged_format1_bundle(format1, capsys):
    with open(format1 / "weights.safetensors", "r+b") as handle:
        handle.seek(1000)
        handle.write(b"\x00\x01\x02")
    assert main(["upgrade-checkpoint", str(format1), "--built-with", shlex.join(["reachcast", "x"])]) == 2
    assert "fails its sha256 check" in capsys.readouterr().err
    assert _manifest(format1)["format_version"] == 1
