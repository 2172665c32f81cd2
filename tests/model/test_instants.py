"""Test instants (model.instants) on a small fixture in the ETH/UCY layout, and the service-path evaluation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from model.config import DataConfig
from model.data.reader import read_recording
from model.data.windows import make_windows
from model.evaluate import EvalSpec, evaluate_scene, instant_request, scene_instants
from model.instants import instants
from model.scene import scene_features

OBS, FUT = 8, 12


def _rows():
    """frame ped x y rows, every 10th video frame as in ETH/UCY (step = 10 frames)."""
    rows = []
    for s in range(22):  # ped 1: 22 steps walking along x
        rows.append((10 * s, 1, 0.4 * s, 0.0))
    for s in range(6, 22):  # ped 2: enters at step 6, walking beside ped 1
        rows.append((10 * s, 2, 0.4 * s, 1.0))
    for s in range(0, 6):  # ped 3: walks next to ped 1, then leaves the view after step 5
        rows.append((10 * s, 3, 0.4 * s + 0.5, -0.5))
    rows.append((70, 4, 5.0, 5.0))  # ped 4: one point at step 7 (cannot be sent: min_history is 2)
    return sorted(rows)


@pytest.fixture()
def data_dir(tmp_path):
    folder = tmp_path / "hotel" / "test"
    folder.mkdir(parents=True)
    (folder / "fixture.txt").write_text("".join(f"{f}\t{p}\t{x:.2f}\t{y:.2f}\n" for f, p, x, y in _rows()))
    return tmp_path


def _instant(insts, step):
    return next(i for i in insts if i.step == step)


def test_requests_hold_every_visible_agent_and_score_the_full_windows(data_dir):
    rec = read_recording(data_dir / "hotel" / "test" / "fixture.txt")
    insts = instants([rec], OBS, 2, FUT)
    at7 = _instant(insts, 7)
    # ped 1 (8 points, scored), ped 2 (2 points: a short track, sent but not scored); ped 3 left at step 5,
    # ped 4 has a single point
    assert sorted(len(h) for h in at7.histories) == [2, 8]
    assert at7.scored.tolist() == [[len(h) for h in at7.histories].index(8)]
    np.testing.assert_allclose(at7.futures[0], np.stack([0.4 * np.arange(8, 20), np.zeros(12)], 1))
    assert all(h.shape[0] <= OBS for i in insts for h in i.histories)
    # every full window of the recording is scored exactly once
    cfg = DataConfig(future_steps=FUT, min_future_steps=FUT)
    windows = make_windows([rec], cfg, with_context=False)
    assert sum(len(i.scored) for i in insts) == len(windows)
    scored = np.concatenate([np.stack([i.histories[k] for k in i.scored]) for i in insts])
    np.testing.assert_allclose(np.sort(scored.reshape(len(scored), -1), 0),
                               np.sort(windows.history.reshape(len(windows), -1), 0))


def test_context_comes_only_from_the_agents_of_the_request(data_dir, tiny_forecaster):
    fc = tiny_forecaster
    spec = EvalSpec(future_steps=FUT, num_samples=3, seed=4)
    insts = scene_instants(fc, str(data_dir), "hotel", spec)
    at7 = _instant(insts, 7)
    req = instant_request(fc, at7, spec)
    assert req.contexts is None and req.histories is at7.histories  # the Forecaster builds the context
    ours = scene_features(req.histories, None, "neighbors", fc.data_cfg, fc.geo.min_step)
    np.testing.assert_array_equal(fc.features(req).numpy(), ours.astype(np.float32))
    # The recording's context (windows path) still sees ped 3 in ped 1's past; the request cannot.
    cfg = dataclasses.replace(fc.data_cfg, future_steps=FUT, min_future_steps=FUT)
    w = make_windows([read_recording(data_dir / "hotel" / "test" / "fixture.txt")], cfg)
    first = np.nonzero(np.isclose(w.history[:, -1, 0], 0.4 * 7) & np.isclose(w.history[:, -1, 1], 0.0))[0][0]
    ped1 = at7.scored[0]
    assert w.context[first, :3].max() > 0  # ped 3 was near at steps 0..2
    assert ours[ped1, :3, 4:-1].max() == 0  # not in the request: no context from it


def test_seeds_differ_per_instant_and_the_evaluation_is_reproducible(data_dir, tiny_forecaster):
    fc = tiny_forecaster
    spec = EvalSpec(future_steps=FUT, num_samples=4, seed=1, batch_agents=5)
    insts = scene_instants(fc, str(data_dir), "hotel", spec)
    seeds = [i.seed(1) for i in insts]
    assert len(set(seeds)) == len(seeds) and seeds != [i.seed(2) for i in insts]
    a = evaluate_scene(fc, str(data_dir), "hotel", spec)
    b = evaluate_scene(fc, str(data_dir), "hotel", dataclasses.replace(spec, batch_agents=256))
    assert a["ade"] == b["ade"] and a["windows"] == sum(len(i.scored) for i in insts)  # batching changes nothing
    c = evaluate_scene(fc, str(data_dir), "hotel", dataclasses.replace(spec, seed=2))
    assert c["ade"] != a["ade"] and c["cv_ade"] == a["cv_ade"]
    sub = scene_instants(fc, str(data_dir), "hotel", dataclasses.replace(spec, max_instants=3))
    assert len(sub) == 3 and sub[0].step == insts[0].step and sub[-1].step == insts[-1].step
