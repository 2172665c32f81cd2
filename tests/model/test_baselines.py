"""The benchmark baselines (Diffusion-BC, Transformer-discrete): tiny real models on synthetic walkers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from model.baselines.autoregressive import ARConfig
from model.baselines.diffusion_bc import DiffusionBCConfig, agent_frames
from model.baselines.train import BaselineJob, BaselineTrainConfig, run_baseline_training
from model.checkpoint import CheckpointError, identity_of, read_manifest, rewrite_bundle
from model.codec.chunking import decode_from, start_frames
from model.config import DataConfig
from model.data.synthetic import synthetic_recordings
from model.data.windows import make_windows
from model.engines.registry import KINDS
from model.forecaster import SceneRequest, load_forecaster
from model.metrics import min_ade_fde

TRAIN = BaselineTrainConfig(seed=0, epochs=8, batch_size=64, lr=3e-3, max_batches_per_epoch=20)


@pytest.fixture(scope="module")
def codec_bundle(tmp_path_factory):
    """A codec-only bundle (tiny HAQ codec, a few seconds) with small reachable sets: the --codec-from."""
    from model.bundle import add_reach
    from model.config import CodecConfig, ReachConfig, TrainConfig
    from model.reach.solver import build_cache
    from model.train import TrainJob, run_training

    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("baselines") / "codec"
    run_training(TrainJob(
        out=path, data_dir=None, stage="codec", progress=False, synthetic_recordings=6,
        codec=CodecConfig(codebook_size=64, code_dim=32, top_codebook_size=16, hidden=64),
        train=TrainConfig(seed=0, codec_epochs=6, batch_size=64, codec_lr=3e-3, max_batches_per_epoch=30,
                          encode_beam=1, val_stride=1)))
    cfg = ReachConfig(v_max=(1.0, 2.0), nx=15, nv=5, ntheta=8, n_v0=2, substeps=1)
    return add_reach(path, cfg, build_cache(cfg, 0.4, 4, progress=False), {"default_guidance_scale": 1.0})


def _train(kind: str, codec_bundle: Path, out: Path) -> Path:
    return run_baseline_training(BaselineJob(
        kind=kind, out=out, codec_from=codec_bundle, progress=False, synthetic_recordings=8, train=TRAIN,
        diffusion=DiffusionBCConfig(d_model=32, hidden=64, n_heads=2),
        autoregressive=ARConfig(d_model=32, hidden=64, n_heads=2)))


@pytest.fixture(scope="module")
def dbc_path(codec_bundle, tmp_path_factory):
    return _train("diffusion-bc", codec_bundle, tmp_path_factory.mktemp("baselines") / "dbc")


@pytest.fixture(scope="module")
def ar_path(codec_bundle, tmp_path_factory):
    return _train("autoregressive", codec_bundle, tmp_path_factory.mktemp("baselines") / "ar")


@pytest.fixture(scope="module")
def dbc(dbc_path):
    return load_forecaster(dbc_path)


@pytest.fixture(scope="module")
def ar(ar_path):
    return load_forecaster(ar_path)


@pytest.fixture(scope="module")
def test_windows():
    """Held-out synthetic 8 -> 12 windows (other seeds than training and validation)."""
    w = make_windows(synthetic_recordings(555, n_recordings=2), DataConfig(future_steps=12, min_future_steps=12))
    return w.select(np.arange(0, len(w), 6))


def _forecast(fc, w, samples=10, scale=0.0, seed=1):
    req = SceneRequest(list(w.history), samples, 3, scale, seed, contexts=list(w.context[:, :8]))
    return fc.forecast([req])[0]


def _histories(n, seed, speed):
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, n)
    step = speed * 0.4 * np.stack([np.cos(heading), np.sin(heading)], -1)
    return [p0 + step[i] * np.arange(8)[:, None] for i, p0 in enumerate(rng.uniform(-3, 3, (n, 2)))]


def test_diffusion_bc_beats_gaussian_futures(dbc, test_windows):
    w = test_windows
    out = _forecast(dbc, w)
    assert dbc.info.kind == "diffusion-bc" and dbc.info.engines == ("diffusion-bc",)
    assert out.trajectories.shape == (len(w), 10, 12, 2) and (out.tokens == -1).all()
    # Reference: the model's own prior, x ~ N(0, I) in normalised displacements, i.e. random steps
    # around the training data's mean step, placed in each agent's frame.
    origin, heading = agent_frames(list(w.history), dbc.geo.min_step)
    x = torch.randn((len(w) * 10, 12, 2), generator=torch.Generator().manual_seed(0))
    net = dbc.engines["diffusion-bc"].model
    ref = net.to_world(x, origin.repeat_interleave(10, 0), heading.repeat_interleave(10, 0))
    ref_ade, _ = min_ade_fde(ref.double().numpy().reshape(len(w), 10, 12, 2), w.future)
    ade, _ = min_ade_fde(out.trajectories, w.future)
    assert ade < 0.8 * ref_ade


def test_autoregressive_beats_uniform_tokens(ar, test_windows):
    w = test_windows
    out = _forecast(ar, w)
    assert ar.info.kind == "autoregressive" and ar.info.guidable_engines == ()
    hists = [h for h in w.history for _ in range(10)]
    for i in range(0, len(hists), 37):  # trajectories are the codec's decode of the sampled tokens
        a, s = divmod(i, 10)
        np.testing.assert_array_equal(decode_from(start_frames([hists[i]], ar.geo), out.tokens[a, s][None],
                                                  ar.table, ar.geo)[0], out.trajectories[a, s])
    uniform = np.random.default_rng(0).integers(0, ar.codec.cfg.codebook_size, (len(hists), 3))
    ref = decode_from(start_frames(hists, ar.geo), uniform, ar.table, ar.geo).reshape(len(w), 10, 12, 2)
    assert min_ade_fde(out.trajectories, w.future)[0] < 0.8 * min_ade_fde(ref, w.future)[0]


@pytest.mark.parametrize("name,scale", [("dbc", 0.0), ("dbc", 1.0), ("ar", 0.0)])
def test_same_seed_same_output_whatever_the_batch(name, scale, request):
    fc = request.getfixturevalue(name)
    a = SceneRequest(_histories(3, 0, 1.2), 4, 3, scale, 11)
    b = SceneRequest(_histories(5, 1, 0.8), 6, 3, 0.0, 12)
    c = SceneRequest(_histories(1, 2, 1.0), 3, 2, scale, 13)
    alone = fc.forecast([a])[0]
    together = fc.forecast([b, a, c])
    np.testing.assert_array_equal(alone.trajectories, together[1].trajectories)
    np.testing.assert_array_equal(alone.tokens, together[1].tokens)
    np.testing.assert_array_equal(alone.feasibility, together[1].feasibility)
    assert together[2].trajectories.shape == (1, 3, 8, 2)
    other = fc.forecast([SceneRequest(a.histories, 4, 3, scale, 99)])[0]
    assert not np.array_equal(other.trajectories, alone.trajectories)


@pytest.mark.parametrize("name", ["dbc", "ar"])
def test_a_copied_checkpoint_loads_and_answers_alike(name, request, tmp_path):
    fc = request.getfixturevalue(name)
    again = load_forecaster(shutil.copytree(fc.loaded.path, tmp_path / "copy"))
    assert again.info == fc.info and again.data_cfg == fc.data_cfg
    req = SceneRequest(_histories(4, 3, 1.0), 5, 3, 1.0 if name == "dbc" else 0.0, 21)  # AR cannot guide
    first, second = fc.forecast([req])[0], again.forecast([req])[0]
    np.testing.assert_array_equal(first.trajectories, second.trajectories)
    np.testing.assert_array_equal(first.feasibility, second.feasibility)


def test_guidance_raises_feasibility_from_an_infeasible_start(dbc):
    # A fast start (1.9 m/s): unguided samples often leave the reachable sets; guidance pulls them back.
    hist = _histories(6, seed=0, speed=1.9)
    unguided = dbc.forecast([SceneRequest(hist, 16, 3, 0.0, 7)])[0]
    guided = dbc.forecast([SceneRequest(hist, 16, 3, 1.0, 7)])[0]
    assert unguided.feasibility.mean() < 1.0
    assert guided.feasibility.mean() > unguided.feasibility.mean()


def test_manifests_and_loading(dbc_path, ar_path, codec_bundle, dbc, ar, tmp_path):
    for path, kind in ((dbc_path, "diffusion-bc"), (ar_path, "autoregressive")):
        m = json.loads((path / "manifest.json").read_text())
        assert m["kind"] == kind and m["train_seconds"] > 0 and "reach.safetensors" in m["files"]
        assert m["metrics"]["epochs"] == TRAIN.epochs and m["train_config"]["epochs"] == TRAIN.epochs
        assert m["configs"]["data"] == json.loads((codec_bundle / "manifest.json").read_text())["configs"]["data"]
    assert dbc.info.default_guidance_scale == 1.0 and ar.info.default_guidance_scale == 0.0
    for fc, path in ((dbc, dbc_path), (ar, ar_path)):  # the identity of the whole bundle, not of its weights
        assert fc.info.checkpoint_sha256 == json.loads((path / "manifest.json").read_text())["bundle_sha256"]
    gt = np.stack([h[-1] + (h[-1] - h[-2]) * np.arange(1, 13)[:, None] for h in _histories(3, 4, 1.0)])
    assert dbc.feasibility(_histories(3, 4, 1.0), gt).shape == (3,)
    with pytest.raises(CheckpointError, match="holds no policy"):  # no kind: our model, and this bundle has no policy
        load_forecaster(codec_bundle)
    m = json.loads((ar_path / "manifest.json").read_text())
    (tmp_path / "odd").mkdir()
    odd = dict(m, kind="gan")
    (tmp_path / "odd" / "manifest.json").write_text(json.dumps(dict(odd, bundle_sha256=identity_of(odd))))
    with pytest.raises(CheckpointError, match="unknown kind 'gan'"):
        load_forecaster(tmp_path / "odd")
    with pytest.raises(CheckpointError, match="expected 'diffusion-bc'"):
        KINDS["diffusion-bc"].load(ar_path)
    with pytest.raises(ValueError, match="num_tokens"):
        ar.forecast([SceneRequest(_histories(1, 0, 1.0), 2, ar.info.max_tokens + 1, 0.0, 0)])


def test_cli_trains_and_reports_bad_inputs(codec_bundle, tmp_path, capsys):
    from model.cli.main import main

    base = ["train-baseline", "--kind", "autoregressive", "--out", str(tmp_path / "ar"), "--quiet"]
    assert main(base + ["--codec-from", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(base + ["--codec-from", str(codec_bundle), "--epochs", "0"]) == 2
    assert "epochs" in capsys.readouterr().err
    assert main(base + ["--codec-from", str(codec_bundle), "--data-dir", str(tmp_path), "--scene", "mars"]) == 2
    assert "unknown scene" in capsys.readouterr().err
    assert main(base + ["--codec-from", str(codec_bundle), "--epochs", "1", "--max-batches", "2",
                        "--d-model", "16", "--threads", "1"]) == 0
    assert load_forecaster(tmp_path / "ar").info.kind == "autoregressive"


@pytest.mark.parametrize("name", ["dbc", "ar"])
def test_short_histories_work(name, request):
    fc = request.getfixturevalue(name)
    hist = [h[-n:] for h, n in zip(_histories(3, 5, 1.0), (2, 3, 8))]
    out = fc.forecast([SceneRequest(hist, 3, 2, 1.0 if name == "dbc" else 0.0, 5)])[0]
    assert out.trajectories.shape == (3, 3, 8, 2) and np.isfinite(out.trajectories).all()
    assert ((out.feasibility >= 0) & (out.feasibility <= 1)).all()


def test_the_seed_alone_fixes_the_trained_weights(codec_bundle, tmp_path):
    from safetensors.torch import load_file

    def train(out: Path) -> dict:
        return load_file(run_baseline_training(BaselineJob(
            kind="diffusion-bc", out=out, codec_from=codec_bundle, progress=False, synthetic_recordings=2,
            train=BaselineTrainConfig(seed=3, epochs=1, batch_size=32, max_batches_per_epoch=2),
            diffusion=DiffusionBCConfig(d_model=16, hidden=32, n_heads=2))) / "weights.safetensors")

    first = train(tmp_path / "a")
    torch.rand(7)  # what else the process drew from torch's global generator must not matter
    second = train(tmp_path / "b")
    assert first.keys() == second.keys()
    assert all(torch.equal(first[k], second[k]) for k in first)


def test_the_new_recipe_options_reach_the_baseline_training(codec_bundle, tmp_path):
    from safetensors.torch import load_file

    def train(name: str, **options) -> tuple[dict, dict]:
        path = run_baseline_training(BaselineJob(
            kind="autoregressive", out=tmp_path / name, codec_from=codec_bundle, progress=False,
            synthetic_recordings=2, autoregressive=ARConfig(d_model=16, hidden=32, n_heads=2),
            train=BaselineTrainConfig(seed=0, epochs=1, batch_size=32, max_batches_per_epoch=3, **options)))
        return read_manifest(path), load_file(path / "weights.safetensors")

    plain, plain_weights = train("plain")
    copied, _ = train("copied", augment_copies=1)
    assert copied["metrics"]["train_windows"] == 2 * plain["metrics"]["train_windows"]  # a rotated copy of each
    request, _ = train("request", train_context="request", augment_copies=1, ema_decay=0.9)
    recorded = request["train_config"].items()
    assert {"train_context": "request", "augment_copies": 1, "ema_decay": 0.9}.items() <= recorded
    _, ema_weights = train("ema", ema_decay=0.9)
    assert any(not torch.equal(plain_weights[k], ema_weights[k]) for k in plain_weights)  # the average is saved


def test_the_cli_refuses_a_bad_recipe_option_before_training(codec_bundle, tmp_path, capsys):
    from model.cli.main import main

    base = ["train-baseline", "--kind", "autoregressive", "--codec-from", str(codec_bundle), "--quiet",
            "--out", str(tmp_path / "ar")]
    assert main(base + ["--ema-decay", "1.5"]) == 2
    assert "ema_decay" in capsys.readouterr().err
    assert main(base + ["--augment-copies", "-1"]) == 2
    assert "augment_copies" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:  # argparse's choices: a usage error
        main(base + ["--train-context", "everyone"])
    assert usage.value.code == 2 and "--train-context" in capsys.readouterr().err
    assert not (tmp_path / "ar").exists()


def test_diffusion_bc_guides_by_its_own_plan_and_gain(dbc, codec_bundle):

    from model.baselines.diffusion_bc import GUIDANCE_PLAN
    from model.bundle import load_model

    inf = dbc.inference
    assert {k: getattr(inf, k) for k in GUIDANCE_PLAN} == GUIDANCE_PLAN  # not the codec bundle's (ours)
    assert load_model(codec_bundle).inference.guide_gain != inf.guide_gain  # the source's plan is ours, not copied
    hist = _histories(3, seed=0, speed=1.9)
    # the gain multiplies the scale, exactly as guide_gain does for ours: gain 4 at 0.5 is gain 1 at 2
    a = dbc.with_inference(guide_gain=4.0).forecast([SceneRequest(hist, 4, 3, 0.5, 3)])[0]
    gain_one = dbc.with_inference(guide_gain=1.0)
    b = gain_one.forecast([SceneRequest(hist, 4, 3, 2.0, 3)])[0]
    c = gain_one.forecast([SceneRequest(hist, 4, 3, 0.5, 3)])[0]
    np.testing.assert_array_equal(a.trajectories, b.trajectories)
    assert not np.array_equal(a.trajectories, c.trajectories)


def test_format1_diffusion_bc_keeps_the_plan_it_guided_with():
    from model.upgrade import Format1Facts, upgrade_manifest

    old = {"format_version": 1, "kind": "diffusion-bc", "files": {}, "default_guidance_scale": 1.0,
           "configs": {"data": {}, "reach": {"guide_point": "pred_x0", "guide_gain": 90.0}}}
    inf = upgrade_manifest(old, Format1Facts(), None)["configs"]["inference"]
    assert (inf["guide_point"], inf["guide_last_steps"], inf["guide_gain"]) == ("provisional", 0, 1.0)


def test_a_model_that_cannot_guide_refuses_a_guidance_scale(ar):
    assert ar.reach is not None  # it has reachable sets (feasibility), but token sampling never guides
    with pytest.raises(ValueError, match="guidance_scale must be 0"):
        ar.forecast([SceneRequest(_histories(2, 0, 1.0), 2, 2, 0.5, 0)])
    out = ar.forecast([SceneRequest(_histories(2, 0, 1.0), 2, 2, 0.0, 0)])[0]
    assert out.feasibility.shape == (2, 2)


def test_a_baseline_bundle_refuses_the_sampling_last_step(ar_path, tmp_path):
    m = read_manifest(ar_path)
    inference = dict(m["configs"]["inference"], final_tokens="sample")  # our policy's setting only
    bad = rewrite_bundle(ar_path, dict(m, configs=dict(m["configs"], inference=inference)), tmp_path / "ar")
    with pytest.raises(CheckpointError, match="final_tokens 'sample' is for our policy only"):
        load_forecaster(bad)
