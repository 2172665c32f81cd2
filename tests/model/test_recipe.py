"""Training options (TrainConfig): augmentation, the service's context, EMA, the epoch metric, the learning rate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.config import DataConfig, TrainConfig
from model.data.augment import augment_recordings, transform_recording
from model.data.synthetic import synthetic_recordings
from model.data.windows import make_windows
from model.diffusion.epoch_choice import ValSet, val_min_ade
from model.diffusion.train import policy_split, train_policy
from model.instants import instants, request_windows
from model.scene import neighbor_context, scene_features
from model.train import TrainJob, job_windows, policy_windows
from model.training_loop import lr_factor

DC = DataConfig()


def _dense(rec):
    n = max(t.start_step + len(t.positions) for t in rec.tracks)
    out = np.full((n, len(rec.tracks), 2), np.nan)
    for j, t in enumerate(rec.tracks):
        out[t.start_step:t.start_step + len(t.positions), j] = t.positions
    return out


def _turns(d):
    """Signed turn (cross product) between consecutive displacements (T-1, N, 2) -> (T-2, N)."""
    return d[:-1, ..., 0] * d[1:, ..., 1] - d[:-1, ..., 1] * d[1:, ..., 0]


def test_rotation_and_reflection_keep_the_scene_geometry():
    rec = synthetic_recordings(3, n_recordings=1)[0]
    for reflect in (False, True):
        moved = transform_recording(rec, 1.1, reflect)
        a, b = _dense(rec), _dense(moved)
        dist = lambda p: np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)  # noqa: E731
        np.testing.assert_allclose(dist(b), dist(a), atol=1e-9)  # every pairwise distance, every step
        # a rotation keeps the turning direction, a reflection reverses it for everybody
        d0, d1 = np.diff(a, axis=0), np.diff(b, axis=0)
        t0, t1 = _turns(d0), _turns(d1)
        ok = np.isfinite(t0) & (np.abs(t0) > 1e-6)
        np.testing.assert_array_equal(np.sign(t1[ok]), -np.sign(t0[ok]) if reflect else np.sign(t0[ok]))


def test_augmented_copies_are_seeded_and_features_see_through_rotations():
    recs = synthetic_recordings(4, n_recordings=2)
    one = augment_recordings(recs, 2, 0.5, np.random.default_rng(0))
    two = augment_recordings(recs, 2, 0.5, np.random.default_rng(0))
    assert len(one) == 6 and one[:2] == recs
    np.testing.assert_array_equal(one[4].tracks[0].positions, two[4].tracks[0].positions)
    # Agent-frame features: a rotated scene gives the same features to walkers, but for the first history
    # step, whose heading (hence context sectors) is the world x axis; a mirror mirrors lateral positions.
    inst = instants(recs[:1], 8, 2, 12)[5]
    feat = lambda r: scene_features(instants([r], 8, 2, 12)[5].histories, None, "neighbors", DC, 0.04)  # noqa: E731
    moving = np.array([np.linalg.norm(h[-1] - h[-2]) > 0.1 for h in inst.histories])
    base, rot, mir = feat(recs[0]), feat(transform_recording(recs[0], 2.0, False)), \
        feat(transform_recording(recs[0], 0.0, True))
    np.testing.assert_allclose(rot[moving][:, 1:], base[moving][:, 1:], atol=1e-6)
    np.testing.assert_allclose(mir[moving][..., 1], -base[moving][..., 1], atol=1e-6)


def test_scaled_copies_walk_faster_in_the_same_scene():
    rec = synthetic_recordings(3, n_recordings=1)[0]
    a, b = _dense(rec), _dense(transform_recording(rec, 0.7, True, scale=1.8))
    dist = lambda p: np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(dist(b), 1.8 * dist(a), atol=1e-9)  # every distance, every step
    speed = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=-1)  # noqa: E731
    np.testing.assert_allclose(speed(b), 1.8 * speed(a), atol=1e-9)  # same sampling rate: 1.8x the speed
    with pytest.raises(ValueError, match="scale"):
        transform_recording(rec, 0.0, False, scale=0.0)


def test_augment_scale_draws_factors_within_its_range_and_one_changes_nothing():
    recs = synthetic_recordings(4, n_recordings=2)
    plain = augment_recordings(recs, 3, 0.5, np.random.default_rng(0))
    same = augment_recordings(recs, 3, 0.5, np.random.default_rng(0), max_scale=1.0)
    for p, q in zip(plain, same):  # scale 1 keeps the rotation-only recipe's data, draw for draw
        np.testing.assert_array_equal(p.tracks[0].positions, q.tracks[0].positions)
    scaled = augment_recordings(recs, 40, 0.5, np.random.default_rng(0), max_scale=2.0)
    spread = lambda r: np.linalg.norm(np.diff(r.tracks[0].positions, axis=0), axis=1).sum()  # noqa: E731
    base = {r.name: spread(r) for r in recs}
    factors = np.array([spread(r) / base[r.name.split("@")[0]] for r in scaled[len(recs):]])
    assert factors.min() >= 0.5 - 1e-9 and factors.max() <= 2.0 + 1e-9
    assert (factors < 0.8).any() and (factors > 1.25).any()  # both ends of the range are drawn
    with pytest.raises(ValueError, match="augment_scale"):
        augment_recordings(recs, 1, 0.5, np.random.default_rng(0), max_scale=0.5)


def test_train_command_records_augment_scale_and_refuses_a_bad_one(tmp_path, capsys):
    from model.cli.main import build_parser, main, train_job

    argv = ["train", "--out", str(tmp_path / "b"), "--augment-scale", "1.5"]
    args = build_parser().parse_args(argv)
    args.argv = argv
    assert train_job(args).train.augment_scale == 1.5
    assert main(["train", "--out", str(tmp_path / "b"), "--augment-copies", "1", "--augment-scale", "0.5",
                 "--quiet"]) == 2
    assert "augment_scale must be a finite number >= 1" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_request_windows_carry_the_service_context():
    recs = synthetic_recordings(5, n_recordings=2)
    windows = make_windows(recs, DC)
    ours = request_windows(recs, DC)
    assert len(ours) == len(windows) and (ours.future_len >= DC.min_future_steps).all()
    inst = instants(recs, DC.obs_steps, DC.min_history, DC.future_steps, min_future=DC.min_future_steps)[0]
    ctx = neighbor_context(inst.histories, DC.context_sectors, DC.context_radius, DC.stationary_speed * DC.dt)
    np.testing.assert_array_equal(ours.context[0, :DC.obs_steps], ctx[inst.scored[0]])
    job = TrainJob(out=None, data_dir=None, train=TrainConfig(train_context="request"), synthetic_recordings=2)
    codec_train, _, policy_train, policy_val, _ = job_windows(job)
    assert len(codec_train) == len(policy_train) and (policy_val.future_len == 12).all()
    with pytest.raises(ValueError, match="train_context"):
        policy_windows(recs, DC, "oracle")


@pytest.fixture(scope="module")
def small(tiny_forecaster):
    """Windows, code table, geometry and a tiny policy config for quick policy training."""
    fc = tiny_forecaster
    w = make_windows(synthetic_recordings(6, n_recordings=3), DC)
    val = make_windows(synthetic_recordings(7, n_recordings=1), dataclasses.replace(DC, future_steps=12,
                                                                                    min_future_steps=12))
    pc = dataclasses.replace(fc.policy.cfg)
    return w, val, fc.table, fc.geo, pc


def _train(small, **over):
    w, val, table, geo, pc = small
    tc = TrainConfig(**{"seed": 3, "batch_size": 32, "policy_epochs": 1, "max_batches_per_epoch": 2, **over})
    return train_policy(pc, DC, w, val, table, geo, tc, progress=False)


def test_ema_weights_are_what_is_kept(small):
    w1 = _train(small, max_batches_per_epoch=1)[0].state_dict()  # after the first step
    w2 = _train(small)[0].state_dict()  # after the second
    ema = _train(small, ema_decay=0.5)[0].state_dict()
    for name, value in w2.items():
        if value.dtype.is_floating_point and not torch.equal(w1[name], value):
            torch.testing.assert_close(ema[name], 0.5 * w1[name] + 0.5 * value)  # not the last step's
    assert any(not torch.equal(ema[n], w2[n]) for n in w2)


def test_the_epoch_metric_val_min_ade_keeps_the_best_epoch_and_stops_early(small):
    w, val, table, geo, pc = small
    by_ade = {"epoch_metric": "val_min_ade", "epoch_metric_windows": 40, "epoch_metric_samples": 4}
    policy, m = _train(small, policy_epochs=5, policy_lr=3e-2, **by_ade)
    scores = [e["val_min_ade"] for e in m["epochs"]]
    assert m["best_epoch"] == int(np.argmin(scores)) and m["val_min_ade"] == min(scores)
    v_feats = policy_split(val, DC, table, geo, pc, 1).feats
    vs = ValSet.build(v_feats, val.history, val.future, val.future_len, 12, 40)
    assert val_min_ade(policy, vs, table, geo, 4, 3)[0] == pytest.approx(min(scores), abs=1e-9)
    _, stopped = _train(small, policy_epochs=6, patience=1, policy_lr=3e-2, **by_ade)
    runs = stopped["epochs_run"]
    assert runs == 6 or runs == stopped["best_epoch"] + 2  # one stale epoch, then the stop


def test_learning_rate_schedule():
    assert [lr_factor(e, 10, "cosine", 2) for e in (0, 1)] == [1 / 3, 2 / 3]
    assert lr_factor(2, 10, "cosine", 2) == 1.0 and lr_factor(6, 10, "cosine", 2) == pytest.approx(0.5)
    assert lr_factor(9, 10, "constant", 0) == 1.0
    with pytest.raises(ValueError):
        lr_factor(3, 10, "step", 0)


def test_history_dropout_is_the_share_of_truncated_training_histories_and_the_cli_sets_it(tmp_path, capsys):
    from model.cli.main import build_parser, train_job
    from model.data.truncation import random_truncation

    feats = np.ones((20000, 8, 13))
    obs, min_history = 8, 2
    cut_share = (obs - min_history) / (obs - min_history + 1)  # a cut history keeps all 8 points 1 time in 7
    for share in (0.0, 0.2, 0.5):
        out = random_truncation(feats, np.random.default_rng(0), share, min_history)
        truncated = (out[:, 0, -1] == 0).mean()  # the first step's validity flag is cleared
        assert truncated == pytest.approx(share * cut_share, abs=0.01)
        assert (out[:, -min_history:, -1] == 1).all()  # the last min_history points are always kept
    argv = ["train", "--out", str(tmp_path / "b"), "--history-dropout", "0.2"]
    args = build_parser().parse_args(argv)
    args.argv = argv
    assert train_job(args).policy.history_dropout == 0.2
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["train", "--out", str(tmp_path / "b"), "--history-dropout", "1.5"])
    assert exit_info.value.code == 2 and "must be in [0, 1]" in capsys.readouterr().err


def test_an_old_train_config_reads_with_its_renamed_and_added_keys():
    from model.config import to_dict
    from model.train import read_train_config

    new = TrainConfig(epoch_metric="val_min_ade", epoch_metric_samples=10, epoch_metric_windows=50)
    # as bundles wrote it before the epoch metric was named so, and before augment_scale and history_noise_m
    renamed = {"epoch_metric": "select_by", "epoch_metric_samples": "select_samples",
               "epoch_metric_windows": "select_windows"}
    old = {renamed.get(k, k): v for k, v in to_dict(new).items() if k not in ("augment_scale", "history_noise_m")}
    assert read_train_config(old) == new and read_train_config(to_dict(new)) == new
    with pytest.raises(ValueError, match="unknown config keys"):
        read_train_config(dict(old, select_epochs=3))


def test_the_train_command_takes_the_epoch_metric_and_its_old_flag(tmp_path):
    from model.cli.main import build_parser, train_job

    for flag in ("--epoch-metric", "--select-by"):
        argv = ["train", "--out", str(tmp_path / "b"), flag, "val_min_ade"]
        args = build_parser().parse_args(argv)
        args.argv = argv
        assert train_job(args).train.epoch_metric == "val_min_ade"
