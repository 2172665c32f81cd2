"""The best-of-K set generator: its loss, its training, and serving it from our bundle (real tiny models)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch

from model.checkpoint import CheckpointError, read_manifest, rewrite_bundle
from model.cli.main import main
from model.codec.chunking import decode_from, encode_search, start_frames
from model.config import DataConfig, to_dict
from model.data.synthetic import synthetic_recordings
from model.data.windows import make_windows
from model.fitting import FitConfig
from model.forecaster import Forecaster, SceneRequest, load_forecaster
from model.frames import agent_frame, to_frame
from model.metrics import constant_velocity, min_ade_fde
from model.representatives import choose, method_named
from model.scene import scene_features
from model.set_generator import (
    RESIDUAL_SCALE,
    STEP_RESIDUAL_SCALE,
    SetGenerator,
    SetGeneratorConfig,
    draw_world,
    set_noise,
)
from model.set_generator_train import SetGeneratorJob, run_set_generator_training
from service.settings import Settings
from tests.live_server import LiveServer

TRAIN = FitConfig(seed=0, epochs=10, batch_size=64, lr=3e-3, max_batches_per_epoch=30)


@pytest.fixture(scope="module")
def set_checkpoint(tiny_reach_checkpoint, tmp_path_factory) -> Path:
    """A set generator trained over the tiny bundle's codec (``train --stage set-generator``)."""
    torch.set_num_threads(1)
    return run_set_generator_training(SetGeneratorJob(
        out=tmp_path_factory.mktemp("setgen") / "set", codec_from=tiny_reach_checkpoint,
        progress=False, synthetic_recordings=8, train=TRAIN,
        model=SetGeneratorConfig(d_model=32, hidden=64, draws=8)))


@pytest.fixture(scope="module")
def attached(tiny_reach_checkpoint, set_checkpoint, tmp_path_factory) -> Path:
    """The tiny bundle with that set generator attached and serving (``--generator set``)."""
    out = tmp_path_factory.mktemp("setgen") / "bundle"
    assert main(["attach-set-generator", "--checkpoint", str(tiny_reach_checkpoint), "--from",
                 str(set_checkpoint), "--out", str(out), "--default-engine", "set"]) == 0
    return out


@pytest.fixture(scope="module")
def forecaster(attached) -> Forecaster:
    return Forecaster.load(attached)


def _histories(n: int, seed: int, speed: float = 1.0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, n)
    step = speed * 0.4 * np.stack([np.cos(heading), np.sin(heading)], -1)
    return [p0 + step[i] * np.arange(8)[:, None] for i, p0 in enumerate(rng.uniform(-3, 3, (n, 2)))]


def test_the_loss_is_the_best_of_k_score_over_the_horizons_each_window_reaches():
    cfg = SetGeneratorConfig(d_model=8, hidden=16, decoder_layers=1, noise_dim=3, draws=5, horizons=(2, 4), max_steps=4,
                             obs_steps=3, context_dim=0)
    model = SetGenerator(cfg)
    feats = torch.randn(3, 3, 5)
    future = torch.randn(3, 4, 2)
    mask = torch.tensor([[True] * 4, [True, True, True, False], [True] * 4])  # window 1 reaches step 2 only
    loss = model.loss(feats, future, mask, torch.Generator().manual_seed(0))
    z = torch.randn((3, 5, 3), generator=torch.Generator().manual_seed(0))  # the same draw of noise
    with torch.no_grad():
        dist = (model.generate(feats, z) - future[:, None]).norm(dim=-1)  # (window, draw, step)
    scores = [float((dist[w, :, :h].mean(-1) + dist[w, :, h - 1]).min())
              for w in range(3) for h in (2, 4) if mask[w, h - 1]]
    assert len(scores) == 5 and loss.item() == pytest.approx(np.mean(scores), rel=1e-6)


