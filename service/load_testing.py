"""The locust driver of the load benchmarks: one headless locust run per user level, and its summary.

Shared by scripts/load_test.py (one server at several user counts) and scripts/benchmark_cluster.py (the plain
server against Ray Serve). Locust runs scripts/locustfile.py from a source checkout; it needs the ``bench``
extra (``pip install -e '.[bench]'``).
"""

from __future__ import annotations

import collections
import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

from model.reports.provenance import commit

REPO = Path(__file__).resolve().parents[1]
LOCUSTFILE = REPO / "scripts" / "locustfile.py"
LOCUST_GRACE_S = 120.0  # locust start-up and shutdown beyond the run's duration before it is killed


def locust_argv(url: str, users: int, duration_s: int, csv_prefix: Path) -> list[str]:
    return [sys.executable, "-m", "locust", "-f", str(LOCUSTFILE), "--headless", "-u", str(users), "-r", str(users),
            "-t", f"{duration_s}s", "--host", url, "--csv", str(csv_prefix), "--only-summary"]


def run_level(url: str, users: int, duration_s: int, wait_s: float, work: Path) -> dict:
    """One locust run of ``users`` users for ``duration_s`` seconds, each pausing ``wait_s`` s between requests;
    returns its summary, computed from the per-request log the locustfile writes.

    Locust's ``--csv`` files stay in ``work`` for a look by hand; they are not read here, since the last
    ``_stats.csv`` write can miss the final second of a run.
    """
    record_path, csv_prefix = work / f"records-{users}.json", work / f"locust-{users}"
    env = {**os.environ, "REACHCAST_LOAD_RECORD": str(record_path), "REACHCAST_LOAD_WAIT_S": str(wait_s)}
    with open(work / f"locust-{users}.log", "wb") as log:
        proc = subprocess.run(locust_argv(url, users, duration_s, csv_prefix), cwd=REPO, env=env, stdout=log,
                              stderr=subprocess.STDOUT, timeout=duration_s + LOCUST_GRACE_S, check=False)
    if not record_path.exists():
        raise RuntimeError(f"locust wrote no records (exit {proc.returncode}); see {work}/locust-{users}.log")
    log_data = json.loads(record_path.read_text(encoding="utf-8"))
    summary = summarise(log_data["records"], log_data["elapsed_s"])
    return {"users": users, "locust_exit_code": proc.returncode, **summary}


def summarise(records: list[list], elapsed_s: float) -> dict:
    """Latency of the answered requests, rates over the whole run, errors by kind, p50 by agent count.

    ``records``: one ``[agents, latency_ms, error kind or None]`` per request, as the locustfile logs them.
    """
    ok = [(n, ms) for n, ms, err in records if err is None]
    lat = np.array([ms for _, ms in ok], dtype=float)
    pct = {f"p{q}_ms": round(float(np.percentile(lat, q)), 1) if len(lat) else None for q in (50, 95, 99)}
    by_agents: dict[int, list[float]] = collections.defaultdict(list)
    for n, ms in ok:
        by_agents[n].append(ms)
    errors = collections.Counter(err for _, _, err in records if err is not None)
    return {"elapsed_s": round(elapsed_s, 2), "requests": len(records), "ok": len(ok), **pct,
            "max_ms": round(float(lat.max()), 1) if len(lat) else None,
            "requests_per_s": round(len(records) / elapsed_s, 2),
            "agent_forecasts": sum(n for n, _ in ok),
            "agent_forecasts_per_s": round(sum(n for n, _ in ok) / elapsed_s, 2),
            "mean_agents_per_request": round(sum(n for n, _ in ok) / len(ok), 2) if ok else None,
            "errors": sum(errors.values()), "errors_by_kind": dict(errors.most_common()),
            "p50_ms_by_agents": {n: round(float(np.median(v)), 1) for n, v in sorted(by_agents.items())}}


def machine() -> dict:
    """This machine in words (cores, memory, CPU model), the Python version, our niceness and the load average."""
    with open("/proc/meminfo", encoding="ascii") as handle:
        mem_gb = int(handle.readline().split()[1]) / 1024**2
    with open("/proc/cpuinfo", encoding="utf-8") as handle:
        cpu = next((line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")),
                   platform.processor())
    return {"description": f"{os.cpu_count()}-core {platform.machine()} CPU sandbox, {mem_gb:.0f} GB",
            "cpu": cpu, "python": platform.python_version(), "niceness": os.nice(0),
            "load_average_at_start": [round(x, 2) for x in os.getloadavg()]}


def provenance(checkpoint: Path) -> dict[str, str]:
    """What a run measured: this checkout's commit and the first 16 hex digits of the checkpoint's weights sha256."""
    weights = hashlib.sha256((checkpoint / "weights.safetensors").read_bytes()).hexdigest()[:16]
    return {"commit": commit(), "weights_sha256": weights}
