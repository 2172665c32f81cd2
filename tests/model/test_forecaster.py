import numpy as np
import pytest

from model.data.synthetic import synthetic_recordings
from model.forecaster import EncodeItem, Forecaster, SceneRequest


def _scene(seed, agents=3, length=8):
    rng = np.random.default_rng(seed)
    start = rng.uniform(-3, 3, (agents, 1, 2))
    vel = rng.uniform(0.2, 0.5, (agents, 1, 2))
    return [h for h in start + vel * np.arange(length)[None, :, None]]


def test_same_seed_same_output_whatever_the_batch(tiny_forecaster):
    fc = tiny_forecaster
    a = SceneRequest(_scene(0), 6, 3, 0.0, 11)
    b = SceneRequest(_scene(1, agents=5), 4, 3, 0.0, 12)
    c = SceneRequest(_scene(2, agents=1), 3, 2, 0.0, 13)
    alone = fc.forecast([a])[0]
    together = fc.forecast([b, a, c])[1]
    np.testing.assert_array_equal(alone.tokens, together.tokens)
    np.testing.assert_array_equal(alone.trajectories, together.trajectories)
    other_seed = fc.forecast([SceneRequest(a.histories, 6, 3, 0.0, 99)])[0]
    assert not np.array_equal(other_seed.tokens, alone.tokens)


def test_trajectories_are_the_decode_of_their_tokens(tiny_forecaster):
    fc = tiny_forecaster
    req = SceneRequest(_scene(3), 5, 3, 0.0, 1)
    out = fc.forecast([req])[0]
    assert out.trajectories.shape == (3, 5, 12, 2) and out.tokens.shape == (3, 5, 3)
    for i, h in enumerate(req.histories):
        for s in range(5):
            np.testing.assert_array_equal(fc.decode([h], [out.tokens[i, s]])[0], out.trajectories[i, s])


def test_without_reachable_sets_there_is_no_feasibility_and_no_guidance(tiny_forecaster):
    fc = tiny_forecaster
    assert fc.reach is None and not fc.info.has_reach
    out = fc.forecast([SceneRequest(_scene(3), 2, 2, 0.0, 1)])[0]
    assert out.feasibility is None  # API.md: null, not a made-up 1.0
    assert fc.forecast([SceneRequest(_scene(3), 2, 2, 0.0, 1, draw=6)])[0].feasibility is None  # representatives
    assert fc.feasibility(_scene(3), out.trajectories[:, 0]) is None
    with pytest.raises(ValueError, match="guidance_scale must be 0"):
        fc.forecast([SceneRequest(_scene(3), 2, 2, 0.5, 1)])


@pytest.mark.parametrize("length", [2, 3, 5, 8, 12])
def test_short_and_long_histories_work(tiny_forecaster, length):
    out = tiny_forecaster.forecast([SceneRequest(_scene(4, agents=2, length=length), 3, 2, 0.0, 5)])[0]
    assert out.trajectories.shape == (2, 3, 8, 2) and np.isfinite(out.trajectories).all()
    # The first forecast point continues from the last history point at a walking pace.
    hist = _scene(4, agents=2, length=length)
    step = np.linalg.norm(out.trajectories[:, :, 0] - np.stack([h[-1] for h in hist])[:, None], axis=-1)
    assert step.max() < 2.0


def test_encode_and_decode_agree(tiny_forecaster):
    fc = tiny_forecaster
    track = synthetic_recordings(9, n_recordings=1, walkers=1, steps=30)[0].tracks[0].positions
    res = fc.encode([EncodeItem(track[:8], track[8:20])])[0]
    assert res.tokens.shape == (3,) and res.reconstruction.shape == (12, 2)
    np.testing.assert_allclose(fc.decode([track[:8]], [res.tokens])[0], res.reconstruction, atol=1e-9)
    assert res.ade == pytest.approx(np.linalg.norm(res.reconstruction - track[8:20], axis=-1).mean())


def test_bad_requests_raise_value_errors(tiny_forecaster):
    fc = tiny_forecaster
    with pytest.raises(ValueError):
        fc.forecast([SceneRequest(_scene(0), 2, 99, 0.0, 1)])
    with pytest.raises(ValueError):
        fc.forecast([SceneRequest([np.zeros((1, 2))], 2, 2, 0.0, 1)])
    with pytest.raises(ValueError):
        fc.decode([np.zeros((3, 2))], [np.array([fc.codec.cfg.codebook_size])])
    with pytest.raises(ValueError):
        fc.encode([EncodeItem(np.zeros((3, 2)), np.zeros((5, 2)))])


def test_bundle_sampler_default_is_read_and_checked(tiny_checkpoint, tmp_path):
    from model.bundle import set_inference
    from model.checkpoint import CheckpointError

    ddpm = Forecaster.load(tiny_checkpoint)
    assert ddpm.inference.ddim_steps is None
    copy = set_inference(tiny_checkpoint, {"sampler": "ddim", "steps": 3}, None, tmp_path / "ddim")
    ddim = Forecaster.load(copy)
    assert ddim.inference.ddim_steps == 3 and ddim.inference.sampler == "ddim"
    hist = [np.cumsum(np.full((8, 2), 0.4), 0)]
    req = SceneRequest(hist, 6, 2, 0.0, 5)
    as_ddim = ddpm.with_inference(sampler="ddim", steps=3)  # the override and the bundle's setting agree
    np.testing.assert_array_equal(ddim.forecast([req])[0].tokens, as_ddim.forecast([req])[0].tokens)
    with pytest.raises(CheckpointError, match="inference steps must be in"):
        set_inference(copy, {"steps": 99}, None)
