"""TEST-ONLY: ``reachcast serve`` as a child process on 127.0.0.1, for the tests and the benchmark scripts.

- ``ServeProcess``: ``python -m service.cli serve`` as a child process, for what needs a process of its own
  (signals, exit codes, startup failures, logs, resident memory from /proc/PID/status, benchmarks);
- ``wait_ready``: the readiness poll of every server here (scripts/soak.sh uses it for the server it starts);
- ``free_port``, ``port_answers``, ``proc_status``: ports and resident memory.

The benchmark scripts import it as ``tests.serve_process`` with the repository root on ``sys.path``.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]  # the source tree a ServeProcess runs in
READY_TIMEOUT_S = 120.0  # torch import, checkpoint load and warm-up on a busy 2-core machine


def wait_ready(url: str, timeout_s: float = READY_TIMEOUT_S, alive: Any = None, died: str = "server exited") -> None:
    """Poll ``url/readyz`` until 200; RuntimeError once ``alive()`` is false, TimeoutError after ``timeout_s``.

    ``alive``: None for a server this process cannot watch (``LiveServer`` and ``ServeProcess`` pass theirs).
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if alive is not None and not alive():
            raise RuntimeError(died)
        try:
            if httpx.get(url + "/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise TimeoutError(f"server not ready after {timeout_s} s")


def free_port() -> int:
    # The child binds by number, so there is a small window between this close and its bind;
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
    """``python -m service.cli serve`` with its output in ``log_dir``; stopped on exit, never left running.

    ``repo``: the source tree it runs in (another checkout for a before/after benchmark; put that tree on
    ``PYTHONPATH`` in ``env`` too when this process has one)."""

    def __init__(self, checkpoint: str | Path, log_dir: Path, env: dict[str, str] | None = None,
                 log_level: str = "info", grpc_port: int | None = None, repo: Path = REPO) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.grpc_port = grpc_port
        self.log_path = log_dir / f"serve-{self.port}.log"
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        argv = [sys.executable, "-m", "service.cli", "serve", "--checkpoint", str(checkpoint),
                "--host", "127.0.0.1", "--port", str(self.port), "--log-level", log_level]
        if grpc_port is not None:
            argv += ["--grpc-port", str(grpc_port)]
        self._log = open(self.log_path, "wb")  # a file, not a pipe: a full pipe would block the server
        self.proc = subprocess.Popen(argv, cwd=repo, env=full_env, stdout=self._log, stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> ServeProcess:
        try:
            wait_ready(self.url, timeout_s, lambda: self.proc.poll() is None, "server exited")
        except RuntimeError:
            raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.logs()}") from None
        except TimeoutError as exc:
            raise TimeoutError(f"{exc}:\n{self.logs()}") from None
        return self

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
