"""The shared training loop (``model.training_loop.fit``): EMA, early stopping and epoch selection, on a tiny
real Diffusion-BC model and synthetic walkers."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from model.baselines.diffusion_bc import DiffusionBC, DiffusionBCConfig
from model.baselines.train import diffusion_split
from model.config import DataConfig
from model.data.synthetic import synthetic_recordings
from model.data.windows import make_windows
from model.training_loop import FitPlan, fit, validation_loss

DC = DataConfig()
CFG = DiffusionBCConfig(d_model=16, hidden=32, n_heads=2, n_layers=1, max_steps=12)
PLAN = FitPlan(epochs=1, lr=3e-3, weight_decay=1e-4, batch_size=32, max_batches=2, seed=5)


@pytest.fixture(scope="module")
def splits():
    torch.set_num_threads(1)
    train = make_windows(synthetic_recordings(11, n_recordings=2), DC)
    val = make_windows(synthetic_recordings(12, n_recordings=1), dataclasses.replace(DC, future_steps=12,
                                                                                    min_future_steps=12))
    return diffusion_split(train, DC, CFG.max_steps), diffusion_split(val, DC, CFG.max_steps)


def _fit(splits, validate=None, **plan):
    tr, va = splits
    torch.manual_seed(0)  # the same initial weights and training noise for every run
    model = DiffusionBC(CFG)
    model.history.normalizer.fit(torch.as_tensor(tr.feats, dtype=torch.float32))
    model.future_norm.fit(tr.target[tr.mask])
    result = fit(model, tr, va, dataclasses.replace(PLAN, **plan), DC.min_history, "test", False, validate)
    return model, result


def test_ema_weights_are_validated_and_kept(splits):
    w1 = _fit(splits, max_batches=1)[0].state_dict()  # after the first step
    raw, raw_result = _fit(splits)  # after the second
    ema, ema_result = _fit(splits, ema_decay=0.5)
    w2, kept = raw.state_dict(), ema.state_dict()
    moved = [n for n, v in w2.items() if v.dtype.is_floating_point and not torch.equal(w1[n], v)]
    assert moved
    for name in moved:  # the EMA of the two steps (the first update copies), not the last step's weights
        torch.testing.assert_close(kept[name], 0.5 * w1[name] + 0.5 * w2[name])
    assert ema_result.best["val_loss"] != raw_result.best["val_loss"]
    assert validation_loss(ema, splits[1], PLAN.seed) == ema_result.best["val_loss"]  # what was validated is kept
    with pytest.raises(ValueError, match="ema_decay"):
        _fit(splits, ema_decay=1.0)


def test_patience_stops_after_that_many_epochs_without_a_better_metric(splits):
    # lr 0: the weights never move, so every epoch's validation loss on fixed noise equals the first (not better)
    _, result = _fit(splits, epochs=6, lr=0.0, lr_schedule="constant", patience=2)
    assert [h["epoch"] for h in result.history] == [0, 1, 2] and result.best["epoch"] == 0
    assert len({h["val_loss"] for h in result.history}) == 1
    _, endless = _fit(splits, epochs=4, lr=0.0, lr_schedule="constant")  # patience 0: never stops
    assert len(endless.history) == 4


def test_the_kept_epoch_is_the_best_by_the_selection_metric(splits):
    scripted, states = [3.0, 1.0, 2.0, 5.0], []

    def validate(model):
        states.append(copy.deepcopy(model.state_dict()))
        return {"val_loss": validation_loss(model, splits[1], PLAN.seed), "val_score": scripted[len(states) - 1]}

    model, result = _fit(splits, validate, epochs=4, epoch_metric="val_score")
    assert result.best["epoch"] == 1 and result.validation()["val_score"] == 1.0
    assert [h["val_score"] for h in result.history] == scripted
    kept = model.state_dict()
    assert all(torch.equal(kept[n], states[1][n]) for n in kept)
    assert not all(torch.equal(kept[n], states[3][n]) for n in kept)  # not the last epoch's
    _, by_loss = _fit(splits, epochs=4, lr=3e-2)
    losses = [h["val_loss"] for h in by_loss.history]
    assert by_loss.best["epoch"] == losses.index(min(losses))
    with pytest.raises(ValueError, match="epoch_metric"):
        _fit(splits, epoch_metric="val_min_ade")
