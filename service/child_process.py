"""`reachcast serve` as a real child process on 127.0.0.1, for callers that need a process of its own:
the reliability tests (signals, exit codes, startup failures, logs, resident memory from
/proc/PID/status) and the load test. Nothing here runs at import.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]  # the source tree the child runs in
READY_TIMEOUT_S = 120.0  # torch import, checkpoint load and warm-up on a busy 2-core machine


def free_port() -> int:
    # The subprocess binds by number, so there is a small window between this close and its bind;
    # a port the OS just handed out is almost never taken again at once.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def port_answers(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def proc_status(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM (peak RSS) of a process, in kB."""
    out = {}
    with open(f"/proc/{pid}/status", encoding="ascii") as handle:
        for line in handle:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0])
    return out


class ServeProcess:
    """``python -m service.cli serve`` with its output in ``log_dir``; stopped on exit, never left running."""

    def __init__(self, checkpoint: str | Path, log_dir: Path, env: dict[str, str] | None = None,
                 log_level: str = "info") -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_dir / f"serve-{self.port}.log"
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        argv = [sys.executable, "-m", "service.cli", "serve", "--checkpoint", str(checkpoint),
                "--host", "127.0.0.1", "--port", str(self.port), "--log-level", log_level]
        self._log = open(self.log_path, "wb")  # a file, not a pipe: a full pipe would block the server
        self.proc = subprocess.Popen(argv, cwd=REPO, env=full_env, stdout=self._log, stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> ServeProcess:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.logs()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise TimeoutError(f"server not ready after {timeout_s} s:\n{self.logs()}")

    def rss_kb(self) -> dict[str, int]:
        return proc_status(self.pid)

    def logs(self) -> str:
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def terminate(self, timeout_s: float = 60.0) -> int:
        """SIGTERM, then the exit code (a kill after ``timeout_s``, so no test leaves a server behind)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            raise
        finally:
            self._log.close()

    def __enter__(self) -> ServeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self._log.close()
