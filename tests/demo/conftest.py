"""One live server (the tiny checkpoint, or REACHCAST_DEMO_CHECKPOINT) for the page tests of this folder."""

from __future__ import annotations

import os

import pytest

from service.settings import Settings
from tests.live_server import LiveServer


@pytest.fixture(scope="package")
def live(tiny_checkpoint):
    # REACHCAST_DEMO_CHECKPOINT (say, model/weights/default) makes the picture in docs/results.md show a real model.
    checkpoint = os.environ.get("REACHCAST_DEMO_CHECKPOINT") or str(tiny_checkpoint)
    with LiveServer(Settings(checkpoint=checkpoint, max_wait_ms=5)) as server:
        yield server