def test_speed_scaled_draws_spread_in_step_lengths_above_the_floor():
    cfg = SetGeneratorConfig(d_model=8, hidden=16, decoder_layers=1, noise_dim=3, max_steps=4, obs_steps=3,
                             context_dim=0, horizons=(4,))
    scaled = SetGenerator(cfg)
    meters = SetGenerator(dataclasses.replace(cfg, speed_scaled=False))
    meters.load_state_dict(scaled.state_dict())
    feats = torch.zeros(2, 3, 5)
    feats[:, -1, 2] = torch.tensor([0.5, 0.05])  # last steps of 0.5 m and 0.05 m (under the 0.12 m floor)
    z = torch.randn(2, 6, 3)
    with torch.no_grad():
        constant = feats[:, -1, 2:4][:, None, None] * torch.arange(1, 5.0)[None, None, :, None]
        spread_scaled, spread_meters = scaled.generate(feats, z) - constant, meters.generate(feats, z) - constant
    unit = torch.tensor([0.5, 0.12])[:, None, None, None]
    torch.testing.assert_close(spread_scaled, spread_meters * unit * STEP_RESIDUAL_SCALE / RESIDUAL_SCALE)


def test_set_generators_written_before_speed_scaling_read_as_unscaled():
    from model.bundle import config_of

    old = {k: v for k, v in to_dict(SetGeneratorConfig()).items() if k not in ("speed_scaled", "step_floor")}
    cfg = config_of({"configs": {"set_generator": old}}, "set_generator", SetGeneratorConfig, "old")
    assert cfg.speed_scaled is False and cfg.step_floor == 0.12


def test_the_config_refuses_horizons_beyond_its_steps():
    with pytest.raises(ValueError, match="horizons"):
        SetGeneratorConfig(horizons=(12, 30), max_steps=24)
    with pytest.raises(ValueError, match="draws"):
        SetGeneratorConfig(draws=0)


def test_trained_draws_cover_held_out_futures_better_than_constant_velocity(set_checkpoint):
    fc = load_forecaster(set_checkpoint)
    assert fc.info.kind == fc.info.default_engine == "set-generator" and fc.info.engines == ("set-generator",)
    w = make_windows(synthetic_recordings(555, n_recordings=2), DataConfig(future_steps=12, min_future_steps=12))
    w = w.select(np.arange(0, len(w), 6))
    out = fc.forecast([SceneRequest(list(w.history), 10, 3, 0.0, 1, contexts=list(w.context[:, :8]))])[0]
    cv = constant_velocity(w.history, 12)[:, None]
    ade, fde = min_ade_fde(out.trajectories, w.future)
    cv_ade, cv_fde = min_ade_fde(cv, w.future)
    assert ade < 0.8 * cv_ade and fde < 0.8 * cv_fde


def test_served_draws_are_decoded_tokens_and_depend_only_on_their_seed(forecaster):
    a = SceneRequest(_histories(3, 0), 4, 3, 0.0, 11)
    b = SceneRequest([h[-n:] for h, n in zip(_histories(4, 1), (2, 5, 8, 3))], 6, 2, 0.0, 12)
    alone = forecaster.forecast([a])[0]
    together = forecaster.forecast([b, a])
    np.testing.assert_array_equal(alone.trajectories, together[1].trajectories)
    np.testing.assert_array_equal(alone.tokens, together[1].tokens)
    assert together[0].trajectories.shape == (4, 6, 8, 2) and alone.trajectories.shape == (3, 4, 12, 2)
    for i, h in enumerate(a.histories):  # every trajectory is decode(history, its tokens)
        decoded = forecaster.decode([h] * 4, list(alone.tokens[i]))
        np.testing.assert_allclose(np.stack(decoded), alone.trajectories[i], atol=1e-9)
    assert ((alone.feasibility >= 0) & (alone.feasibility <= 1)).all()
    other = forecaster.forecast([SceneRequest(a.histories, 4, 3, 0.0, 99)])[0]
    assert not np.array_equal(other.trajectories, alone.trajectories)


