"""``reachcast serve-ray`` as a child process on 127.0.0.1, for the cluster tests and benchmarks.

Every process of its local Ray cluster (raylet, GCS, Serve controller, proxy, replicas) inherits a marker
variable, so the replicas can be found (to kill one) and everything can be stopped by PID at the end, even
processes that Ray left behind; nothing else on the machine is touched (no ``ray stop``).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx

from tests.serve_process import REPO, free_port

MARKER_VAR = "REACHCAST_TEST_CLUSTER"
READY_TIMEOUT_S = 240.0  # Ray's start plus each replica's torch import, load and warm-up, on 2 busy cores


def marked_pids(marker: str) -> list[int]:
    """PIDs of the processes whose environment carries ``MARKER_VAR=marker``."""
    needle = f"{MARKER_VAR}={marker}".encode()
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            environ = Path(f"/proc/{entry}/environ").read_bytes()
        except OSError:
            continue
        if needle in environ.split(b"\0"):
            pids.append(int(entry))
    return sorted(pids)


def replica_pids(marker: str) -> list[int]:
    """PIDs of the cluster's Serve replicas (Ray titles their processes ``ray::ServeReplica:...``)."""
    out = []
    for pid in marked_pids(marker):
        try:
            title = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if title.startswith(b"ray::ServeReplica") and _alive(pid):
            out.append(pid)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


class RayServeProcess:
    """``python -m service.cli serve-ray ARGS`` with its log in ``log_dir``; always fully stopped."""

    def __init__(self, args: list[str], log_dir: Path, env: dict[str, str] | None = None) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.marker = uuid.uuid4().hex
        self.log_path = log_dir / f"serve-ray-{self.port}.log"
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", MARKER_VAR: self.marker, **(env or {})}
        argv = [sys.executable, "-m", "service.cli", "serve-ray", "--host", "127.0.0.1",
                "--port", str(self.port), *args]
        self._log = open(self.log_path, "wb")  # a file, not a pipe: a full pipe would block the server
        self.proc = subprocess.Popen(argv, cwd=REPO, env=full_env, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> RayServeProcess:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"serve-ray exited with {self.proc.returncode}:\n{self.logs()[-4000:]}")
            if "threads ready at" in self.logs():
                return self
            time.sleep(0.2)
        raise TimeoutError(f"serve-ray not ready after {timeout_s} s:\n{self.logs()[-4000:]}")

    def logs(self) -> str:
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def replica_running_events(self) -> list[tuple[float, int]]:
        """(unix time, replicas running) for each change the CLI logged, in order."""
        events = []
        for m in re.finditer(r"^(\S+ \S+),(\d+) INFO reachcast.cluster: replicas running: (\d+)", self.logs(), re.M):
            stamp = time.mktime(time.strptime(m.group(1), "%Y-%m-%d %H:%M:%S")) + int(m.group(2)) / 1000
            events.append((stamp, int(m.group(3))))
        return events

    def stop(self, timeout_s: float = 90.0) -> int | None:
        """SIGTERM and wait; then SIGKILL whatever of the cluster is left. The CLI's exit code (None if killed)."""
        code = None
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        finally:
            self._kill_leftovers()
            self._log.close()
        return code

    def _kill_leftovers(self) -> None:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            left = [p for p in marked_pids(self.marker) if _alive(p)]
            if not left:
                return
            for pid in left:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.2)

    def __enter__(self) -> RayServeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def wait_for(predicate, timeout_s: float, period_s: float = 0.2) -> bool:  # noqa: ANN001
    """Poll ``predicate()`` until it is true or ``timeout_s`` passes; its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(period_s)


def readyz(url: str) -> int | None:
    try:
        return httpx.get(url + "/readyz", timeout=5.0).status_code
    except httpx.TransportError:
        return None
