"""The /v1/forecast response body, serialised straight from the model's numpy arrays.

``ndarray.tolist()`` makes a Python float per number and ``json.dumps`` then walks them one by one, which
dominates the response time of a large forecast. orjson reads the arrays' buffers
directly (``OPT_SERIALIZE_NUMPY``) and writes the same shortest round-trip decimals as ``repr``.
The schema stays ForecastResponse's (API.md); the tests check every body against it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import orjson

from model.forecaster import SceneForecast


def forecast_body(*, model_version: str, dt: float, seed: int, ids: Sequence[str | None], result: SceneForecast,
                  return_tokens: bool, has_feasibility: bool, queue_ms: float, compute_ms: float) -> bytes:
    """JSON bytes of a ForecastResponse; ``ids`` per agent, ``result`` arrays (A, S, ...)."""
    traj = np.ascontiguousarray(result.trajectories, dtype=np.float64)
    feas = np.ascontiguousarray(result.feasibility, dtype=np.float64) if has_feasibility else None
    tokens = np.ascontiguousarray(result.tokens, dtype=np.int64)
    weights = np.ascontiguousarray(result.weights, dtype=np.float64)
    forecasts = []
    for a, agent_id in enumerate(ids):
        # Without reachable sets there is no feasibility to report: null, never a made-up 1.0.
        item = {"id": agent_id, "trajectories": traj[a], "feasibility": feas[a] if has_feasibility else None,
                "weights": weights[a]}
        if return_tokens:
            item["tokens"] = tokens[a]
        forecasts.append(item)
    body = {"model_version": model_version, "dt": dt, "seed": seed, "forecasts": forecasts,
            "timing_ms": {"queue": queue_ms, "compute": compute_ms}}
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)