def test_the_attached_generator_serves_what_the_set_generator_checkpoint_serves(forecaster, set_checkpoint):
    req = SceneRequest(_histories(5, 2), 7, 3, 0.0, 3)
    np.testing.assert_array_equal(forecaster.forecast([req])[0].tokens,
                                  load_forecaster(set_checkpoint).forecast([req])[0].tokens)


def test_representatives_of_set_draws_are_drawn_samples_with_sorted_weights(forecaster):
    hist = _histories(2, 3)
    out = forecaster.forecast([SceneRequest(hist, 4, 3, 0.0, 5, draw=40)])[0]
    np.testing.assert_allclose(out.weights.sum(1), 1.0)
    assert (np.diff(out.weights, axis=1) <= 0).all()
    drawn = forecaster.forecast([SceneRequest(hist, 40, 3, 0.0, 5)])[0]  # the same 40 draws (same seed)
    for a in range(2):
        for s in range(4):
            match = (drawn.tokens[a] == out.tokens[a, s]).all(1)
            assert match.any()  # a representative is one of the draws, tokens and trajectory
            np.testing.assert_array_equal(drawn.trajectories[a][match][0], out.trajectories[a, s])


def test_representatives_are_chosen_among_the_continuous_draws_and_only_they_are_encoded(forecaster,
                                                                                        set_checkpoint):
    # The service's answer equals: draw M continuous futures from the request's seed, choose K of them by the
    # bundle's selection (feasibility of the draws themselves), encode those K and decode them.
    hist = _histories(3, 4)
    req = SceneRequest(hist, 4, 3, 0.0, 8, draw=30)
    out = forecaster.forecast([req])[0]
    model, geo = forecaster.set_generators[0], forecaster.geo
    z = set_noise(torch.Generator().manual_seed(8), 3, 30, model.cfg.noise_dim, forecaster.inference.set_noise_scale)
    feats = torch.as_tensor(scene_features(hist, None, forecaster.context_source, forecaster.data_cfg,
                                           geo.min_step), dtype=torch.float32)
    draws = draw_world(model, feats, z, hist, 12, geo.min_step)  # (3, 30, 12, 2)
    feas = forecaster.feasibility([h for h in hist for _ in range(30)], draws.reshape(90, 12, 2)).reshape(3, 30)
    idx, weights = choose(draws, feas, 4, method_named(forecaster.inference.selection))
    np.testing.assert_allclose(out.weights, weights)
    for a in range(3):
        chosen = draws[a, idx[a]]  # (4, 12, 2)
        tokens = encode_search(np.repeat(hist[a][None], 4, 0), chosen, forecaster.table, geo,
                               forecaster.inference.set_beam)
        np.testing.assert_array_equal(out.tokens[a], tokens)
        np.testing.assert_allclose(out.trajectories[a], np.stack(forecaster.decode([hist[a]] * 4, list(tokens))),
                                   atol=1e-9)
    # The set-generator checkpoint (the benchmarks' form) chooses the same way.
    np.testing.assert_array_equal(load_forecaster(set_checkpoint).forecast([req])[0].tokens, out.tokens)


def _lateral_ends(fc: Forecaster, hist: list[np.ndarray], traj: np.ndarray) -> np.ndarray:
    """Each sample's last point across its agent's heading ``(A, S)`` (> 0: left of the walker)."""
    origin, heading = agent_frame(np.stack(hist), fc.geo.min_step)
    return to_frame(traj, origin[:, None], heading[:, None])[..., -1, 1]


