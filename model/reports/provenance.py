"""What every results file records about the code that produced it."""

from __future__ import annotations

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def commit() -> str:
    """This checkout's short HEAD commit, or "unknown" outside a git checkout."""
    run = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                         check=False)
    return run.stdout.strip() or "unknown"
