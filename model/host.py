"""This machine and this checkout in the words every results header uses: its CPU model, cores, memory and commit.

One place, so that the eval command's tables and the benchmarks' files name a machine and a commit alike (the
scripts import it from here: ``model`` never imports ``scripts``).
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # the checkout this package runs from (a wheel has no git)


def source_commit(repo: Path = REPO) -> str:
    """The short HEAD commit of the checkout at ``repo`` (this package's), or "unknown" outside a git checkout."""
    try:
        run = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True,
                             check=False, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return run.stdout.strip() or "unknown"


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), or what ``platform`` knows where that file is missing."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            return next(line.split(":", 1)[1].strip() for line in handle if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def cores() -> int:
    """The cores this process may run on (its affinity: a container's share, not the host's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def memory_gib() -> float:
    """Physical memory, GiB."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30


def machine_summary() -> str:
    """"<CPU model>, <n> cores, <m> GiB": the header line of a results file."""
    return f"{cpu_model()}, {cores()} cores, {memory_gib():.0f} GiB"