def test_the_mirror_symmetric_generator_draws_each_future_in_the_world_or_in_its_mirror(attached):
    # A generator biased to one side: every draw turns left (its last layer's bias alone sets the output).
    fc = Forecaster.load(attached)
    last = fc.set_generators[0].decoder[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, 1.0] * fc.set_generators[0].cfg.max_steps))
    hist = _histories(3, 11)
    req = SceneRequest(hist, 40, 3, 0.0, 5)
    plain = fc.forecast([req])[0]
    assert (_lateral_ends(fc, hist, plain.trajectories) > 0.3).all()
    sym = fc.with_inference(set_mirror=True).forecast([req])[0]
    side = _lateral_ends(fc, hist, sym.trajectories)
    assert (np.abs(side) > 0.3).all()
    right = side < 0
    assert (right.sum(1) >= 8).all() and (right.sum(1) <= 32).all()  # each draw mirrored with p = 1/2 (40 draws)
    # The draws left unmirrored are the plain generator's, draw for draw (the same noise z from the seed).
    np.testing.assert_array_equal(sym.tokens[~right], plain.tokens[~right])
    # The mirrored draw is the mirrored world's draw, mirrored back: the mirrored request's unmirrored draws.
    mirrored = fc.forecast([dataclasses.replace(req, histories=[h * [1.0, -1.0] for h in hist])])[0]
    back = mirrored.trajectories * [1.0, -1.0]
    np.testing.assert_allclose(_lateral_ends(fc, hist, back)[~right], -side[~right], atol=1e-9)
    # A request with its own contexts cannot be mirrored: it gets the plain generator's draws.
    ctx = [np.zeros((len(h), fc.data_cfg.context_dim)) for h in hist]
    with_ctx = dataclasses.replace(req, contexts=ctx)
    off = fc.with_inference(set_mirror=False).forecast([with_ctx])[0].tokens
    np.testing.assert_array_equal(fc.with_inference(set_mirror=True).forecast([with_ctx])[0].tokens, off)


def test_set_inference_switches_the_mirror_on_and_refuses_a_non_boolean(attached, tmp_path, capsys):
    out = tmp_path / "mirror"
    assert main(["set-inference", "--checkpoint", str(attached), "--out", str(out), "--set-mirror", "true"]) == 0
    assert read_manifest(out)["configs"]["inference"]["set_mirror"] is True
    assert Forecaster.load(out).inference.set_mirror is True and Forecaster.load(attached).inference.set_mirror is False
    with pytest.raises(SystemExit):
        main(["set-inference", "--checkpoint", str(attached), "--out", str(tmp_path / "x"), "--set-mirror", "half"])
    assert "expected true or false" in capsys.readouterr().err and not (tmp_path / "x").exists()


@pytest.fixture(scope="module")
def second_set_checkpoint(tiny_reach_checkpoint, tmp_path_factory) -> Path:
    """A second set generator of the same recipe and codec, from another training seed."""
    torch.set_num_threads(1)
    return run_set_generator_training(SetGeneratorJob(
        out=tmp_path_factory.mktemp("setgen") / "set1", codec_from=tiny_reach_checkpoint,
        progress=False, synthetic_recordings=8, train=dataclasses.replace(TRAIN, seed=1),
        model=SetGeneratorConfig(d_model=32, hidden=64, draws=8)))


def test_an_ensemble_draws_each_future_from_one_of_its_members(tiny_reach_checkpoint, set_checkpoint,
                                                               second_set_checkpoint, tmp_path):
    bundles = {}
    for name, sources in (("a", [set_checkpoint]), ("b", [second_set_checkpoint]),
                          ("ab", [set_checkpoint, second_set_checkpoint])):
        bundles[name] = tmp_path / name
        assert main(["attach-set-generator", "--checkpoint", str(tiny_reach_checkpoint), "--out", str(bundles[name]),
                     "--from", *map(str, sources), "--default-engine", "set"]) == 0
    m = read_manifest(bundles["ab"])
    assert m["configs"]["set_generator_members"] == 2 and "set_generator_members" not in read_manifest(bundles["a"])[
        "configs"]
    assert [r["trained_from"]["checkpoint_sha256"] for r in m["metrics"]["set_generator"]["members"]] == [
        read_manifest(s)["bundle_sha256"] for s in (set_checkpoint, second_set_checkpoint)]
    assert len(Forecaster.load(bundles["ab"]).set_generators) == 2
    req = SceneRequest(_histories(3, 12), 20, 3, 0.0, 6)
    tokens = {name: Forecaster.load(path).forecast([req])[0].tokens for name, path in bundles.items()}
    # Every draw of the ensemble is the draw one member alone makes from the same noise, and both members draw.
    from_a = (tokens["ab"] == tokens["a"]).all(-1)
    from_b = (tokens["ab"] == tokens["b"]).all(-1)
    assert (from_a | from_b).all() and from_a.any() and from_b.any()
    assert not (tokens["a"] == tokens["b"]).all(-1).any()  # the members differ, so the test tells them apart


