"""The social-context options of training: none (``--context-sectors 0``), sectors, neighbours' tracks; and the
"none" context source."""

import json

import numpy as np
import pytest

from model.config import DataConfig
from model.forecaster import Forecaster, SceneRequest
from model.scene import scene_features

DC = DataConfig()
MIN_STEP = DC.stationary_speed * DC.dt


def _walker(offset):
    return np.stack([np.arange(8) * 0.4, np.zeros(8)], -1) + offset


@pytest.fixture(scope="module")
def no_context_checkpoint(tmp_path_factory):
    from model.cli.main import main

    out = tmp_path_factory.mktemp("noctx") / "bundle"
    assert main(["train", "--out", str(out), "--synthetic-recordings", "8", "--codec-epochs", "2",
                 "--policy-epochs", "2", "--max-batches", "10", "--context-sectors", "0", "--threads", "1",
                 "--quiet"]) == 0
    return out


def test_training_without_context_records_it_everywhere(no_context_checkpoint):
    configs = json.loads((no_context_checkpoint / "manifest.json").read_text())["configs"]
    assert configs["data"]["context_sectors"] == 0
    assert configs["codec"]["context_dim"] == 0 and configs["policy"]["context_dim"] == 0
    fc = Forecaster.load(no_context_checkpoint)
    assert fc.context_source == "none"  # callers are told the model reads no context
    assert not fc.codec.use_top  # no context, so no top level: the codec is a plain VQ-VAE


def test_a_model_without_context_forecasts_an_agent_the_same_whatever_its_neighbours(no_context_checkpoint):
    fc = Forecaster.load(no_context_checkpoint)

    def forecast(neighbour):
        req = SceneRequest(histories=[_walker(0.0), neighbour], num_samples=6, num_tokens=3, guidance_scale=0.0,
                           seed=3)
        return fc.forecast([req])[0].trajectories[0]

    np.testing.assert_array_equal(forecast(_walker([1.0, 0.5])), forecast(_walker([-30.0, 20.0])))


def test_context_source_none_gives_zero_context_and_neighbors_computes_it():
    agents = [_walker(0.0), _walker([1.0, 0.0])]  # the second walks 1 m ahead of the first
    ctx = slice(4, 4 + DC.context_dim)
    from_neighbours = scene_features(agents, None, "neighbors", DC, MIN_STEP)
    assert (from_neighbours[0, :, ctx] > 0).any()
    for source in ("none", "caller"):  # "caller" without arrays: nothing was sent, so nothing is seen
        feats = scene_features(agents, None, source, DC, MIN_STEP)
        assert (feats[:, :, ctx] == 0).all()
        np.testing.assert_array_equal(np.delete(feats, ctx, axis=2), np.delete(from_neighbours, ctx, axis=2))


def test_the_train_command_refuses_a_negative_sector_count(tmp_path, capsys):
    from model.cli.main import main

    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--out", str(tmp_path / "b"), "--context-sectors", "-1"])
    assert exit_info.value.code == 2
    assert "--context-sectors: must be >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_a_tracks_context_model_trains_records_its_width_and_reads_its_neighbours(tmp_path):
    from model.cli.main import main

    out = tmp_path / "tracks"
    assert main(["train", "--out", str(out), "--synthetic-recordings", "8", "--codec-epochs", "1",
                 "--policy-epochs", "1", "--max-batches", "5", "--context-kind", "tracks", "--context-neighbors",
                 "3", "--threads", "1", "--quiet"]) == 0
    configs = json.loads((out / "manifest.json").read_text())["configs"]
    assert configs["data"]["context_kind"] == "tracks" and configs["data"]["context_neighbors"] == 3
    assert configs["codec"]["context_dim"] == configs["policy"]["context_dim"] == 15
    fc = Forecaster.load(out)
    assert fc.context_source == "neighbors"
    agents = [_walker(0.0), _walker([1.0, 0.5])]
    feats = scene_features(agents, None, fc.context_source, fc.data_cfg, MIN_STEP)
    assert feats.shape == (2, 8, 4 + 15 + 1)
    np.testing.assert_allclose(feats[0, -1, 4:9], [1.0, 0.5, 0.0, 0.0, 1.0], atol=1e-9)  # ahead, to the left
    req = SceneRequest(histories=agents, num_samples=4, num_tokens=3, guidance_scale=0.0, seed=0)
    assert fc.forecast([req])[0].trajectories.shape == (2, 4, 12, 2)


def test_data_config_refuses_bad_context_settings_and_older_bundles_read_as_sectors():
    from model.bundle import config_of

    with pytest.raises(ValueError, match="context_kind must be one of"):
        DataConfig(context_kind="graph")
    with pytest.raises(ValueError, match="context_neighbors must be an integer >= 0"):
        DataConfig(context_kind="tracks", context_neighbors=-2)
    older = {k: v for k, v in DataConfig().__dict__.items() if k not in ("context_kind", "context_neighbors")}
    read = config_of({"configs": {"data": older}}, "data", DataConfig, "old")
    assert read.context_kind == "sectors" and read.context_dim == 8


def test_a_policy_only_retrain_keeps_the_bundle_s_context_or_refuses(no_context_checkpoint, tmp_path, capsys):
    import shutil

    from model.cli.main import main

    out = tmp_path / "copy"
    shutil.copytree(no_context_checkpoint, out)
    before = (out / "manifest.json").read_text()
    common = ["train", "--out", str(out), "--stage", "policy", "--synthetic-recordings", "8", "--policy-epochs", "1",
              "--max-batches", "5", "--threads", "1", "--quiet"]
    assert main(common) == 2  # the default 8 sectors would not match the codec trained without context
    assert "changes context_sectors 0 -> 8" in capsys.readouterr().err
    assert (out / "manifest.json").read_text() == before
    assert main([*common, "--context-sectors", "0"]) == 0
    assert json.loads((out / "manifest.json").read_text())["configs"]["data"]["context_sectors"] == 0
