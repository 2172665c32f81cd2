"""History-noise augmentation of the policy's training (TrainConfig.history_noise_m, ``--history-noise``)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from model.cli.main import main
from model.codec.chunking import decode_tokens
from model.config import DataConfig, TrainConfig, from_dict
from model.data.augment import jitter_recordings
from model.data.synthetic import synthetic_recordings
from model.diffusion.bits import bit2int
from model.diffusion.train import policy_split, train_policy
from model.instants import instants
from model.scene import neighbor_context
from model.train import noisy_history_windows, policy_windows

DC = DataConfig()
SIGMA = 0.05


@pytest.fixture(scope="module")
def noisy(tiny_forecaster):
    """Training recordings, their clean request windows, a noisy draw of them, the code table and geometry."""
    recs = synthetic_recordings(6, n_recordings=2)
    clean = policy_windows(recs, DC, "request")
    draw = noisy_history_windows(recs, clean, DC, "request", SIGMA)
    return recs, clean, draw, tiny_forecaster.table, tiny_forecaster.geo, tiny_forecaster.policy.cfg


def test_noise_is_on_the_histories_and_the_neighbours_never_on_the_futures(noisy):
    recs, clean, draw, _, _, _ = noisy
    one, two = draw(np.random.default_rng(0)), draw(np.random.default_rng(1))
    np.testing.assert_array_equal(one.future, clean.future)  # the truth stays clean (NaN tails included)
    np.testing.assert_array_equal(one.future_len, clean.future_len)
    np.testing.assert_array_equal(one.context[:, DC.obs_steps:], clean.context[:, DC.obs_steps:])
    err = one.history - clean.history
    assert err.std() == pytest.approx(SIGMA, rel=0.1) and abs(err.mean()) < 0.1 * SIGMA
    assert not np.array_equal(one.history, two.history)  # a fresh draw each call
    # The history context is the service's, from the neighbours' noisy histories (the same draw as the agents')
    jittered = jitter_recordings(recs, SIGMA, np.random.default_rng(0))
    inst = instants(jittered, DC.obs_steps, DC.min_history, DC.future_steps, min_future=DC.min_future_steps)[0]
    ctx = neighbor_context(inst.histories, DC.context_sectors, DC.context_radius, DC.stationary_speed * DC.dt)
    np.testing.assert_array_equal(one.context[0, :DC.obs_steps], ctx[inst.scored[0]])
    assert not np.array_equal(one.context[:, :DC.obs_steps], clean.context[:, :DC.obs_steps])


def test_targets_are_the_true_future_from_the_noisy_anchor(noisy):
    """The policy sees the noisy features; its target tokens, decoded after the noisy history, follow the truth."""
    _, clean, draw, table, geo, pc = noisy
    w = draw(np.random.default_rng(2))
    c_split, n_split = policy_split(clean, DC, table, geo, pc, 1), policy_split(w, DC, table, geo, pc, 1)
    assert np.abs(n_split.feats - c_split.feats).max() > 0.01  # the history the policy sees changed
    torch.testing.assert_close(n_split.mask, c_split.mask)

    def tokens(split):  # the first 3 tokens (12 steps; every window has them)
        return bit2int(split.target[:, :3]).numpy()

    def ade(tok):  # decoded after the noisy history, against the true future
        return np.linalg.norm(decode_tokens(w.history, tok, table, geo) - clean.future[:, :12], axis=-1).mean()

    assert ade(tokens(n_split)) < ade(tokens(c_split))


def _train(noisy, noise: float, draw=None, epochs: int = 2):
    recs, clean, _, table, geo, pc = noisy
    val = policy_windows(synthetic_recordings(7, n_recordings=1), dataclasses.replace(DC, future_steps=12),
                         "request")
    tc = TrainConfig(seed=3, batch_size=32, policy_epochs=epochs, max_batches_per_epoch=3, history_noise_m=noise)
    return train_policy(pc, DC, clean, val, table, geo, tc, progress=False, noisy_train=draw)[0].state_dict()


def test_the_policy_trains_on_a_fresh_draw_each_epoch_and_zero_noise_changes_nothing(noisy):
    recs, clean, draw, _, _, _ = noisy
    seen = []

    def spy(rng):
        seen.append(draw(rng))
        return seen[-1]

    plain, noised = _train(noisy, 0.0), _train(noisy, SIGMA, spy)
    assert len(seen) == 2 and not np.array_equal(seen[0].history, seen[1].history)
    assert any(not torch.equal(plain[k], noised[k]) for k in plain)
    # A zero-noise draw rebuilds the clean windows and draws nothing from the loop's generator: bit-identical
    zero = _train(noisy, SIGMA, noisy_history_windows(recs, clean, DC, "request", 0.0))
    assert all(torch.equal(plain[k], zero[k]) for k in plain)
    with pytest.raises(ValueError, match="history_noise_m"):
        _train(noisy, SIGMA, None)
    with pytest.raises(ValueError, match="history_noise_m must be a finite number >= 0"):
        TrainConfig(history_noise_m=-0.1)  # refused before any training starts


def test_history_noise_round_trips_in_the_checkpoint(tmp_path):
    out = tmp_path / "noisy"
    assert main(["train", "--out", str(out), "--codec-epochs", "1", "--policy-epochs", "1", "--max-batches", "2",
                 "--synthetic-recordings", "2", "--train-context", "request", "--history-noise", "0.05", "--quiet",
                 "--threads", "1"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    train = from_dict(TrainConfig, manifest["train_config"])
    assert train.history_noise_m == 0.05 and train.train_context == "request"


def test_per_track_noise_gives_each_track_its_own_std_up_to_sigma():
    recs = synthetic_recordings(6, n_recordings=2)
    jittered = jitter_recordings(recs, SIGMA, np.random.default_rng(4), per_track=True)
    stds = np.array([(j.positions - t.positions).std() for rec, jit in zip(recs, jittered)
                     for t, j in zip(rec.tracks, jit.tracks) if len(t.positions) >= 20])
    assert len(stds) >= 10 and stds.max() < 1.3 * SIGMA
    assert stds.min() < 0.5 * SIGMA < stds.max()  # some histories nearly clean, some near the largest std
    assert np.std(stds) > 0.15 * SIGMA  # not one std for every track
    # The law off draws as before: the same stream as jitter_recordings without the argument
    same = jitter_recordings(recs, SIGMA, np.random.default_rng(4))
    again = jitter_recordings(recs, SIGMA, np.random.default_rng(4), per_track=False)
    assert all(np.array_equal(a.positions, b.positions) for r, s in zip(same, again)
               for a, b in zip(r.tracks, s.tracks))


def test_per_track_noise_needs_a_largest_std_and_round_trips(tmp_path):
    with pytest.raises(ValueError, match="history_noise_per_track needs history_noise_m > 0"):
        TrainConfig(history_noise_per_track=True)
    out = tmp_path / "per_track"
    assert main(["train", "--out", str(out), "--codec-epochs", "1", "--policy-epochs", "1", "--max-batches", "2",
                 "--synthetic-recordings", "2", "--train-context", "request", "--history-noise", "0.05",
                 "--history-noise-per-track", "true", "--quiet", "--threads", "1"]) == 0
    train = from_dict(TrainConfig, json.loads((out / "manifest.json").read_text())["train_config"])
    assert train.history_noise_per_track and train.history_noise_m == 0.05
