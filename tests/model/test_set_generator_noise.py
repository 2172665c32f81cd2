"""Tracker noise in the set generator's training histories (``history_noise_m``): real tiny trainings."""

import json

import pytest
import torch
from safetensors.torch import load_file

from model.baselines.train import BaselineJob, run_baseline_training
from model.fitting import FitConfig
from model.set_generator import SetGeneratorConfig
from model.set_generator_train import SetGeneratorJob, run_set_generator_training

TINY = SetGeneratorConfig(d_model=16, hidden=32, draws=4)


def _train(codec, out, noise: float, per_track: bool = False):
    torch.set_num_threads(1)
    fit = FitConfig(epochs=2, max_batches_per_epoch=3, batch_size=32, history_noise_m=noise, train_context="request",
                    history_noise_per_track=per_track)
    return run_set_generator_training(SetGeneratorJob(out=out, codec_from=codec, progress=False,
                                                      synthetic_recordings=3, train=fit, model=TINY))


def _weights(path):
    return load_file(str(path / "weights.safetensors"))


def test_noisy_histories_change_the_training_and_no_noise_changes_nothing(tiny_checkpoint, tmp_path):
    clean, again = _train(tiny_checkpoint, tmp_path / "clean", 0.0), _train(tiny_checkpoint, tmp_path / "again", 0.0)
    noisy = _train(tiny_checkpoint, tmp_path / "noisy", 0.2)
    a, b, c = _weights(clean), _weights(again), _weights(noisy)
    assert all(torch.equal(a[k], b[k]) for k in a)  # the option off is the training as it was, to the bit
    assert any(not torch.equal(a[k], c[k]) for k in a if k.startswith("model.decoder"))
    assert json.loads((noisy / "manifest.json").read_text())["train_config"]["history_noise_m"] == 0.2
    # Each track's own std: another training than one std for every track, and recorded
    per_track = _train(tiny_checkpoint, tmp_path / "per_track", 0.2, per_track=True)
    d = _weights(per_track)
    assert any(not torch.equal(c[k], d[k]) for k in c if k.startswith("model.decoder"))
    assert json.loads((per_track / "manifest.json").read_text())["train_config"]["history_noise_per_track"]


def test_the_cli_passes_history_noise_to_the_set_generator(tiny_checkpoint, tmp_path):
    from model.cli.main import main

    out = tmp_path / "cli"
    assert main(["train", "--stage", "set-generator", "--codec-from", str(tiny_checkpoint), "--out", str(out),
                 "--history-noise", "0.05", "--history-noise-per-track", "true",
                 "--set-epochs", "1", "--max-batches", "2", "--set-d-model", "16",
                 "--set-hidden", "32", "--quiet", "--threads", "1"]) == 0
    train_config = json.loads((out / "manifest.json").read_text())["train_config"]
    assert train_config["history_noise_m"] == 0.05 and train_config["history_noise_per_track"]


def test_a_negative_noise_and_noise_for_a_baseline_are_refused(tiny_checkpoint, tmp_path):
    with pytest.raises(ValueError, match="history_noise_m"):
        FitConfig(history_noise_m=-0.1)
    job = BaselineJob(kind="autoregressive", out=tmp_path / "ar", codec_from=tiny_checkpoint, progress=False,
                      train=FitConfig(epochs=1, max_batches_per_epoch=1, history_noise_m=0.1))
    with pytest.raises(ValueError, match="set generator only"):
        run_baseline_training(job)
    assert not (tmp_path / "ar").exists()
