"""Small synthetic scenes for forecaster tests, and the check that a request's answer does not depend on its batch."""

import numpy as np

from model.forecaster import Forecaster, SceneForecast, SceneRequest


def straight_walkers(seed: int, agents: int) -> list[np.ndarray]:
    """``agents`` 8-point histories (8, 2): random starts in a 6 m square, straight at 0.2-0.5 m per step."""
    rng = np.random.default_rng(seed)
    start, vel = rng.uniform(-3, 3, (agents, 1, 2)), rng.uniform(0.2, 0.5, (agents, 1, 2))
    return list(start + vel * np.arange(8)[None, :, None])


def forecast_alone_and_batched(fc: Forecaster, req: SceneRequest, other: SceneRequest) -> SceneForecast:
    """``req`` forecast alone; asserts that forecasting it behind ``other`` gives the same tokens and trajectories."""
    alone = fc.forecast([req])[0]
    together = fc.forecast([other, req])[1]
    np.testing.assert_array_equal(alone.tokens, together.tokens)
    np.testing.assert_array_equal(alone.trajectories, together.trajectories)
    return alone


class RecordingNetwork:
    """The real sampling network, keeping every (A_k, k) the reverse loop hands it, in call order."""

    def __init__(self, net):
        self.net, self.inputs = net, []

    def __getattr__(self, name):
        return getattr(self.net, name)

    def denoise(self, cond, a, k):
        self.inputs.append((a.clone(), int(k[0])))
        return self.net.denoise(cond, a, k)

    def code_logits(self, cond, a, k):
        self.inputs.append((a.clone(), int(k[0])))
        return self.net.code_logits(cond, a, k)
