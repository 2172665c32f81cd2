import numpy as np
import pytest

from service.resample import ResampleError, grid, resample_track


def test_uniform_timestamps_give_back_the_points():
    pts = np.stack([np.arange(5.0), np.zeros(5)], 1)
    out, ctx = resample_track(pts, np.arange(5) * 0.4, dt=0.4, keep=8)
    np.testing.assert_allclose(out, pts, atol=1e-12)
    assert ctx is None


def test_grid_ends_at_the_last_timestamp_and_interpolates():
    pts = np.array([[0.0, 0.0], [1.0, 2.0]])
    out, _ = resample_track(pts, np.array([10.0, 11.0]), dt=0.25, keep=10)
    np.testing.assert_allclose(out[:, 0], [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(out[:, 1], 2 * out[:, 0])


def test_keep_caps_the_grid_of_a_huge_span():
    instants = grid(np.array([0.0, 1e9]), dt=0.4, keep=8)
    assert instants.shape == (8,)
    assert instants[-1] == 1e9


def test_context_is_resampled_alongside():
    pts = np.array([[0.0, 0.0], [2.0, 0.0]])
    ctx = np.array([[0.0, 1.0], [2.0, 3.0]])
    out, c = resample_track(pts, np.array([0.0, 0.8]), dt=0.4, keep=8, context=ctx)
    np.testing.assert_allclose(c, [[0, 1], [1, 2], [2, 3]])
    assert out.shape == (3, 2)


@pytest.mark.parametrize("times", [[0.0, 0.0, 1.0], [0.0, 2.0, 1.0], [0.0, 1.0]])
def test_bad_timestamps_are_refused(times):
    with pytest.raises(ResampleError):
        resample_track(np.zeros((3, 2)), np.array(times), dt=0.4, keep=8)