def test_an_ensemble_of_unlike_generators_or_a_bad_member_count_is_refused(tiny_reach_checkpoint, set_checkpoint,
                                                                         tmp_path, capsys):
    other = run_set_generator_training(SetGeneratorJob(
        out=tmp_path / "wide", codec_from=tiny_reach_checkpoint, progress=False,
        synthetic_recordings=2, train=dataclasses.replace(TRAIN, epochs=1, max_batches_per_epoch=1),
        model=SetGeneratorConfig(d_model=32, hidden=48, draws=8)))
    assert main(["attach-set-generator", "--checkpoint", str(tiny_reach_checkpoint), "--out", str(tmp_path / "x"),
                 "--from", str(set_checkpoint), str(other)]) == 2
    assert "share one config" in capsys.readouterr().err and not (tmp_path / "x").exists()
    one = tmp_path / "one"
    assert main(["attach-set-generator", "--checkpoint", str(tiny_reach_checkpoint), "--out", str(one),
                 "--from", str(set_checkpoint)]) == 0
    m = read_manifest(one)
    rewrite_bundle(one, dict(m, configs=dict(m["configs"], set_generator_members=0)), tmp_path / "odd")
    with pytest.raises(CheckpointError, match="set_generator_members must be an integer >= 1"):
        Forecaster.load(tmp_path / "odd")
    rewrite_bundle(one, dict(m, configs=dict(m["configs"], set_generator_members=2)), tmp_path / "short")
    with pytest.raises(CheckpointError, match="set generator 1"):  # the file holds one member's tensors
        Forecaster.load(tmp_path / "short")


def test_a_guided_request_gets_the_guided_policy(forecaster, attached, tiny_reach_checkpoint, capsys):
    # The set generator cannot guide: it draws the unguided requests (the default, scale 0), and a request that
    # asks for guidance is answered by the bundle's guided policy, as the bundle without the generator answers.
    assert forecaster.info.default_guidance_scale == 0.0 and forecaster.info.kind == "reachcast"
    assert forecaster.info.default_engine == "set"
    assert Forecaster.load(tiny_reach_checkpoint).info.default_engine == "policy"
    guided = SceneRequest(_histories(3, 6), 5, 3, 1.0, 8)
    unguided = SceneRequest(_histories(2, 7), 4, 3, 0.0, 9)
    policy = Forecaster.load(tiny_reach_checkpoint)
    both = forecaster.forecast([unguided, guided])
    np.testing.assert_array_equal(both[1].tokens, policy.forecast([guided])[0].tokens)
    np.testing.assert_array_equal(both[0].tokens, forecaster.forecast([unguided])[0].tokens)
    assert not np.array_equal(both[0].tokens, policy.forecast([unguided])[0].tokens)  # the generator's draws
    assert main(["set-inference", "--checkpoint", str(attached), "--default-guidance-scale", "1"]) == 2
    assert "default_guidance_scale must be 0 with default_engine 'set'" in capsys.readouterr().err


def test_switching_back_to_the_policy_serves_the_policy(attached, tiny_reach_checkpoint, tmp_path):
    back = tmp_path / "back"
    assert main(["set-inference", "--checkpoint", str(attached), "--out", str(back), "--default-engine", "policy",
                 "--default-guidance-scale", "1"]) == 0
    req = SceneRequest(_histories(3, 4), 5, 3, 1.0, 8)
    np.testing.assert_array_equal(Forecaster.load(back).forecast([req])[0].tokens,
                                  Forecaster.load(tiny_reach_checkpoint).forecast([req])[0].tokens)


