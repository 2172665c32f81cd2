"""The last reverse step's token rule (InferenceConfig.final_tokens): "threshold" rounds the denoiser's expected
bits, "sample" draws each code from its distribution; older bundles without the key keep rounding."""

import dataclasses

import numpy as np
import pytest
import torch

from model.bundle import check_inference, load_model
from model.checkpoint import CheckpointError, read_manifest, rewrite_bundle
from model.config import InferenceConfig, PolicyConfig
from model.diffusion.sampler import SampleNoise, reverse_sample, sample_codes
from model.forecaster import Forecaster, SceneRequest
from tests.model.scenes import RecordingNetwork, forecast_alone_and_batched, straight_walkers


def test_sample_codes_inverts_the_cdf():
    probs = torch.tensor([0.1, 0.0, 0.6, 0.3])
    logits = probs.clamp_min(1e-30).log().expand(1, 5, 4)
    u = torch.tensor([[0.0, 0.09, 0.11, 0.69, 0.9999999]])
    assert sample_codes(logits, u).tolist() == [[0, 0, 2, 2, 3]]  # a code of probability 0 is never drawn


def test_sampled_codes_follow_the_softmax():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 1, 16, generator=g) * 2
    n = 40_000
    codes = sample_codes(logits.expand(n, 1, 16), torch.rand(n, 1, generator=g))
    freq = torch.bincount(codes.flatten(), minlength=16).double() / n
    expected = torch.softmax(logits.double(), -1).flatten()
    assert (freq - expected).abs().max() < 4 * (expected * (1 - expected) / n).sqrt().max()


def test_final_uniforms_come_after_the_rest_of_the_noise():
    plain = SampleNoise.draw(torch.Generator().manual_seed(3), 6, 2, 8, 10)
    with_final = SampleNoise.draw(torch.Generator().manual_seed(3), 6, 2, 8, 10, final=True)
    assert plain.final is None and with_final.final.shape == (6, 2)
    for name in ("init", "steps", "guide"):  # "threshold" bundles keep their exact draws
        assert torch.equal(getattr(plain, name), getattr(with_final, name))
    with pytest.raises(ValueError, match="with and without"):
        SampleNoise.cat([plain, with_final])


def test_the_last_step_draws_codes_from_the_denoisers_distribution(tiny_forecaster):
    net = tiny_forecaster.engines["policy"].network
    cfg = net.cfg
    g = torch.Generator().manual_seed(1)
    rows, tau = 4, 3
    cond = torch.randn(rows, cfg.d_model, generator=g)
    noise = SampleNoise.draw(g, rows, tau, cfg.n_bits, cfg.diffusion_steps, final=True)
    sampled, rounded = RecordingNetwork(net), RecordingNetwork(net)
    with torch.inference_mode():
        bits = reverse_sample(sampled, cond, noise, ddim_steps=5)
        mean_bits = reverse_sample(rounded, cond, dataclasses.replace(noise, final=None), ddim_steps=5)
        last, k = sampled.inputs[-1]
        expected = net.code_bits[sample_codes(net.code_logits(cond, last, torch.full((rows,), k)), noise.final)]
    assert k == 0 and len(sampled.inputs) == len(rounded.inputs) == 5
    for (a, ka), (b, kb) in zip(sampled.inputs, rounded.inputs):  # the same path up to the last step
        assert ka == kb and torch.equal(a, b)
    assert torch.equal(bits, expected)  # exact code bits: one code per token, drawn at the uniforms
    assert not torch.equal(bits, mean_bits) and mean_bits.abs().max() <= 1.0


def test_a_sampling_bundle_forecasts_reproducibly_and_independently_of_the_batch(tiny_checkpoint):
    fc = Forecaster.load(tiny_checkpoint, final_tokens="sample")
    a = SceneRequest(straight_walkers(0, 3), 6, 3, 0.0, 11)
    alone = forecast_alone_and_batched(fc, a, SceneRequest(straight_walkers(1, 5), 8, 3, 0.0, 12))
    np.testing.assert_array_equal(fc.forecast([a])[0].tokens, alone.tokens)  # same seed, same forecast
    decoded = fc.decode([h for h in a.histories for _ in range(6)], list(alone.tokens.reshape(-1, 3)))
    np.testing.assert_allclose(np.stack(decoded), alone.trajectories.reshape(-1, 12, 2))
    threshold = fc.with_inference(final_tokens="threshold")
    assert not np.array_equal(threshold.forecast([a])[0].tokens, alone.tokens)  # the rule is what changed


def test_a_bundle_written_before_the_key_reads_as_threshold(tiny_checkpoint, tmp_path):
    manifest = read_manifest(tiny_checkpoint)
    inference = {k: v for k, v in manifest["configs"]["inference"].items() if k != "final_tokens"}
    old = rewrite_bundle(tiny_checkpoint, dict(manifest, configs=dict(manifest["configs"], inference=inference)),
                         tmp_path / "old")
    assert "final_tokens" not in read_manifest(old)["configs"]["inference"]
    assert load_model(old).inference.final_tokens == "threshold"


def test_sampling_needs_a_policy_that_predicts_codes():
    inference = InferenceConfig(final_tokens="sample")
    check_inference(inference, PolicyConfig(prediction="codes"), "x")
    with pytest.raises(CheckpointError, match="predicts codes"):
        check_inference(inference, PolicyConfig(prediction="epsilon"), "x")



def test_code_logits_are_refused_by_a_policy_that_predicts_no_codes():
    from model.diffusion.inference import InferencePolicy
    from model.diffusion.policy import ActionPolicy

    policy = ActionPolicy(dataclasses.replace(PolicyConfig(), prediction="sample", d_model=32, hidden=32))
    cond, a_k, k = torch.zeros(2, 32), torch.zeros(2, 3, policy.cfg.n_bits), torch.zeros(2, dtype=torch.long)
    for net in (policy, InferencePolicy(policy)):
        with pytest.raises(ValueError, match="prediction 'codes'"):
            net.code_logits(cond, a_k, k)
