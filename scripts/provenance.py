"""What every results file records about the code, the machine and the checkpoint that produced it.

The benchmark scripts import this as a sibling module: Python puts a script's own folder on ``sys.path``
when it runs ``python scripts/NAME.py``.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def commit() -> str:
    """This checkout's short HEAD commit, or "unknown" outside a git checkout."""
    run = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                         check=False)
    return run.stdout.strip() or "unknown"


def machine() -> dict:
    """This machine in words (cores, memory, CPU model), the Python version, our niceness and the load average."""
    with open("/proc/meminfo", encoding="ascii") as handle:
        mem_gb = int(handle.readline().split()[1]) / 1024**2
    with open("/proc/cpuinfo", encoding="utf-8") as handle:
        cpu = next((line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")),
                   platform.processor())
    return {"description": f"{os.cpu_count()}-core {platform.machine()} CPU, {mem_gb:.0f} GB",
            "cpu": cpu, "python": platform.python_version(), "niceness": os.nice(0),
            "load_average_at_start": [round(x, 2) for x in os.getloadavg()]}


def checkpoint(path: Path) -> dict[str, str]:
    """What a run measured: this checkout's commit and the first 16 hex digits of the checkpoint's weights sha256."""
    weights = hashlib.sha256((path / "weights.safetensors").read_bytes()).hexdigest()[:16]
    return {"commit": commit(), "weights_sha256": weights}
