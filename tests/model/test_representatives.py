"""Representatives (API.md `draw`): K of M drawn samples, weighted by the share of the M each stands for."""

import numpy as np
import pytest

from model.forecaster import SceneRequest
from model.representatives import ALL_METHODS, FEASIBLE, METHODS, distances, representatives


def _two_modes(n_left, n_right, seed=0):
    """Straight walks turning left or right, with a little noise: (n_left + n_right, 12, 2)."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, 13)[:, None]
    left, right = np.array([1.0, 0.5]), np.array([1.0, -0.5])
    trajs = [t * d + rng.normal(0, 0.02, (12, 2)) for d in [left] * n_left + [right] * n_right]
    return np.stack(trajs)


@pytest.mark.parametrize("method", ALL_METHODS)
def test_weights_are_cluster_shares_in_decreasing_order(method):
    traj = _two_modes(30, 10)
    idx, w = representatives(traj, 2, method)
    assert w.tolist() == [0.75, 0.25]
    assert traj[idx[0], -1, 1] > 0 > traj[idx[1], -1, 1]  # one representative per mode, the larger first


@pytest.mark.parametrize("method", METHODS)
def test_representatives_are_drawn_samples_that_cover_the_modes(method):
    traj = _two_modes(95, 5, seed=1)
    idx, w = representatives(traj, 5, method)
    assert len(set(idx.tolist())) == 5 and np.isclose(w.sum(), 1.0) and (np.diff(w) <= 0).all()
    # the rare mode (5 % of the draws) still gets a representative
    assert (traj[idx, -1, 1] < 0).any()
    again = representatives(traj.copy(), 5, method)  # a function of the samples alone
    assert again[0].tolist() == idx.tolist() and again[1].tolist() == w.tolist()


@pytest.mark.parametrize("method", ALL_METHODS)
def test_draw_equal_to_k_keeps_every_sample_in_order(method):
    traj = _two_modes(3, 2)
    idx, w = representatives(traj, 5, method)
    assert idx.tolist() == [0, 1, 2, 3, 4] and np.allclose(w, 0.2)


@pytest.mark.parametrize("method", METHODS)
def test_duplicates_and_bad_k(method):
    traj = np.repeat(_two_modes(1, 1), 4, axis=0)  # 2 distinct trajectories, 8 samples
    idx, w = representatives(traj, 3, method)
    assert np.isclose(w.sum(), 1.0) and (np.diff(w) <= 0).all() and w[-1] == 0.0
    with pytest.raises(ValueError):
        representatives(traj, 9, method)
    with pytest.raises(ValueError, match="unknown selection"):
        representatives(traj, 3, "k-nearest")


def _expected_min_ade(traj, idx):
    """The mean over the samples (as if each were the truth) of the best of the chosen ones' ADE."""
    return distances(traj, "greedy-ade")[:, idx].min(1).mean()


def test_greedy_ade_beats_the_first_k_and_the_farthest_points_on_its_objective():
    rng = np.random.default_rng(3)
    # one wide cloud of walks with a few stray samples far out (what the policy draws on a fast walker)
    t = np.arange(1, 13)[:, None]
    heading = rng.normal(0, 0.3, 200)
    traj = t[None] * np.stack([np.cos(heading), np.sin(heading)], 1)[:, None] * rng.uniform(0.3, 0.6, (200, 1, 1))
    traj[:6] *= 3.0
    greedy = _expected_min_ade(traj, representatives(traj, 20, "greedy-ade")[0])
    assert greedy < 0.9 * _expected_min_ade(traj, np.arange(20))
    assert greedy < _expected_min_ade(traj, representatives(traj, 20, "k-medoids")[0])


def _expected_min_ade_fde(traj, idx):
    """The mean over the samples (as if each were the truth) of the chosen ones' best ADE and best FDE."""
    d = np.linalg.norm(traj[:, None] - traj[None, idx], axis=-1)  # (M, K, T)
    return d.mean(-1).min(1).mean(), d[..., -1].min(1).mean()


def test_greedy_ade_fde_lowers_the_sum_of_both_objectives_below_greedy_ade():
    rng = np.random.default_rng(4)
    # walks that fan out in heading and speed and bend at random: paths alike early, endpoints spread wide
    heading = rng.normal(0, 0.4, (200, 1)) + rng.normal(0, 0.03, (200, 1)) * np.arange(1, 13)[None]
    speed = rng.uniform(0.2, 0.6, (200, 1, 1))
    traj = np.cumsum(speed * np.stack([np.cos(heading), np.sin(heading)], -1), axis=1)  # (200, 12, 2)
    ade_only = _expected_min_ade_fde(traj, representatives(traj, 20, "greedy-ade")[0])
    both = _expected_min_ade_fde(traj, representatives(traj, 20, "greedy-ade-fde")[0])
    first = _expected_min_ade_fde(traj, np.arange(20))
    assert sum(both) < sum(ade_only) and both[1] < ade_only[1]
    assert both[0] < first[0] and both[1] < first[1]


