"""The sampler's start-noise scale (InferenceConfig.noise_scale): A_K ~ N(0, s^2 I) instead of N(0, I)."""


import numpy as np
import pytest
import torch

from model.bundle import load_model
from model.checkpoint import read_manifest, rewrite_bundle
from model.cli.main import main
from model.config import InferenceConfig
from model.diffusion.sampler import SampleNoise
from model.engines.policy import PolicyOptions
from model.forecaster import Forecaster, SceneRequest
from tests.model.scenes import RecordingNetwork, forecast_alone_and_batched, straight_walkers


def test_start_scale_multiplies_the_start_noise_only():
    noise = SampleNoise.draw(torch.Generator().manual_seed(0), 4, 3, 8, 10, final=True)
    assert noise.with_start_scale(1.0) is noise
    wide = noise.with_start_scale(1.5)
    torch.testing.assert_close(wide.init, 1.5 * noise.init)
    for name in ("steps", "guide", "final"):
        assert torch.equal(getattr(wide, name), getattr(noise, name))


def test_the_forecaster_starts_the_reverse_loop_from_the_scaled_noise(tiny_checkpoint):
    plain = Forecaster.load(tiny_checkpoint)
    net = RecordingNetwork(plain.engines["policy"].network)
    fc = plain.with_options(PolicyOptions(network=net))
    req = SceneRequest(straight_walkers(0, 3), 6, 3, 0.0, 7)
    fc.forecast([req])
    start_1 = net.inputs[0][0]
    net.inputs.clear()
    fc.with_inference(noise_scale=1.4).forecast([req])
    torch.testing.assert_close(net.inputs[0][0], 1.4 * start_1)  # same seed, same draw, scaled


def test_a_scaled_bundle_forecasts_reproducibly_and_independently_of_the_batch(tiny_checkpoint):
    fc = Forecaster.load(tiny_checkpoint, noise_scale=1.3)
    a = SceneRequest(straight_walkers(2, 3), 6, 3, 0.0, 11)
    alone = forecast_alone_and_batched(fc, a, SceneRequest(straight_walkers(3, 5), 8, 3, 0.0, 12))
    np.testing.assert_array_equal(fc.forecast([a])[0].tokens, alone.tokens)


def test_a_bundle_written_before_the_key_reads_as_scale_one(tiny_checkpoint, tmp_path):
    manifest = read_manifest(tiny_checkpoint)
    inference = {k: v for k, v in manifest["configs"]["inference"].items() if k != "noise_scale"}
    old = rewrite_bundle(tiny_checkpoint, dict(manifest, configs=dict(manifest["configs"], inference=inference)),
                         tmp_path / "old")
    assert load_model(old).inference.noise_scale == 1.0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_a_scale_must_be_a_positive_number(bad):
    with pytest.raises(ValueError, match="noise_scale must be a finite number > 0"):
        InferenceConfig(noise_scale=bad)


def test_set_inference_records_the_scale_and_refuses_zero(tiny_checkpoint, tmp_path, capsys):
    import shutil

    bundle = tmp_path / "b"
    shutil.copytree(tiny_checkpoint, bundle)
    assert main(["set-inference", "--checkpoint", str(bundle), "--noise-scale", "1.25"]) == 0
    assert load_model(bundle).inference.noise_scale == 1.25
    assert read_manifest(bundle)["build"][-1]["argv"][-2:] == ["--noise-scale", "1.25"]
    assert main(["set-inference", "--checkpoint", str(bundle), "--noise-scale", "0"]) == 2
    assert "noise_scale must be a finite number > 0" in capsys.readouterr().err
    assert load_model(bundle).inference.noise_scale == 1.25  # the refused change wrote nothing
