"""``serve-ray --address``: join a cluster started with ``ray start --head``, as deploy/README.md does it.

Cost: about 30 s (a one-CPU head node, one replica of the tiny checkpoint). The head is stopped by PID at
the end (its processes carry their own marker); nothing else on the machine is touched.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import httpx
import pytest

from tests.serve_process import REPO, free_port, port_answers

pytest.importorskip("ray", reason="the [cluster] extra (Ray Serve) is not installed")
from service.cluster.ray_runtime import local_cluster_env  # noqa: E402
from tests.cluster.ray_process import MARKER_VAR, RayServeProcess, marked_pids  # noqa: E402

pytestmark = pytest.mark.cluster


def test_joins_a_running_cluster_serves_and_leaves_it_running(tiny_checkpoint, tmp_path):
    head_marker, port = uuid.uuid4().hex, free_port()
    env = {**os.environ, **local_cluster_env(), MARKER_VAR: head_marker, "OMP_NUM_THREADS": "1"}
    ray = str(Path(sys.executable).with_name("ray"))  # the venv's ray CLI
    start = [ray, "start", "--head", f"--port={port}", "--num-cpus=1", "--include-dashboard=false",
             "--disable-usage-stats"]
    try:
        r = subprocess.run(start, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
        assert r.returncode == 0, r.stdout + r.stderr
        args = ["--address", f"127.0.0.1:{port}", "--checkpoint", str(tiny_checkpoint), "--replicas", "1"]
        server = RayServeProcess(args, tmp_path, {"OMP_NUM_THREADS": "1"})
        try:
            server.wait_ready()
            body = {"agents": [{"id": "a", "history": [[0.4 * i, 0.0] for i in range(8)]}], "num_samples": 2,
                    "seed": 3}
            assert httpx.post(server.url + "/v1/forecast", json=body, timeout=60).status_code == 200
            assert "ready at" in server.logs()
        finally:
            assert server.stop() == 0, server.logs()[-3000:]
        # The deploying process removed its application, not the cluster it joined.
        assert port_answers(port), "the joined cluster was stopped"
        # Serve's proxy stays up with the cluster; without the application it answers 503 not-ready.
        readyz = httpx.get(server.url + "/readyz", timeout=10)
        assert readyz.status_code == 503 and readyz.json()["type"].endswith("/not-ready"), readyz.text
    finally:
        for pid in marked_pids(head_marker):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        # `ray start` noted this head as the machine's current cluster; `ray stop` would remove the note.
        note = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
        if note.is_file() and note.read_text().strip().endswith(f":{port}"):
            note.unlink()
