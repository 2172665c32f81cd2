"""Scene context of agents sent together: the all-pairs computation equals the per-agent definition."""

import numpy as np

from model.data.context import sector_context
from model.frames import headings
from model.scene import aligned_others, neighbor_context


def _reference(histories, n_sectors=8, radius=4.0, min_step=0.04):
    return [sector_context(h, headings(h, min_step), aligned_others(histories, i), n_sectors, radius)
            for i, h in enumerate(histories)]


def test_neighbor_context_equals_the_per_agent_definition():
    rng = np.random.default_rng(0)
    for trial in range(40):
        n = int(rng.integers(1, 9))
        hists = [np.cumsum(rng.normal(0, 0.4, (int(rng.integers(2, 10)), 2)), 0) + rng.uniform(-3, 3, 2)
                 for _ in range(n)]
        if n > 1 and trial % 4 == 0:
            hists[1] = hists[0].copy()  # two agents at the same spot: no bearing, no contribution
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
