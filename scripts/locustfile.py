"""Locust load test of ``POST /v1/forecast`` (docs/API.md, HTTP API v1): a robot asking about the people near it.

Each request is one scene of 1 to 8 pedestrians (fewer more often, ``AGENT_COUNT_WEIGHTS``) with histories of
``obs_steps`` points ending at the same instant, 20 samples, the default horizon and the default guidance. Every
forecast request carries its agent count, in its stats name (``/v1/forecast [3 agents]``) and in its context, so
agent-forecasts (agents x answered requests) can be counted. A 200 counts only when its body has one forecast per
agent of the right shape; failures are named by kind (``HTTP 503``, ``connection: ...``, ``bad body: ...``),
and after a 503 the user waits the ``Retry-After`` it was given.

    locust -f scripts/locustfile.py --headless -u 8 -r 8 -t 60s --host http://127.0.0.1:8000

Environment: ``REACHCAST_API_KEY`` (sent as a bearer token when set), ``REACHCAST_LOAD_WAIT_S`` (pause between a
user's requests, default 0: each user sends its next request as soon as the last is answered),
``REACHCAST_LOAD_RECORD`` (a JSON file that gets every forecast request as ``[agents, ms, error]`` when the test
stops; ``scripts/load_test.py`` reads it).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import random
import time

from locust import FastHttpUser, events, task

SAMPLES = 20  # samples per agent, as a planner would ask for
AGENT_COUNT_WEIGHTS = {1: 25, 2: 20, 3: 15, 4: 12, 5: 10, 6: 8, 7: 5, 8: 5}  # people in view; mean 3.3
SCENE_RADIUS_M = 8.0  # agents start within this distance of the robot
STANDING_SHARE = 0.1  # share of agents that stand still (and only jitter)
WALK_SPEED_M_S = (1.3, 0.25)  # mean and spread of walking speed, clipped to [0.3, 2.0]
TURN_RATE_RAD_S = 0.15  # spread of a walker's constant turn rate
NOISE_M = 0.02  # tracking noise on every point
MAX_RECORDS = 500_000  # bound on the per-request log (60 s at 100 req/s is 6,000)

_records: list[list] = []
_clock = {"start": 0.0, "stop": 0.0}
_user_seeds = itertools.count()  # user k draws its scenes from Random(k): the same mix on every run


def walker(rng: random.Random, steps: int, dt: float) -> list[list[float]]:
    """One pedestrian's history: a constant-speed arc with tracking noise, oldest point first."""
    radius, bearing = SCENE_RADIUS_M * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
    x, y = radius * math.cos(bearing), radius * math.sin(bearing)
    standing = rng.random() < STANDING_SHARE
    speed = 0.0 if standing else min(max(rng.gauss(*WALK_SPEED_M_S), 0.3), 2.0)
    heading, turn = rng.uniform(-math.pi, math.pi), rng.gauss(0.0, TURN_RATE_RAD_S)
    points = []
    for _ in range(steps):
        points.append([round(x + rng.gauss(0, NOISE_M), 3), round(y + rng.gauss(0, NOISE_M), 3)])
        x, y, heading = x + speed * dt * math.cos(heading), y + speed * dt * math.sin(heading), heading + turn * dt
    return points


def scene(rng: random.Random, n_agents: int, steps: int, dt: float) -> list[dict]:
    return [{"id": f"p{i}", "history": walker(rng, steps, dt)} for i in range(n_agents)]


def check_body(body: dict, n_agents: int, horizon: int) -> str | None:
    """Why a 200 body breaks the contract, or None."""
    forecasts = body.get("forecasts")
    if not isinstance(forecasts, list) or len(forecasts) != n_agents:
        return "bad body: forecast count"
    for forecast in forecasts:
        trajectories = forecast.get("trajectories") or []
        if len(trajectories) != SAMPLES or any(len(t) != horizon for t in trajectories):
            return "bad body: trajectory shape"
    return None


def retry_after_s(headers) -> float:
    try:
        return min(max(float(headers.get("Retry-After") or 1.0), 0.0), 30.0)
    except ValueError:
        return 1.0  # an HTTP date instead of seconds: the service never sends one


class RobotUser(FastHttpUser):
    """One robot: reads the model's contract once, then asks for forecasts of the scene around it."""

    backoff_s = 0.0  # after a 503, the next request waits its Retry-After, as a well-behaved client does
    network_timeout = 60.0  # beyond the server's own 30 s request timeout
    connection_timeout = 10.0

    def wait_time(self) -> float:
        wait, self.backoff_s = max(float(os.environ.get("REACHCAST_LOAD_WAIT_S", "0")), self.backoff_s), 0.0
        return wait

    def on_start(self) -> None:
        key = os.environ.get("REACHCAST_API_KEY")
        self.auth = {"Authorization": f"Bearer {key}"} if key else {}
        info = self.client.get("/v1/model", headers=self.auth).json()
        self.dt, self.steps = float(info["dt"]), int(info["obs_steps"])
        self.horizon = int(info["default_tokens"]) * int(info["chunk_steps"])
        self.rng = random.Random(next(_user_seeds))
        self.counts, self.weights = list(AGENT_COUNT_WEIGHTS), list(AGENT_COUNT_WEIGHTS.values())

    @task
    def forecast(self) -> None:
        n = self.rng.choices(self.counts, self.weights)[0]
        body = {"agents": scene(self.rng, n, self.steps, self.dt), "num_samples": SAMPLES}
        with self.client.post("/v1/forecast", json=body, headers=self.auth, name=f"/v1/forecast [{n} agents]",
                              context={"agents": n}, catch_response=True) as resp:
            if resp.status_code == 0:
                resp.failure(f"connection: {type(resp.error).__name__}")
            elif resp.status_code != 200:
                resp.failure(f"HTTP {resp.status_code}")
                if resp.status_code == 503:
                    self.backoff_s = retry_after_s(resp.headers)
            else:
                try:
                    problem = check_body(resp.json(), n, self.horizon)
                except ValueError:
                    problem = "bad body: not JSON"
                if problem:
                    resp.failure(problem)


@events.request.add_listener
def _record(name, response_time, exception, context, **_kwargs) -> None:
    if context and "agents" in context and len(_records) < MAX_RECORDS:
        _records.append([context["agents"], round(response_time, 2), str(exception) if exception else None])


@events.test_start.add_listener
def _started(**_kwargs) -> None:
    _records.clear()
    _clock["start"] = time.monotonic()


@events.test_stop.add_listener
def _stopped(**_kwargs) -> None:
    _clock["stop"] = time.monotonic()
    path = os.environ.get("REACHCAST_LOAD_RECORD")
    if path:
        with open(path, "w", encoding="utf-8") as handle:
            json.dump({"elapsed_s": _clock["stop"] - _clock["start"], "records": _records}, handle)
