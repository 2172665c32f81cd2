"""What every results file records about the code, the machine and the checkpoint that produced it.

The benchmark scripts import this as a sibling module: Python puts a script's own folder on ``sys.path``
when it runs ``python scripts/NAME.py``.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path

from model.host import cores, cpu_model, memory_gib, source_commit

REPO = Path(__file__).resolve().parents[1]


def commit() -> str:
    """This checkout's short HEAD commit, or "unknown" outside a git checkout."""
    return source_commit(REPO)


def machine() -> dict:
    """This machine in words (cores, memory, CPU model), the Python version, our niceness and the load average."""
    return {"description": f"{cores()}-core {platform.machine()} CPU, {memory_gib():.0f} GB", "cpu": cpu_model(),
            "python": platform.python_version(), "niceness": os.nice(0),
            "load_average_at_start": [round(x, 2) for x in os.getloadavg()]}


def checkpoint(path: Path) -> dict[str, str]:
    """What a run measured: this checkout's commit and the first 16 hex digits of the checkpoint's weights sha256."""
    weights = hashlib.sha256((path / "weights.safetensors").read_bytes()).hexdigest()[:16]
    return {"commit": commit(), "weights_sha256": weights}
