"""Shared fixtures: a tiny real checkpoint trained on synthetic walkers (never ETH/UCY)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """Path of a tiny codec + transformer policy bundle trained for a few seconds on synthetic data."""
    from model.train import build_tiny_checkpoint

    torch.set_num_threads(1)  # tests share two cores; one thread avoids oversubscription
    return build_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny", seed=0)


@pytest.fixture(scope="session")
def tiny_forecaster(tiny_checkpoint):
    from model.forecaster import Forecaster

    return Forecaster.load(tiny_checkpoint)
