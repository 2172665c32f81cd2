"""Variety fine-tuning (model.diffusion.variety) on the tiny real model and synthetic walkers."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from model.codec.chunking import decode_tokens, start_frame
from model.config import DataConfig
from model.data.synthetic import synthetic_recordings
from model.diffusion.bits import bit2int
from model.diffusion.history import window_features
from model.diffusion.noise_shaper import NoiseShaper, SetNoiseShaper
from model.diffusion.sampler import SampleNoise, reverse_sample
from model.diffusion.selection import ValSet, val_min_ade
from model.diffusion.train import window_tokens
from model.diffusion.variety import (
    OBJECTIVES,
    VarietyPlan,
    _Batch,
    _frozen,
    _loss,
    _new_shaper,
    chain_states,
    expected_points,
    finetune_variety,
    winners,
)
from model.train import policy_windows

DC = DataConfig()
PLAN = VarietyPlan(epochs=1, samples=6, batch_size=8, max_batches=4, ddim_steps=3, lr=3e-3, val_windows=40)


@pytest.fixture(scope="module")
def windows():
    train = policy_windows(synthetic_recordings(6, n_recordings=2), DC, "request")
    val = policy_windows(synthetic_recordings(7, n_recordings=1), dataclasses.replace(DC, future_steps=12),
                         "request")
    return train, val


def _some(train, n=12):
    idx = np.nonzero(train.future_len >= 12)[0][:n]
    return idx, torch.as_tensor(window_features(train.select(idx), DC), dtype=torch.float32)


def test_the_chain_and_its_straight_through_points_are_what_serving_computes(tiny_forecaster, windows):
    """Same start noise: the chain's bits are reverse_sample's (DDIM, unguided), its points the served decode."""
    policy, table, geo = tiny_forecaster.policy, tiny_forecaster.table, tiny_forecaster.geo
    idx, feats = _some(windows[0])
    history = windows[0].history[idx]
    init = torch.randn((len(idx), 3, policy.cfg.n_bits), generator=torch.Generator().manual_seed(0))
    zeros = torch.zeros(policy.schedule.steps, *init.shape)
    with torch.no_grad():
        cond = policy.encode_history(feats)
        served = reverse_sample(policy, cond, SampleNoise(init, zeros, zeros), ddim_steps=3)
        ks, states, bits = chain_states(policy, cond, init, 3)
        points = expected_points(policy, cond, states[-1], ks[-1], torch.as_tensor(table, dtype=torch.float32),
                                 start_frame(history, geo), geo, straight_through=True)
    assert ks == [9, 4, 0] and len(states) == 3 and torch.equal(states[0], init)
    torch.testing.assert_close(bits, served)
    np.testing.assert_allclose(points.numpy(), decode_tokens(history, bit2int(served).numpy(), table, geo),
                               atol=1e-4)


def test_the_winner_is_the_draw_of_least_ade_plus_weighted_fde():
    future = np.zeros((1, 2, 2))
    # draw 0: ADE 2, FDE 3; draw 1: ADE 2.5, FDE 2
    draws = np.array([[[1.0, 0.0], [3.0, 0.0]], [[0.0, 3.0], [0.0, 2.0]]])
    assert winners(draws, future, 0.0).tolist() == [0]
    assert winners(draws, future, 1.0).tolist() == [1]


@pytest.mark.parametrize("objective", OBJECTIVES)
def test_each_objective_lowers_its_loss_on_the_batch_it_trains(tiny_forecaster, windows, objective):
    """Twenty steps on one fixed batch and fixed noise: the gradient of every objective points downhill."""
    policy, table, geo = copy.deepcopy(tiny_forecaster.policy), tiny_forecaster.table, tiny_forecaster.geo
    train = windows[0]
    idx, feats = _some(train, 16)
    tokens, _ = window_tokens(train.select(idx), table, geo, policy.cfg.max_tokens, 1)
    plan = dataclasses.replace(PLAN, objective=objective)
    init = torch.randn((len(idx) * plan.samples, 3, policy.cfg.n_bits), generator=torch.Generator().manual_seed(1))
    batch = _Batch(feats, train.history[idx], torch.as_tensor(train.future[idx, :12], dtype=torch.float32),
                   torch.as_tensor(tokens[:, :3]), init)
    table_t = torch.as_tensor(table, dtype=torch.float32)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    policy.train()
    before = float(_loss(policy, batch, table, table_t, geo, plan).detach())
    for _ in range(20):
        loss = _loss(policy, batch, table, table_t, geo, plan)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(_loss(policy, batch, table, table_t, geo, plan).detach()) < before


def test_fine_tuning_keeps_the_best_val_epoch_and_holds_its_weights(tiny_forecaster, windows):
    train, val = windows
    policy, table, geo = copy.deepcopy(tiny_forecaster.policy), tiny_forecaster.table, tiny_forecaster.geo
    plan = dataclasses.replace(PLAN, epochs=2)
    out = finetune_variety(policy, train, val, table, geo, plan, DC, progress=False)
    log = out["variety_history"]
    assert [r["epoch"] for r in log] == [0, 1, 2] and all(r["seconds"] > 0 for r in log[1:])
    kept = min(log, key=lambda r: r["val_min_ade"] + r["val_min_fde"])
    assert out["variety_best_epoch"] == kept["epoch"] and out["variety_val_min_ade"] == kept["val_min_ade"]
    # Scored again with no training, the policy gives the kept epoch's numbers: it holds that epoch's weights.
    again = finetune_variety(policy, train, val, table, geo, dataclasses.replace(plan, epochs=0), DC, progress=False)
    assert again["variety_val_min_ade"] == pytest.approx(kept["val_min_ade"])
    changed = any(not torch.equal(a, b) for a, b in zip(policy.state_dict().values(),
                                                        tiny_forecaster.policy.state_dict().values()))
    assert changed == (kept["epoch"] > 0)


def test_an_untrained_shaper_is_the_identity_and_a_trained_one_moves_the_draws(tiny_forecaster, windows):
    policy, table, geo = tiny_forecaster.policy, tiny_forecaster.table, tiny_forecaster.geo
    val = windows[1]
    vs = ValSet.build(window_features(val, DC), val.history, val.future, val.future_len, 12, 30)
    shaper = NoiseShaper(policy.cfg, hidden=16)
    init = torch.randn((5, 3, policy.cfg.n_bits), generator=torch.Generator().manual_seed(2))
    cond = torch.randn((5, policy.cfg.d_model), generator=torch.Generator().manual_seed(3))
    assert torch.equal(shaper(cond, init), init)
    plain = val_min_ade(policy, vs, table, geo, 6, 0, 3, 1.3)
    assert val_min_ade(policy, vs, table, geo, 6, 0, 3, 1.3, shaper) == plain
    with torch.no_grad():
        shaper.net[-1].bias.fill_(0.7)  # every start noise moved by 0.7: other draws
    assert not torch.equal(shaper(cond, init), init)
    assert val_min_ade(policy, vs, table, geo, 6, 0, 3, 1.3, shaper) != plain


def test_a_set_shaper_starts_as_the_identity_and_shapes_each_window_s_draws_together(tiny_forecaster):
    cfg = tiny_forecaster.policy.cfg
    shaper = SetNoiseShaper(cfg, hidden=16, samples=3)
    init = torch.randn((6, 2, cfg.n_bits), generator=torch.Generator().manual_seed(2))  # two windows of 3 draws
    cond = torch.randn((2, cfg.d_model), generator=torch.Generator().manual_seed(3)).repeat_interleave(3, 0)
    assert torch.equal(shaper(cond, init), init)
    with torch.no_grad():
        for p in shaper.out[-1].parameters():
            p.normal_(0, 0.5, generator=torch.Generator().manual_seed(4))
    moved = shaper(cond, init)
    other = init.clone()
    other[2] += 1.0  # the first window's third draw only
    again = shaper(cond, other)
    # Changing one draw's noise moves its window's other draws (they see each other) and no other window's.
    assert not torch.allclose(again[:2], moved[:2])
    assert torch.allclose(again[3:], moved[3:])
    with pytest.raises(ValueError, match="groups of 3"):
        shaper(cond[:4], init[:4])


@pytest.mark.parametrize("trains", ["shaper", "set_shaper"])
@pytest.mark.parametrize("objective", OBJECTIVES)
def test_each_objective_trains_a_shaper_downhill_and_leaves_the_policy_alone(tiny_forecaster, windows, objective,
                                                                             trains):
    policy, table, geo = copy.deepcopy(tiny_forecaster.policy), tiny_forecaster.table, tiny_forecaster.geo
    before_weights = copy.deepcopy(policy.state_dict())
    train = windows[0]
    idx, feats = _some(train, 16)
    tokens, _ = window_tokens(train.select(idx), table, geo, policy.cfg.max_tokens, 1)
    plan = dataclasses.replace(PLAN, objective=objective, trains=trains, shaper_hidden=32)
    init = torch.randn((len(idx) * plan.samples, 3, policy.cfg.n_bits), generator=torch.Generator().manual_seed(1))
    batch = _Batch(feats, train.history[idx], torch.as_tensor(train.future[idx, :12], dtype=torch.float32),
                   torch.as_tensor(tokens[:, :3]), init)
    table_t = torch.as_tensor(table, dtype=torch.float32)
    shaper = _new_shaper(policy, plan)  # seeded by the plan: the same whichever tests ran before
    opt = torch.optim.Adam(shaper.parameters(), lr=3e-3)
    with _frozen(policy):
        before = float(_loss(policy, batch, table, table_t, geo, plan, shaper).detach())
        for _ in range(20):
            loss = _loss(policy, batch, table, table_t, geo, plan, shaper)
            opt.zero_grad()
            loss.backward()
            opt.step()
        assert float(_loss(policy, batch, table, table_t, geo, plan, shaper).detach()) < before
    assert all(torch.equal(v, before_weights[k]) for k, v in policy.state_dict().items())


def test_a_shaper_fine_tune_keeps_its_best_val_epoch_and_returns_the_policy_unchanged(tiny_forecaster, windows):
    train, val = windows
    policy, table, geo = copy.deepcopy(tiny_forecaster.policy), tiny_forecaster.table, tiny_forecaster.geo
    plan = dataclasses.replace(PLAN, epochs=2, trains="shaper", shaper_hidden=32)
    out = finetune_variety(policy, train, val, table, geo, plan, DC, progress=False)
    log, shaper = out["variety_history"], out["noise_shaper"]
    kept = min(log, key=lambda r: r["val_min_ade"] + r["val_min_fde"])
    assert out["variety_best_epoch"] == kept["epoch"] and isinstance(shaper, NoiseShaper)
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(),
                                                 tiny_forecaster.policy.state_dict().values()))
    assert all(p.requires_grad for p in policy.parameters())  # unfrozen again for whoever trains it next
    # The returned shaper is the kept epoch's: scoring val with it gives that epoch's numbers.
    vs = ValSet.build(window_features(val, DC), val.history, val.future, val.future_len, 12, plan.val_windows)
    score = val_min_ade(policy, vs, table, geo, plan.samples, plan.seed, plan.ddim_steps, plan.noise_scale, shaper)
    assert score[0] == pytest.approx(kept["val_min_ade"]) and score[1] == pytest.approx(kept["val_min_fde"])
    assert out["noise_shaper"] is not None and finetune_variety(
        policy, train, val, table, geo, dataclasses.replace(plan, epochs=0, trains="policy"), DC,
        progress=False)["noise_shaper"] is None
    assert isinstance(finetune_variety(policy, train, val, table, geo, dataclasses.replace(
        plan, epochs=0, trains="set_shaper"), DC, progress=False)["noise_shaper"], SetNoiseShaper)


@pytest.mark.parametrize("trains", ["shaper", "set_shaper"])
def test_a_shaper_s_initial_weights_come_from_the_plan_s_seed(tiny_forecaster, trains):
    policy = tiny_forecaster.policy
    plan = dataclasses.replace(PLAN, trains=trains, shaper_hidden=32)
    first = _new_shaper(policy, plan).state_dict()
    torch.rand(7)  # the global generator moves on; the shaper does not follow it
    again = _new_shaper(policy, plan).state_dict()
    other = _new_shaper(policy, dataclasses.replace(plan, seed=1)).state_dict()
    assert all(torch.equal(v, again[k]) for k, v in first.items())
    assert not all(torch.equal(v, other[k]) for k, v in first.items())
    assert _new_shaper(policy, dataclasses.replace(plan, trains="policy")) is None


def test_a_frozen_policy_is_trainable_again_after_the_block_even_when_it_raises():
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 1))
    net[1].bias.requires_grad_(False)  # frozen by its owner before: stays frozen
    with pytest.raises(RuntimeError), _frozen(net):
        assert not any(p.requires_grad for p in net.parameters())
        raise RuntimeError("a failed epoch")
    assert [p.requires_grad for p in net.parameters()] == [True, True, True, False]


@pytest.mark.parametrize("change", [{"objective": "nope"}, {"lr": 0.0}, {"samples": 0}, {"fde_weight": -1.0},
                                    {"trains": "codec"}, {"shaper_hidden": 0},
                                    {"trains": "set_shaper", "shaper_hidden": 30}])
def test_the_plan_refuses_bad_values(change):
    with pytest.raises(ValueError):
        VarietyPlan(**change)
