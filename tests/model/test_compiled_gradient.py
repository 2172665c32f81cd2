"""The compiled feasibility gradient (``compile_guidance``): tiny real model, small real reachable sets.

One bundle with the setting, loaded once for the module (its graph compiled at load, as the service does);
dynamo is told to raise on any recompilation after that, so no request pays a compile.
"""

import numpy as np
import pytest
import torch

from model.bundle import set_inference
from model.forecaster import Forecaster, SceneRequest
from model.reach.guidance import SoftFeasibilityGradient


@pytest.fixture(scope="module")
def compiled_fc(tiny_reach_checkpoint, tmp_path_factory):
    path = set_inference(tiny_reach_checkpoint, {"compile_guidance": True}, None,
                         tmp_path_factory.mktemp("compiled") / "bundle")
    return Forecaster.load(path)


@pytest.fixture(scope="module")
def eager_fc(tiny_reach_checkpoint):
    return Forecaster.load(tiny_reach_checkpoint)


@pytest.fixture
def no_recompiles():
    import torch._dynamo

    with torch._dynamo.config.patch(error_on_recompile=True):
        yield


def _walkers(n, seed, speed=1.3):
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, n) + np.cumsum(rng.normal(0, 0.1, (8, n)), 0)  # slow turns
    step = speed * 0.4 * np.stack([np.cos(heading), np.sin(heading)], -1)  # (8, n, 2)
    return [p0 + np.cumsum(step[:, i], 0) for i, p0 in enumerate(rng.uniform(-3, 3, (n, 2)))]


def test_the_lookup_gradient_compiled_agrees_with_eager_at_every_length_and_batch(compiled_fc, no_recompiles):
    fc = compiled_fc
    compiled = fc.reach.compiled_gradient()
    assert fc.reach.compiled_gradient() is compiled  # made once, at load
    for tau in range(1, fc.policy.cfg.max_tokens + 1):
        for agents, samples in ((1, 1), (2, 3), (9, 20)):  # a single row is padded: never a graph of its own
            hist = [h for h in _walkers(agents, 10 * tau + agents) for _ in range(samples)]
            rows = fc.reach.history_rows(hist)
            ahead = np.stack([h[-1] + (h[-1] - h[-2]) * np.arange(1, 4 * tau + 1)[:, None] for h in hist])
            # Walked on, with 5 cm of noise: a straight line would put every state on the kink described below.
            wobble = np.random.default_rng(tau).normal(0, 0.05, ahead.shape)
            future = torch.as_tensor(ahead + wobble, dtype=torch.float32)
            with torch.inference_mode():
                expected, got = (SoftFeasibilityGradient(fc.reach.field, rows.points, rows.sets, fc.reach.chunk_steps,
                                                         fc.reach.cfg.softness, rows.lengths, points_gradient)(future)
                                 for points_gradient in (None, compiled))
            assert got.shape == expected.shape == future.shape and expected.abs().max() > 0
            # Rounding may move a state across the mirrored grid's kink (ly = 0, where each k = 1 state lies):
            # such points differ, and they must be rare.
            close = torch.isclose(got, expected, rtol=1e-4, atol=1e-5 * float(expected.abs().max())).all(-1)
            assert close.float().mean() >= 0.9, f"tau {tau}, {agents} x {samples}: {close.float().mean():.3f}"


def test_compiled_guidance_forecasts_the_eager_tokens_without_compiling_on_a_request(compiled_fc, eager_fc,
                                                                                      no_recompiles):
    longest = eager_fc.policy.cfg.max_tokens
    reqs = [SceneRequest(_walkers(agents, seed), 6, tau, 1.0, seed)
            for seed, (agents, tau) in enumerate([(1, 1), (3, 2), (5, longest), (2, 2), (1, 3)])]
    got, expected = compiled_fc.forecast(reqs), eager_fc.forecast(reqs)
    equal = sum(int((g.tokens == e.tokens).sum()) for g, e in zip(got, expected))
    total = sum(e.tokens.size for e in expected)
    assert equal / total >= 0.95, f"{equal} of {total} tokens equal"
    # The guidance acted: the same requests unguided give other tokens.
    unguided = eager_fc.forecast([SceneRequest(r.histories, 6, r.num_tokens, 0.0, r.seed) for r in reqs])
    assert any(not np.array_equal(u.tokens, e.tokens) for u, e in zip(unguided, expected))


def test_the_eager_forecaster_compiles_nothing(eager_fc):
    assert eager_fc.inference.compile_guidance is False and eager_fc.reach._compiled_gradient is None


def test_compile_guidance_is_a_checked_bundle_setting(tiny_reach_checkpoint, tmp_path):
    with pytest.raises(ValueError, match="compile_guidance must be true or false"):
        set_inference(tiny_reach_checkpoint, {"compile_guidance": "yes"}, None, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
