"""A small synthetic BRS cache, solved once per test session (a few seconds)."""

from __future__ import annotations

import numpy as np
import pytest

from model.config import ReachConfig
from model.reach.solver import assemble_cache, solve_set

DT = 0.4
CHUNK = 3


@pytest.fixture(scope="session")
def small_cfg() -> ReachConfig:
    return ReachConfig(v_max=(1.0, 2.0), a_max=1.0, omega_max=1.5, nx=21, nv=7, ntheta=12, n_v0=3,
                       speed_tol=0.3, velocity_tol=0.3, heading_tol=0.5, substeps=2)


@pytest.fixture(scope="session")
def small_solved(small_cfg: ReachConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """float32 (values, extents) per v_max set, as solve_set returns them."""
    return [solve_set(small_cfg, v, DT, CHUNK) for v in small_cfg.v_max]


@pytest.fixture(scope="session")
def small_cache(small_cfg: ReachConfig, small_solved) -> dict:
    return assemble_cache(small_cfg, DT, small_solved)