def test_default_engine_set_needs_a_set_generator(tiny_reach_checkpoint, tmp_path, capsys):
    assert main(["set-inference", "--checkpoint", str(tiny_reach_checkpoint), "--out", str(tmp_path / "x"),
                 "--default-engine", "set"]) == 2
    assert "attach-set-generator" in capsys.readouterr().err and not (tmp_path / "x").exists()
    m = read_manifest(tiny_reach_checkpoint)
    inference = dict(m["configs"]["inference"], default_engine="set", default_guidance_scale=0.0)
    rewrite_bundle(tiny_reach_checkpoint, dict(m, configs=dict(m["configs"], inference=inference)), tmp_path / "odd")
    with pytest.raises(CheckpointError, match="needs a set generator"):
        Forecaster.load(tmp_path / "odd")


def test_a_manifest_and_a_command_line_with_the_old_name_generator_still_work(attached, tmp_path):
    """Bundles written before default_engine had its name store it as "generator"; --generator is its old flag."""
    m = read_manifest(attached)
    inference = {("generator" if k == "default_engine" else k): v for k, v in m["configs"]["inference"].items()}
    assert inference["generator"] == "set" and "default_engine" not in inference
    rewrite_bundle(attached, dict(m, configs=dict(m["configs"], inference=inference)), tmp_path / "old")
    assert Forecaster.load(tmp_path / "old").info.default_engine == "set"
    assert main(["set-inference", "--checkpoint", str(tmp_path / "old"), "--out", str(tmp_path / "back"),
                 "--generator", "policy", "--default-guidance-scale", "1"]) == 0
    written = read_manifest(tmp_path / "back")["configs"]["inference"]
    assert written["default_engine"] == "policy" and "generator" not in written


def test_attaching_refuses_a_generator_of_another_codec(set_checkpoint, tmp_path, capsys):
    from model.train import build_tiny_checkpoint

    other = build_tiny_checkpoint(tmp_path / "other", seed=1)  # another codec
    assert main(["attach-set-generator", "--checkpoint", str(other), "--from", str(set_checkpoint)]) == 2
    assert "another codec" in capsys.readouterr().err
    assert "set_generator" not in read_manifest(other)["configs"]


def test_the_attached_bundle_records_the_generator_and_its_training(attached, set_checkpoint):
    m = json.loads((attached / "manifest.json").read_text())
    assert "set_generator.safetensors" in m["files"] and m["configs"]["inference"]["default_engine"] == "set"
    assert m["configs"]["set_generator"]["draws"] == 8
    trained = m["metrics"]["set_generator"]
    assert trained["trained_from"]["checkpoint_sha256"] == read_manifest(set_checkpoint)["bundle_sha256"]
    assert trained["epochs"] == TRAIN.epochs and trained["train_seconds"] > 0
    assert trained["trained_from"]["build"] == read_manifest(set_checkpoint)["build"]
    assert m["build"][-1]["argv"][:2] == ["reachcast", "attach-set-generator"]


def test_the_cli_trains_a_set_generator_and_refuses_bad_draws(tiny_reach_checkpoint, tmp_path, capsys):
    base = ["train", "--stage", "set-generator", "--codec-from", str(tiny_reach_checkpoint), "--quiet",
            "--out", str(tmp_path / "s")]
    assert main(base + ["--set-draws", "0"]) == 2
    assert "draws must be >= 1" in capsys.readouterr().err and not (tmp_path / "s").exists()
    assert main(base + ["--set-hidden", "0"]) == 2
    assert "hidden must be >= 1" in capsys.readouterr().err and not (tmp_path / "s").exists()
    assert main(base + ["--set-epochs", "1", "--max-batches", "2", "--set-d-model", "16", "--set-draws", "4",
                        "--set-horizons", "8", "--set-residuals", "meters", "--set-hidden", "24",
                        "--set-fde-weight", "2", "--seed", "3", "--threads", "1"]) == 0
    m = json.loads((tmp_path / "s" / "manifest.json").read_text())
    cfg = m["configs"]["set_generator"]
    assert cfg["draws"] == 4 and cfg["horizons"] == [8] and cfg["speed_scaled"] is False
    assert cfg["hidden"] == 24 and cfg["fde_weight"] == 2.0 and cfg["d_model"] == 16
    assert m["kind"] == "set-generator" and m["train_config"]["epochs"] == 1 and m["train_config"]["seed"] == 3
    assert m["build"][0]["argv"][:4] == ["reachcast", "train", "--stage", "set-generator"]


