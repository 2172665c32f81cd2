"""Property-based fuzzing of the live server from its own /openapi.json (schemathesis, <= 175 cases).

Checks: no 5xx, documented status codes, content types and headers, and responses that match their
schemas. ``positive_data_acceptance`` is left out: some rules of API.md (unique ids, increasing
timestamps, futures in whole chunks) cannot be written in JSON Schema, so schema-valid bodies may get 422.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service.settings import Settings
from tests.live_server import LiveServer

pytest.importorskip("schemathesis")
EXAMPLES_PER_OPERATION = 25  # 7 operations: at most 175 generated cases


def schemathesis_command() -> str:
    beside = Path(sys.executable).parent / "schemathesis"
    found = str(beside) if beside.exists() else shutil.which("schemathesis")
    if found is None:
        pytest.skip("the schemathesis command is not installed")
    return found


def test_fuzz_openapi(tiny_checkpoint, tmp_path):
    command = schemathesis_command()
    with LiveServer(Settings(checkpoint=str(tiny_checkpoint), max_samples=32, max_agents=16)) as live:
        argv = [command, "run", f"{live.url}/openapi.json", "--checks", "all",
                "--exclude-checks", "positive_data_acceptance", "--phases", "fuzzing",
                "-n", str(EXAMPLES_PER_OPERATION), "--seed", "1", "-w", "1", "--no-color",
                "--generation-database", "none", "--suppress-health-check", "all",
                "--request-timeout", "60"]
        env = {**os.environ, "SCHEMATHESIS_HOOKS": ""}
        run = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert "passed" in run.stdout
