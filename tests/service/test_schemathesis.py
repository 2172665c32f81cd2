"""Property-based fuzzing of the live server, with the shipped bundle, from its own /openapi.json (schemathesis).

Every check (``--checks all``) on schema-valid and schema-invalid requests (``--mode all``): no 5xx, documented
status codes, content types and headers, responses that match their schemas, schema-invalid requests refused,
and schema-valid ones accepted. The one exception is a 422 for a rule JSON Schema cannot state (unique ids,
increasing timestamps, futures in whole chunks, ...): ``schemathesis_hooks`` names each, and docs/API.md lists them.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service.settings import Settings
from tests.live_server import LiveServer
from tests.service.schemathesis_hooks import UNSTATABLE

pytest.importorskip("schemathesis")
ROOT = Path(__file__).resolve().parents[2]
EXAMPLES_PER_OPERATION = 30  # 8 operations, coverage and fuzzing: about 500 cases


def schemathesis_command() -> str:
    beside = Path(sys.executable).parent / "schemathesis"
    found = str(beside) if beside.exists() else shutil.which("schemathesis")
    if found is None:
        pytest.skip("the schemathesis command is not installed")
    return found


def test_fuzz_openapi(tmp_path):
    command = schemathesis_command()
    with LiveServer(Settings(max_samples=32, max_agents=16, max_wait_ms=1)) as live:
        argv = [command, "run", f"{live.url}/openapi.json", "--checks", "all", "--mode", "all",
                "-n", str(EXAMPLES_PER_OPERATION), "--seed", "1", "-w", "1", "--no-color",
                "--generation-database", "none", "--suppress-health-check", "all", "--request-timeout", "60"]
        env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.service.schemathesis_hooks",
               "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
        run = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert "No issues found" in run.stdout, run.stdout[-3000:]


def test_every_rule_the_schema_cannot_state_is_documented():
    listed = (ROOT / "docs" / "API.md").read_text(encoding="utf-8").split("### Rules the schema cannot state")[1]
    listed = listed.split("\n#")[0]
    for rule in UNSTATABLE:
        assert f"- {rule}" in listed, rule