def test_the_set_generator_is_trained_by_train_and_its_options_by_no_other_stage(tiny_reach_checkpoint, tmp_path,
                                                                                 capsys):
    out = str(tmp_path / "s")
    assert main(["train", "--stage", "set-generator", "--out", out, "--quiet"]) == 2
    assert "needs --codec-from" in capsys.readouterr().err
    assert main(["train", "--stage", "policy", "--out", out, "--set-epochs", "2", "--codec-from", out]) == 2
    assert "--codec-from, --set-epochs go with --stage set-generator only" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # train-baseline keeps the paper's two baselines
        main(["train-baseline", "--kind", "set-generator", "--codec-from", str(tiny_reach_checkpoint), "--out", out])
    assert "invalid choice: 'set-generator'" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_the_matrix_form_search_picks_the_codes_of_the_direct_search(forecaster):
    # encode_search scores codes by |t|^2 - 2 t.c + |c|^2; the direct difference must give the same greedy codes.
    rng = np.random.default_rng(0)
    hist = np.cumsum(rng.normal([0.3, 0.0], 0.05, (50, 8, 2)), 1)
    fut = hist[:, -1:] + np.cumsum(rng.normal([0.3, 0.0], 0.1, (50, 8, 2)), 1)
    fc = forecaster
    tokens = encode_search(hist, fut, fc.table, fc.geo, beam=1)
    frame = start_frames(list(hist), fc.geo)
    for j in range(2):  # token j is the nearest code to the truth, placed after the decoded prefix
        cands = np.concatenate([np.repeat(tokens[:, :j][:, None], len(fc.table), 1),
                                np.broadcast_to(np.arange(len(fc.table))[None, :, None], (50, len(fc.table), 1))], 2)
        err = np.stack([((decode_from(frame, cands[:, c], fc.table, fc.geo)[:, 4 * j:] - fut[:, 4 * j:4 * j + 4])
                         ** 2).sum((1, 2)) for c in range(len(fc.table))], 1)
        np.testing.assert_array_equal(tokens[:, j], err.argmin(1))


def test_the_service_serves_an_attached_set_generator(attached):
    history = [[0.4 * i, 0.1 * i] for i in range(8)]
    with LiveServer(Settings(checkpoint=str(attached))) as live:
        info = httpx.get(live.url + "/v1/model", timeout=30).json()
        assert info["default_engine"] == "set" and info["default_guidance_scale"] == 0.0
        assert info["checkpoint_sha256"] == read_manifest(attached)["bundle_sha256"]
        body = {"agents": [{"id": "a", "history": history}], "num_samples": 3, "seed": 4, "num_tokens": 2}
        r = httpx.post(live.url + "/v1/forecast", json=body, timeout=60)
        assert r.status_code == 200, r.text
        forecast = r.json()["forecasts"][0]
        decoded = httpx.post(live.url + "/v1/decode", timeout=60, json={"items": [
            {"history": history, "tokens": t} for t in forecast["tokens"]]}).json()["items"]
        for sample, item in zip(forecast["trajectories"], decoded):
            np.testing.assert_allclose(item["trajectory"], sample, atol=1e-4)
        r = httpx.post(live.url + "/v1/forecast", json=dict(body, guidance_scale=1.0), timeout=60)
        assert r.status_code == 200, r.text  # answered by the guided policy


def test_copying_a_bundle_with_a_set_generator_keeps_it(attached, tmp_path):
    shutil.copytree(attached, tmp_path / "copy")
    assert Forecaster.load(tmp_path / "copy").set_generators
