import copy

import numpy as np
import torch

from model.codec.chunking import decode_tokens
from model.config import DataConfig
from model.data.synthetic import synthetic_recordings
from model.data.truncation import truncate_features
from model.data.windows import make_windows
from model.diffusion.history import feature_dim, history_features
from model.forecaster import SceneRequest
from model.metrics import min_ade_fde


def test_tiny_policy_beats_uniform_random_tokens(tiny_forecaster):
    fc = tiny_forecaster
    w = make_windows(synthetic_recordings(123, n_recordings=2), DataConfig(future_steps=12, min_future_steps=12))
    k = 3  # few samples: random tokens rarely land near the truth by luck
    req = SceneRequest(list(w.history), num_samples=k, num_tokens=3, seed=0,
                       guidance_scale=fc.info.default_guidance_scale,
                       contexts=list(w.context[:, :w.history.shape[1]]))
    samples = fc.forecast([req])[0].trajectories  # (N, k, 12, 2)
    rng = np.random.default_rng(0)
    rand_tok = rng.integers(0, fc.codec.cfg.codebook_size, (len(w) * k, 3))
    hist = np.repeat(w.history, k, 0)
    rand = decode_tokens(hist, rand_tok, fc.table, fc.geo).reshape(len(w), k, 12, 2)
    ours, _ = min_ade_fde(samples, w.future)
    baseline, _ = min_ade_fde(rand, w.future)
    assert ours < 0.85 * baseline


def test_truncated_features_equal_features_of_the_short_history():
    rng = np.random.default_rng(1)
    hist = np.cumsum(rng.normal(0.3, 0.1, (4, 8, 2)), 1)
    ctx = rng.random((4, 8, 8))
    full = history_features(hist, ctx, 8, 8, 0.04)
    for keep in (2, 3, 5):
        short = history_features(hist[:, -keep:], ctx[:, -keep:], 8, 8, 0.04)
        np.testing.assert_allclose(truncate_features(full, np.full(4, keep)), short, atol=1e-12)


def test_policy_loss_reaches_every_parameter_and_a_step_lowers_it(tiny_forecaster):
    pol = copy.deepcopy(tiny_forecaster.policy)  # trained here: the session's policy stays as it is
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn(6, 8, feature_dim(pol.cfg.context_dim), generator=gen)
    feats[..., -1] = 1.0  # every step valid
    bits = torch.randint(0, 2, (6, 3, pol.cfg.n_bits), generator=gen).float() * 2 - 1
    mask = torch.tensor([[1, 1, 1]] * 3 + [[1, 1, 0]] * 3, dtype=torch.bool)

    def loss() -> torch.Tensor:  # the same batch and the same diffusion noise every time
        return pol.loss(feats, bits, mask, torch.Generator().manual_seed(1))

    pol.train()
    before = loss()
    before.backward()
    groups = {"history", "denoiser"}
    assert {name.split(".")[0] for name, _ in pol.named_parameters()} == groups
    for name, param in pol.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, f"no gradient reaches {name}"
    torch.optim.SGD(pol.parameters(), lr=1e-2).step()
    with torch.no_grad():
        after = loss()
        # Padded tokens do not count: changing their bits leaves the loss as it is.
        other = bits.clone()
        other[~mask] *= -1
        same = pol.loss(feats, other, mask, torch.Generator().manual_seed(1))
    assert after < before.detach()
    assert torch.equal(same, after)
