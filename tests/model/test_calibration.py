"""Heading calibration (model.calibration) on walkers whose true and drawn futures come from known laws."""

from __future__ import annotations

import numpy as np
import pytest

from model.calibration import PIT_BINS, heading_calibration
from model.frames import rotation

N, M, T = 400, 200, 12


def _walkers(rng, speed=0.5, standing=0):
    """Histories (N, 8, 2) walking straight at ``speed`` m per step in random directions, from random points;
    the last ``standing`` of them stand still. Also their headings (N,)."""
    heading = rng.uniform(-np.pi, np.pi, N)
    step = speed * np.stack([np.cos(heading), np.sin(heading)], -1)
    step[N - standing:] = 0.0
    start = rng.uniform(-20, 20, (N, 2))
    history = start[:, None] + np.arange(8)[None, :, None] * step[:, None]
    return history, heading


def _futures(rng, history, heading, shape, ahead=0.0, cross_sd=0.3):
    """Futures ``shape + (T, 2)`` in the world: along the heading at 0.5 m/step (+ ``ahead`` m), with
    along noise sd 0.2 m per step and sideways noise of sd ``cross_sd`` growing with the step."""
    steps = np.arange(1, T + 1)
    along = 0.5 * steps + ahead + rng.normal(0, 0.2, shape + (T,)) * np.sqrt(steps)
    cross = rng.normal(0, cross_sd, shape + (T,)) * np.sqrt(steps)
    local = np.stack([along, cross], -1)  # (..., T, 2) in the agent frame
    rot = rotation(heading).reshape((N,) + (1,) * (len(shape) - 1) + (2, 2))
    return np.einsum("...ij,...tj->...ti", rot, local) + history[:, -1].reshape((N,) + (1,) * len(shape[1:]) + (1, 2))


def _calibration(draws, truth, history):
    return heading_calibration(draws, truth, history, min_step=0.04, min_speed_step=0.2)


def test_draws_from_the_truth_s_own_law_read_as_calibrated():
    rng = np.random.default_rng(0)
    history, heading = _walkers(rng)
    truth = _futures(rng, history, heading, (N,))
    draws = _futures(rng, history, heading, (N, M))
    cal = _calibration(draws, truth, history)
    assert cal["walkers"] == N
    for t in (3, 11):
        assert cal["along_pit"][t] == pytest.approx(0.5, abs=0.04)
        assert cal["cross_rank"][t] == pytest.approx(0.5, abs=0.04)
        assert cal["cross_width"][t] == pytest.approx(1.0, abs=0.1)
        assert abs(cal["along_bias"][t]) < 0.1
    hist = np.asarray(cal["along_pit_hist"])
    assert hist.shape == (T, PIT_BINS) and (hist.sum(1) == N).all()
    assert hist[11].min() > N / PIT_BINS / 2  # about uniform


def test_draws_too_wide_sideways_and_running_ahead_are_read_as_such():
    rng = np.random.default_rng(1)
    history, heading = _walkers(rng)
    truth = _futures(rng, history, heading, (N,))
    draws = _futures(rng, history, heading, (N, M), ahead=0.5, cross_sd=0.6)
    cal = _calibration(draws, truth, history)
    assert cal["cross_width"][11] == pytest.approx(2.0, rel=0.15)
    assert cal["cross_rank"][11] < 0.4  # the truth sits nearer the heading line than most draws
    assert cal["along_bias"][11] == pytest.approx(0.5, abs=0.1)
    assert cal["along_pit"][11] < 0.45  # most draws are ahead of the truth


def test_standing_walkers_do_not_count_and_the_world_s_orientation_does_not_matter():
    rng = np.random.default_rng(2)
    history, heading = _walkers(rng, standing=100)
    truth = _futures(rng, history, heading, (N,))
    draws = _futures(rng, history, heading, (N, M), cross_sd=0.5)
    cal = _calibration(draws, truth, history)
    assert cal["walkers"] == N - 100
    turn = rotation(np.array(0.9))
    turned = _calibration(draws @ turn.T, truth @ turn.T, history @ turn.T)
    for key in ("along_pit", "cross_rank"):
        np.testing.assert_allclose(turned[key], cal[key], atol=0.002)  # ties at float rounding may flip
    np.testing.assert_allclose(turned["cross_width"], cal["cross_width"], rtol=1e-6)
