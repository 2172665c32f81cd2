"""The checkpoint shipped in the package loads, verifies and forecasts (the service's default)."""

import numpy as np

from model.forecaster import DEFAULT_CHECKPOINT, Forecaster, SceneRequest


def test_shipped_checkpoint_loads_and_forecasts():
    size = sum(p.stat().st_size for p in DEFAULT_CHECKPOINT.iterdir())
    assert size <= 20 * 2 ** 20  # the package budget: codec, policy, set generator and reachable sets together
    fc = Forecaster.load()
    info = fc.info
    assert info.codebook_size == 256 and info.diffusion_steps == 10 and info.chunk_steps == 4
    # The set generator draws the default (unguided) requests; a guided request gets the guided policy.
    assert len(info.reachable_sets) >= 1 and info.default_engine == "set" and info.default_guidance_scale == 0
    hist = [np.array([[0.0, 0.0], [0.4, 0.05], [0.8, 0.1], [1.2, 0.1], [1.6, 0.15], [2.0, 0.2]])]
    for scale in (info.default_guidance_scale, 1.0):
        out = fc.forecast([SceneRequest(hist, 20, 3, scale, 0)])[0]
        assert out.trajectories.shape == (1, 20, 12, 2) and np.isfinite(out.trajectories).all()
        # A walker at 1 m/s: the median forecast keeps a walking pace (between 0.3 and 3 m/s).
        speed = np.linalg.norm(np.diff(out.trajectories[0], axis=1), axis=-1).mean() / info.dt
        assert 0.3 < speed < 3.0
