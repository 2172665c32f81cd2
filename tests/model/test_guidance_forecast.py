"""Reachability guidance through the whole Forecaster: tiny real model, small real reachable sets."""


import numpy as np
import pytest
import torch

from model.diffusion.history import feature_dim
from model.diffusion.sampler import GuidancePlan, SampleNoise, reverse_sample
from model.forecaster import Forecaster, SceneRequest


@pytest.fixture(scope="module")
def fc(tiny_reach_checkpoint):
    return Forecaster.load(tiny_reach_checkpoint)


def _histories(n, seed, speed):
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, n)
    step = speed * 0.4 * np.stack([np.cos(heading), np.sin(heading)], -1)
    return [p0 + step[i] * np.arange(8)[:, None] for i, p0 in enumerate(rng.uniform(-3, 3, (n, 2)))]


def test_model_info_lists_the_reachable_sets(fc):
    info = fc.info
    assert [s.v_max for s in info.reachable_sets] == [1.0, 2.0]
    assert info.default_guidance_scale == 1.0 and info.has_reach


PAPER_PLAN = {"guide_point": "provisional", "guide_last_steps": 0, "guide_gain": 1.0, "soft_decode": "code_vector",
              "bit_temperature": 0.5}


@pytest.mark.parametrize(("plan", "scale"), [({}, 1.0), (PAPER_PLAN, 50.0)], ids=["default-plan", "paper-plan"])
def test_guidance_raises_feasibility_from_an_infeasible_start(fc, plan, scale):
    # A fast, abrupt start: the agent walked at 1.9 m/s, so the unguided samples (whose chunks scale
    # with the entry speed) often leave the reachable sets; guidance must pull them back in.
    fc = fc.with_inference(**plan)
    hist = _histories(6, seed=0, speed=1.9)
    unguided = fc.forecast([SceneRequest(hist, 16, 3, 0.0, 7)])[0]
    guided = fc.forecast([SceneRequest(hist, 16, 3, scale, 7)])[0]
    assert unguided.feasibility.mean() < 1.0
    assert guided.feasibility.mean() > unguided.feasibility.mean()
    for i, h in enumerate(hist):  # guided trajectories are still exactly the decode of their tokens
        np.testing.assert_array_equal(fc.decode([h], [guided.tokens[i, 0]])[0], guided.trajectories[i, 0])


def test_guided_results_do_not_depend_on_the_batch(fc):
    a = SceneRequest(_histories(2, 1, 1.2), 4, 2, 5.0, 3)
    b = SceneRequest(_histories(3, 2, 0.8), 5, 2, 0.0, 4)
    alone = fc.forecast([a])[0]
    together = fc.forecast([b, a])[1]
    np.testing.assert_array_equal(alone.tokens, together.tokens)
    np.testing.assert_array_equal(alone.feasibility, together.feasibility)


@pytest.mark.parametrize("point", ["provisional", "pred_x0"])
def test_plan_guides_only_the_last_steps_at_its_point(fc, point):
    policy = fc.policy
    rows, tau, n_bits = 3, 2, policy.cfg.n_bits
    cond = policy.encode_history(torch.zeros(rows, policy.cfg.obs_steps, feature_dim(policy.cfg.context_dim)))
    noise = SampleNoise.draw(torch.Generator().manual_seed(0), rows, tau, n_bits, policy.cfg.diffusion_steps)
    seen = []

    def hook(a, k):  # records where it was called; pushes every bit up
        seen.append((k, float(a.abs().max())))
        return torch.ones_like(a)

    plan = GuidancePlan(point, last_steps=3, gain=2.0)
    scale = torch.ones(rows)
    guided = reverse_sample(policy, cond, noise, scale, hook, torch.arange(rows), plan=plan)
    assert [k for k, _ in seen] == [2, 1]  # k = 0 has no variance, so it is never guided
    if point == "pred_x0":  # the clean estimate is clipped to the bit range
        assert all(m <= 1.0 for _, m in seen)
    unguided = reverse_sample(policy, cond, noise)
    assert guided.mean() > unguided.mean()


def test_plan_rejects_unknown_points():
    with pytest.raises(ValueError, match="guidance point"):
        GuidancePlan("somewhere")


@pytest.mark.parametrize("tau", [1, 2, 4])
def test_the_closed_form_guidance_gradient_is_autograds(fc, tau):
    # The table decoding's hook computes its gradient by hand; autograd of the same function is the reference.
    from model.codec.chunking import start_frames

    hist = _histories(3, 5, 1.9) + _histories(2, 6, 0.7)
    hist[3] = np.repeat(hist[3][:1], 8, 0)  # a walker who stands still
    hist[4] = hist[4][-3:]  # a short history
    rows_hist = [h for h in hist for _ in range(4)]
    rows, frame = fc.reach.history_rows(rows_hist), start_frames(rows_hist, fc.geo)
    bits = torch.randn(len(rows_hist), tau, fc.policy.cfg.n_bits, generator=torch.Generator().manual_seed(tau))
    with torch.inference_mode():
        relax = {"bit_temperature": fc.inference.bit_temperature, "soft_decode": fc.inference.soft_decode}
        expected = fc.reach.guidance_hook(fc.code_table, rows, frame, closed_form=False, **relax)(bits, 2)
        got = fc.reach.guidance_hook(fc.code_table, rows, frame, **relax)(bits, 2)
    assert expected.abs().max() > 0
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5 * float(expected.abs().max()))
