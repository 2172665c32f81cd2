"""The reliability tests' server process: ``tests.serve_process.ServeProcess`` with one torch thread per server (the
tests share two cores). Nothing here runs at import.
"""

from __future__ import annotations

from pathlib import Path

from tests.serve_process import READY_TIMEOUT_S, free_port, port_answers, proc_status
from tests.serve_process import ServeProcess as _ServeProcess

REPO = Path(__file__).resolve().parents[2]
__all__ = ["READY_TIMEOUT_S", "REPO", "ServeProcess", "free_port", "port_answers", "proc_status"]


class ServeProcess(_ServeProcess):
    def __init__(self, checkpoint: str | Path, log_dir: Path, env: dict[str, str] | None = None,
                 log_level: str = "info") -> None:
        super().__init__(checkpoint, log_dir, {"OMP_NUM_THREADS": "1", **(env or {})}, log_level)


def metric(text: str, name: str, **labels: str) -> float:
    """One sample of a Prometheus text exposition (0 when absent); labels must match exactly."""
    import re

    want = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    for line in text.splitlines():
        found = re.match(r"^([a-zA-Z_:][\w:]*)(?:\{(.*)\})? (\S+)$", line)
        if found and found.group(1) == name and ",".join(sorted((found.group(2) or "").split(","))) == want:
            return float(found.group(3))
    return 0.0
