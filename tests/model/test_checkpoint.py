import json
import shutil

import numpy as np
import pytest

from model.checkpoint import CheckpointError
from model.forecaster import Forecaster, SceneRequest


@pytest.fixture
def copy_ckpt(tiny_checkpoint, tmp_path):
    dst = tmp_path / "ckpt"
    shutil.copytree(tiny_checkpoint, dst)
    return dst


def _forecast(fc):
    hist = [np.cumsum(np.full((8, 2), 0.3), 0)]
    return fc.forecast([SceneRequest(hist, 5, 2, 0.0, 3)])[0]


def test_save_load_gives_identical_outputs(tiny_checkpoint, copy_ckpt):
    a, b = _forecast(Forecaster.load(tiny_checkpoint)), _forecast(Forecaster.load(copy_ckpt))
    np.testing.assert_array_equal(a.tokens, b.tokens)
    np.testing.assert_array_equal(a.trajectories, b.trajectories)


def test_manifest_carries_configs_stats_provenance_and_sha(copy_ckpt):
    m = json.loads((copy_ckpt / "manifest.json").read_text())
    assert {"data", "codec", "policy"} <= set(m["configs"])
    assert m["format_version"] == 1 and len(m["files"]["weights.safetensors"]["sha256"]) == 64
    assert m["provenance"]["source"] == "synthetic" and "normalizer" in m and "metrics" in m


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
    (lambda m: m.update(format_version=99), "format version"),
    (lambda m: m["configs"]["codec"].update(code_dim=7), "do not match"),
    (lambda m: m["configs"]["codec"].update(bogus=1), "unknown config keys"),
])
def test_mismatched_manifest_is_refused(copy_ckpt, edit, needle):
    mpath = copy_ckpt / "manifest.json"
    m = json.loads(mpath.read_text())
    edit(m)
    mpath.write_text(json.dumps(m))
    with pytest.raises(CheckpointError, match=needle):
        Forecaster.load(copy_ckpt)


def test_missing_and_garbage_checkpoints_are_refused(copy_ckpt, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        Forecaster.load(tmp_path / "nope")
    (copy_ckpt / "manifest.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        Forecaster.load(copy_ckpt)