def test_swap_ade_fde_never_raises_the_objective_of_greedy_ade_fde_and_lowers_it_on_fans():
    lowered = 0
    for seed in range(6):
        rng = np.random.default_rng(10 + seed)
        # fans of walks in heading and speed that bend at random: the greedy build's early picks sit badly
        heading = rng.normal(0, 0.5, (120, 1)) + rng.normal(0, 0.05, (120, 1)) * np.arange(1, 13)[None]
        speed = rng.uniform(0.2, 0.6, (120, 1, 1))
        traj = np.cumsum(speed * np.stack([np.cos(heading), np.sin(heading)], -1), axis=1)  # (120, 12, 2)
        greedy = sum(_expected_min_ade_fde(traj, representatives(traj, 10, "greedy-ade-fde")[0]))
        idx, w = representatives(traj, 10, "swap-ade-fde")
        swapped = sum(_expected_min_ade_fde(traj, idx))
        assert len(set(idx.tolist())) == 10 and np.isclose(w.sum(), 1.0)
        assert swapped <= greedy + 1e-9
        lowered += swapped < greedy - 1e-6
    assert lowered >= 3  # the swaps do work on most of these pools


@pytest.mark.parametrize("method", METHODS)
def test_feasible_variant_returns_only_feasible_samples_and_weighs_all(method):
    traj = _two_modes(30, 10)
    feas = np.ones(40)
    feas[30:] = 0.1  # the whole second mode is infeasible
    idx, w = representatives(traj, 3, method + "-feasible", feas)
    assert (feas[idx] >= FEASIBLE).all() and np.isclose(w.sum(), 1.0) and (np.diff(w) <= 0).all()
    assert (traj[idx, -1, 1] > 0).all()
    assert w.max() >= 10 / 40  # the infeasible mode's samples still count, toward their nearest representative
    # fewer feasible samples than K, or no feasibility at all: chosen among every sample, like the base method
    few = np.zeros(40)
    few[:2] = 1.0
    for f in (few, None):
        got = representatives(traj, 3, method + "-feasible", f)
        base = representatives(traj, 3, method)
        assert got[0].tolist() == base[0].tolist() and got[1].tolist() == base[1].tolist()


def _scene(agents=3):
    rng = np.random.default_rng(5)
    start, vel = rng.uniform(-3, 3, (agents, 1, 2)), rng.uniform(0.2, 0.5, (agents, 1, 2))
    return list(start + vel * np.arange(8)[None, :, None])


def test_forecaster_draw_returns_weighted_decoded_samples(tiny_forecaster):
    fc = tiny_forecaster
    req = SceneRequest(_scene(), 4, 3, 0.0, 21, draw=40)
    out = fc.forecast([req])[0]
    assert out.trajectories.shape == (3, 4, 12, 2) and out.weights.shape == (3, 4)
    np.testing.assert_allclose(out.weights.sum(1), 1.0)
    assert (np.diff(out.weights, axis=1) <= 0).all()
    for i, h in enumerate(req.histories):  # every representative is a drawn sample: decode of its tokens
        for s in range(4):
            np.testing.assert_array_equal(fc.decode([h], [out.tokens[i, s]])[0], out.trajectories[i, s])
    again = fc.forecast([SceneRequest(req.histories, 4, 3, 0.0, 21, draw=40)])[0]
    np.testing.assert_array_equal(again.tokens, out.tokens)
    np.testing.assert_array_equal(again.weights, out.weights)
    # the representatives are chosen among the M samples that draw=M alone returns
    drawn = fc.forecast([SceneRequest(req.histories, 40, 3, 0.0, 21)])[0]
    for i in range(3):
        pool = {tuple(t) for t in drawn.tokens[i].tolist()}
        assert {tuple(t) for t in out.tokens[i].tolist()} <= pool
    assert np.allclose(drawn.weights, 1 / 40)


def test_forecaster_refuses_a_draw_below_num_samples(tiny_forecaster):
    with pytest.raises(ValueError, match="draw"):
        tiny_forecaster.forecast([SceneRequest(_scene(), 4, 3, 0.0, 1, draw=3)])


def test_the_bundle_default_draw_applies_to_requests_without_one(tiny_checkpoint):

    from model.forecaster import Forecaster

    fc = Forecaster.load(tiny_checkpoint, default_draw=30)
    assert fc.info.default_draw == 30 and fc.info.selection == "k-medoids"
    implicit = fc.forecast([SceneRequest(_scene(), 4, 3, 0.0, 21)])[0]
    explicit = fc.forecast([SceneRequest(_scene(), 4, 3, 0.0, 21, draw=30)])[0]
    np.testing.assert_array_equal(implicit.tokens, explicit.tokens)
    assert not np.allclose(implicit.weights, 0.25)


def test_the_bundle_selection_chooses_the_representatives(tiny_reach_checkpoint):
    import dataclasses

    from model.forecaster import Forecaster

    fc = Forecaster.load(tiny_reach_checkpoint)
    req = SceneRequest(_scene(), 4, 3, 1.0, 21, draw=40)
    drawn = fc.forecast([SceneRequest(req.histories, 40, 3, 1.0, 21)])[0]
    fc = fc.with_inference(selection="greedy-ade-feasible")
    assert fc.info.selection == "greedy-ade-feasible"
    out = fc.forecast([req])[0]
    for i in range(3):
        idx, w = representatives(drawn.trajectories[i], 4, "greedy-ade-feasible", drawn.feasibility[i])
        np.testing.assert_array_equal(out.tokens[i], drawn.tokens[i, idx])
        np.testing.assert_allclose(out.weights[i], w)
    with pytest.raises(ValueError, match="selection"):
        dataclasses.replace(fc.inference, selection="k-nearest")
