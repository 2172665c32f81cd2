"""A fixed set of about 50 requests and the hashes of the tokens the shipped bundle answers them with.

The refactors of the forecasting pipeline must not change what the shipped bundle returns: the test
(``test_stored_answers.py``) replays these requests and compares each answer's token hash with the one stored
in ``data/shipped_answers.json``. Regenerate that file only for a change that is meant to alter the answers:

    python -m tests.model.stored_answers --write
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np

from model.forecaster import SceneForecast, SceneRequest

ANSWERS = Path(__file__).resolve().parent / "data" / "shipped_answers.json"


def _walker(rng: np.random.Generator, length: int, speed: float) -> np.ndarray:
    """A history (length, 2) at 0.4 s steps: a heading that drifts, a speed that wobbles, tracker jitter."""
    heading = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, 0.15, length))
    step = speed * 0.4 * rng.uniform(0.8, 1.2, length)
    steps = np.stack([np.cos(heading), np.sin(heading)], -1) * step[:, None]
    return rng.uniform(-5, 5, 2) + np.cumsum(steps, 0) + rng.normal(0, 0.02, (length, 2))


def stored_requests() -> list[SceneRequest]:
    """50 requests: 1-8 agents, histories of 2-10 points, standing to running, 1-6 tokens, draw, guidance."""
    rng = np.random.default_rng(20261222)
    out = []
    for i in range(50):
        agents = int(rng.choice([1, 1, 2, 3, 5, 8]))
        speeds = rng.choice([0.0, 0.05, 0.3, 0.8, 1.3, 2.0], agents)
        histories = [_walker(rng, int(rng.integers(2, 11)), float(s)) for s in speeds]
        samples = int(rng.choice([1, 5, 20]))
        draw = int(rng.choice([0, 0, 2 * samples, 60])) if samples > 1 else 0
        out.append(SceneRequest(histories, samples, int(rng.integers(1, 7)), [0.0, 0.0, 1.0, 2.5][i % 4], i * 7919,
                                draw=max(draw, samples) if draw else 0))
    return out


def token_hash(answer: SceneForecast) -> str:
    """sha256 of an answer's tokens (A, S, tau) as little-endian int64, shape included."""
    tokens = np.ascontiguousarray(answer.tokens, dtype="<i8")
    return hashlib.sha256(repr(tokens.shape).encode() + tokens.tobytes()).hexdigest()


def answer_hashes(forecaster) -> list[str]:
    """The token hash of each stored request, answered one request per call."""
    return [token_hash(forecaster.forecast([req])[0]) for req in stored_requests()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="write data/shipped_answers.json")
    args = parser.parse_args()
    from model.forecaster import Forecaster

    hashes = answer_hashes(Forecaster.load())
    if args.write:
        ANSWERS.write_text(json.dumps({"hashes": hashes}, indent=1) + "\n")
    print("\n".join(hashes))


if __name__ == "__main__":
    main()
