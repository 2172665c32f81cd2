"""Scene context of agents sent together: the all-pairs computation equals the per-agent definition."""

import numpy as np

from model.config import TRACK_FEATURES, DataConfig
from model.data.context import sector_context, tracks_context
from model.data.reader import Recording, Track
from model.data.windows import track_context
from model.frames import headings
from model.scene import aligned_others, neighbor_context, neighbor_tracks, scene_context


def _reference(histories, n_sectors=8, radius=4.0, min_step=0.04):
    return [sector_context(h, headings(h, min_step), aligned_others(histories, i), n_sectors, radius)
            for i, h in enumerate(histories)]


def _random_scenes(seed, count=40, most=8):
    """Scenes of 1..most random walkers of 2..9 points; every fourth has two agents at the same spot."""
    rng = np.random.default_rng(seed)
    for trial in range(count):
        n = int(rng.integers(1, most + 1))
        hists = [np.cumsum(rng.normal(0, 0.4, (int(rng.integers(2, 10)), 2)), 0) + rng.uniform(-3, 3, 2)
                 for _ in range(n)]
        if n > 1 and trial % 4 == 0:
            hists[1] = hists[0].copy()  # same spot: no bearing, and neither counts for the other
        yield hists


def test_neighbor_context_equals_the_per_agent_definition():
    for hists in _random_scenes(0):
        got = neighbor_context(hists, 8, 4.0, 0.04)
        for g, r, h in zip(got, _reference(hists), hists):
            assert g.shape == (len(h), 8)
            np.testing.assert_array_equal(g, r)


def test_a_neighbour_ahead_lights_the_forward_sector_only_while_present():
    walker = np.stack([np.arange(6) * 0.4, np.zeros(6)], -1)  # heading +x
    ahead = walker[-3:] + [1.0, 0.0]  # appears for the last 3 steps, 1 m ahead
    ctx = neighbor_context([walker, ahead], 8, 4.0, 0.04)[0]
    assert (ctx[:3] == 0).all()
    forward = ctx[3:, 4]  # bearing 0 falls in sector floor((0 + pi) / (2 pi) * 8) = 4
    np.testing.assert_allclose(forward, 1.0 - 1.0 / 4.0)
    assert (np.delete(ctx[3:], 4, axis=1) == 0).all()


def _tracks_reference(histories, i, k, radius=4.0, min_step=0.04):
    """tracks_context of agent i against the others aligned at its steps (and one step before its first)."""
    h = histories[i]
    before = np.full((len(histories) - 1, 2), np.nan)
    for m, other in enumerate(o for j, o in enumerate(histories) if j != i):
        if len(other) > len(h):
            before[m] = other[len(other) - len(h) - 1]
    return tracks_context(h, headings(h, min_step), aligned_others(histories, i), before, k, radius)


def test_neighbor_tracks_equal_the_per_agent_definition():
    for hists in _random_scenes(1, most=7):
        got = neighbor_tracks(hists, 3, 4.0, 0.04)
        for i, (g, h) in enumerate(zip(got, hists)):
            assert g.shape == (len(h), 3 * TRACK_FEATURES)
            np.testing.assert_allclose(g, _tracks_reference(hists, i, 3), atol=1e-12)


def test_tracks_slots_hold_the_nearest_neighbours_in_the_agent_frame():
    walker = np.stack([np.zeros(5), np.arange(5) * 0.4], -1)  # heading +y: the agent frame's x is world +y
    beside = walker + [-1.0, 0.0]  # 1 m to its left, walking with it
    ahead = walker[-2:] + [0.0, 2.0] + [[0.0, 0.0], [0.0, 0.1]]  # appears 2 m ahead, then walks 0.1 m/step faster
    far = walker + [0.0, -4.5]  # beyond the 4 m radius: never seen
    ctx = neighbor_tracks([walker, beside, ahead, far], 3, 4.0, 0.04)[0].reshape(5, 3, TRACK_FEATURES)
    np.testing.assert_allclose(ctx[0, 0], [-1.0, 0.0, 0.0, 0.0, 1.0], atol=1e-12)  # no heading yet: world axes
    np.testing.assert_allclose(ctx[1:3, 0], [[0.0, 1.0, 0.0, 0.0, 1.0]] * 2, atol=1e-12)  # left is +y
    assert (ctx[:3, 1:] == 0).all()  # only one neighbour in range before the second appears
    np.testing.assert_allclose(ctx[3, 0], [0.0, 1.0, 0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(ctx[3, 1], [2.0, 0.0, 0.0, 0.0, 1.0], atol=1e-12)  # first seen: no velocity yet
    np.testing.assert_allclose(ctx[4, 0], [0.0, 1.0, 0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(ctx[4, 1], [2.1, 0.0, 0.1, 0.0, 1.0], atol=1e-12)
    assert (ctx[:, 2] == 0).all()


def test_a_recording_s_tracks_context_equals_the_scene_s_at_an_instant():
    dc = DataConfig(context_kind="tracks", context_neighbors=2)
    rng = np.random.default_rng(2)
    tracks = tuple(Track(float(j), start, np.cumsum(rng.normal(0, 0.3, (20 - start, 2)), 0) + rng.uniform(-2, 2, 2))
                   for j, start in enumerate((0, 3, 6, 9)))
    rec = Recording("r", tracks, 10.0)
    contexts = track_context(rec, dc)
    step = 14  # every track is present from its start to past this step
    hists = [t.positions[:step - t.start_step + 1] for t in tracks]
    for ctx, scene in zip(contexts, scene_context(hists, dc, dc.stationary_speed * dc.dt)):
        np.testing.assert_allclose(scene, ctx[:len(scene)], atol=1e-12)
