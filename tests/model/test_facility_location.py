"""The compiled facility-location choice against plain numpy written from its definition (small random sets)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from model.facility_location import SWAP_TOLERANCE, ade_fde_distances, choose_all


def _objective(dists: np.ndarray, chosen, counted: np.ndarray) -> float:
    """Sum over distances and counted samples of the distance to the nearest chosen one: dists (D, M, M)."""
    return float(sum(d[:, list(chosen)].min(1)[counted].sum() for d in dists))


def _greedy(dists: np.ndarray, k: int, allowed: np.ndarray) -> list[int]:
    """The greedy build, re-scoring every candidate from scratch at every step."""
    chosen: list[int] = []
    for _ in range(k):
        scores = {c: _objective(dists, chosen + [c], allowed) if chosen else
                  float(dists[:, allowed, c].sum()) for c in np.nonzero(allowed)[0] if c not in chosen}
        chosen.append(min(scores, key=lambda c: (scores[c], c)))
    return chosen


def _trajectories(rng: np.random.Generator, agents: int, m: int, t: int) -> np.ndarray:
    """(agents, m, t, 2) fans of walks, with one duplicate per agent."""
    traj = np.cumsum(rng.normal(0, 1, (agents, 1, 1, 2)) * 0.4 + rng.normal(0, 0.15, (agents, m, t, 2)), 2)
    traj[:, 1] = traj[:, 0]
    return traj


def test_the_distances_are_the_mean_and_the_final_displacement_between_every_two_trajectories():
    traj = _trajectories(np.random.default_rng(0), 3, 9, 5)
    gap = np.linalg.norm(traj[:, :, None] - traj[:, None, :], axis=-1)  # (A, M, M, T)
    got = ade_fde_distances(traj)
    np.testing.assert_allclose(got[:, 0], gap.mean(-1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got[:, 1], gap[..., -1], rtol=1e-12, atol=1e-15)
    assert (got[:, :, 0, 1] == 0).all()  # the duplicate is at exactly 0


@pytest.mark.parametrize("seed", range(6))
def test_the_greedy_build_adds_the_sample_that_lowers_the_objective_most(seed):
    rng = np.random.default_rng(seed)
    traj = _trajectories(rng, 2, 12, 6)
    dists = ade_fde_distances(traj)
    allowed = rng.uniform(size=(2, 12)) < 0.8
    allowed[:, :5] = True  # at least k allowed
    got = choose_all(dists, 5, allowed, swap=False)
    for a in range(2):
        ref = _greedy(dists[a], 5, allowed[a])
        # equal objectives at every prefix: ties between candidates may fall either way
        for j in range(1, 6):
            assert _objective(dists[a], got[a, :j], allowed[a]) == pytest.approx(
                _objective(dists[a], ref[:j], allowed[a]), rel=1e-5)  # near-ties (TIE_TOLERANCE)
        assert allowed[a, got[a]].all() and len(set(got[a])) == 5


@pytest.mark.parametrize("seed", range(6))
def test_after_the_swaps_no_single_swap_lowers_the_objective_and_it_never_rose(seed):
    rng = np.random.default_rng(seed)
    traj = _trajectories(rng, 3, 14, 6)
    dists = ade_fde_distances(traj)
    allowed = np.ones((3, 14), bool)
    allowed[0, 10:] = False
    built = choose_all(dists, 4, allowed, swap=False)
    swapped = choose_all(dists, 4, allowed, swap=True)
    for a in range(3):
        after = _objective(dists[a], swapped[a], allowed[a])
        assert after <= _objective(dists[a], built[a], allowed[a]) + 1e-12
        assert allowed[a, swapped[a]].all() and len(set(swapped[a])) == 4
        # a local optimum, or the passes ran out: at least as good as the best of every single swap of the build
        best_single = min(_objective(dists[a], [c if j == s else x for j, x in enumerate(built[a])], allowed[a])
                          for s, c in itertools.product(range(4), np.nonzero(allowed[a])[0]) if c not in built[a])
        assert after <= best_single * (1 + SWAP_TOLERANCE) + 1e-12


def test_one_chosen_sample_is_the_allowed_medoid():
    rng = np.random.default_rng(3)
    dists = ade_fde_distances(_trajectories(rng, 1, 10, 4))
    allowed = np.ones((1, 10), bool)
    allowed[0, 0] = False
    (got,), = choose_all(dists, 1, allowed, swap=True)
    ok = np.nonzero(allowed[0])[0]
    totals = dists[0][:, ok][:, :, ok].sum((0, 1))  # each allowed candidate's summed distance to the allowed
    assert got == ok[np.argmin(totals)]


def test_draws_that_differ_in_their_last_bits_choose_the_same_samples():
    rng = np.random.default_rng(0)  # a seed whose exact ties (the duplicate) fall apart without the tie rule
    traj = _trajectories(rng, 4, 60, 12)
    shaken = traj + rng.normal(0, 1e-7, traj.shape)  # what a matmul on another number of threads changes
    allowed = np.ones((4, 60), bool)
    for swap in (False, True):
        np.testing.assert_array_equal(choose_all(ade_fde_distances(traj), 8, allowed, swap),
                                      choose_all(ade_fde_distances(shaken), 8, allowed, swap))
