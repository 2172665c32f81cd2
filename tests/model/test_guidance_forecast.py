"""Reachability guidance through the whole Forecaster: tiny real model, small real reachable sets."""

import numpy as np
import pytest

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
    assert [s["v_max"] for s in info["reachable_sets"]] == [1.0, 2.0]
    assert info["default_guidance_scale"] == 1.0


def test_guidance_raises_feasibility_from_an_infeasible_start(fc):
    # A fast, abrupt start: the agent walked at 1.9 m/s, so the unguided samples (whose chunks scale
    # with the entry speed) often leave the reachable sets; guidance must pull them back in.
    hist = _histories(6, seed=0, speed=1.9)
    unguided = fc.forecast([SceneRequest(hist, 16, 3, 0.0, 7)])[0]
    guided = fc.forecast([SceneRequest(hist, 16, 3, 50.0, 7)])[0]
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
