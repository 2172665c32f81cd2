"""The reliability tests' server process: ``service.child_process`` with one torch thread per server (the
tests share two cores). Nothing here runs at import.
"""

from __future__ import annotations

from pathlib import Path

from service.child_process import READY_TIMEOUT_S, free_port, port_answers, proc_status
from service.child_process import ServeProcess as _ServeProcess

REPO = Path(__file__).resolve().parents[2]
__all__ = ["READY_TIMEOUT_S", "REPO", "ServeProcess", "free_port", "port_answers", "proc_status"]


class ServeProcess(_ServeProcess):
    def __init__(self, checkpoint: str | Path, log_dir: Path, env: dict[str, str] | None = None,
                 log_level: str = "info") -> None:
        super().__init__(checkpoint, log_dir, {"OMP_NUM_THREADS": "1", **(env or {})}, log_level)
