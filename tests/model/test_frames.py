import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from model.frames import agent_frame, from_frame, headings, to_frame


@settings(max_examples=50, deadline=None)
@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(-np.pi, np.pi), st.integers(0, 2 ** 31))
def test_world_frame_round_trip(ox, oy, angle, seed):
    pts = np.random.default_rng(seed).normal(size=(3, 5, 2)) * 10
    origin = np.tile([ox, oy], (3, 1))
    ang = np.full(3, angle)
    np.testing.assert_allclose(from_frame(to_frame(pts, origin, ang), origin, ang), pts, atol=1e-9)


def test_agent_frame_puts_heading_on_x_axis():
    hist = np.array([[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]])
    origin, angle = agent_frame(hist, min_step=0.01)
    local = to_frame(hist, origin, angle)
    np.testing.assert_allclose(local[0, -1], [0, 0], atol=1e-12)
    np.testing.assert_allclose(local[0, 1], [-np.sqrt(2), 0], atol=1e-12)


def test_stationary_agent_keeps_last_moving_heading():
    # walks north, then stands still with jitter below the stationary step
    pts = np.array([[0, 0], [0, 0.5], [0, 1.0], [0.001, 1.0], [0.0, 1.001]], dtype=float)
    h = headings(pts[None], min_step=0.04)[0]
    np.testing.assert_allclose(h[2:], np.pi / 2)
    # a point that never moved has the world x-axis as heading, not a noisy angle
    still = np.zeros((1, 4, 2)) + 1e-4 * np.arange(8).reshape(1, 4, 2)
    np.testing.assert_allclose(headings(still, min_step=0.04), 0.0)
