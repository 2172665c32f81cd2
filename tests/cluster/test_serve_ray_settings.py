"""Bad ``serve-ray`` settings: a clear message, a non-zero exit, and no cluster started (a few seconds).

The command runs as a real child process; an unknown address is a loopback port with nothing behind it.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from service.cluster.options import ClusterOptions
from service.cluster.ray_runtime import RayMissing, require_ray
from tests.serve_process import REPO, free_port


def serve_ray(*args, module="service.cli", timeout=120):
    return subprocess.run([sys.executable, "-m", module, "serve-ray", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize(("args", "message"), [
    (["--replicas", "0"], "--replicas must be at least 1, got 0"),
    (["--threads-per-replica", "0"], "--threads-per-replica must be at least 1"),
    (["--min-replicas", "3", "--max-replicas", "2", "--replicas", "3"], "--max-replicas (2) is below --min"),
    (["--min-replicas", "0"], "--min-replicas must be at least 1"),
    (["--replicas", "5", "--max-replicas", "4"], "--replicas 5 (the initial count) must lie between"),
    (["--target-ongoing-requests", "4"], "needs autoscaling"),
    (["--address", "ray://head:10001"], "Ray Client (ray://) addresses are not supported"),
    (["--address", "head"], "is not HOST:PORT"),
    (["--checkpoint", "/nonexistent/ckpt"], "no checkpoint there"),
])
def test_bad_settings_exit_2_before_anything_starts(args, message):
    r = serve_ray(*args)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr  # one line, no log noise


def test_the_reachcast_entry_point_has_the_sub_command():
    import tomllib

    script = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]["reachcast"]
    r = serve_ray("--replicas", "0", module=script.split(":")[0])  # the module the `reachcast` script runs
    assert r.returncode == 2 and "--replicas must be at least 1" in r.stderr


def test_an_address_where_no_cluster_answers_exits_2():
    pytest.importorskip("ray", reason="the [cluster] extra (Ray Serve) is not installed")
    address = f"127.0.0.1:{free_port()}"
    r = serve_ray("--address", address)
    assert r.returncode == 2, r.stderr
    assert f"no Ray cluster answers at {address}" in r.stderr and "Traceback" not in r.stderr


def test_more_cpus_than_the_local_cluster_has_exits_2():
    pytest.importorskip("ray", reason="the [cluster] extra (Ray Serve) is not installed")
    r = serve_ray("--replicas", "2", "--threads-per-replica", "2", "--num-cpus", "2")
    assert r.returncode == 2, r.stderr
    assert "2 replicas x 2 threads need 4 CPUs; this local cluster has 2" in r.stderr


def test_without_ray_the_command_says_how_to_install_it():
    code = ("import sys; sys.modules['ray'] = None\n"  # what Python does for a module that is not installed
            "from service.cli import main; sys.exit(main(['serve-ray']))")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 4, r.stderr
    assert "pip install 'reachcast[cluster]'" in r.stderr and "Traceback" not in r.stderr


def test_require_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(RayMissing, match=r"reachcast\[cluster\]"):
        require_ray()


def test_autoscaling_options_become_rays_config():
    opts = ClusterOptions(replicas=2, min_replicas=1, max_replicas=4, target_ongoing_requests=8)
    assert opts.autoscaling_config() == {"min_replicas": 1, "max_replicas": 4, "initial_replicas": 2,
                                         "target_ongoing_requests": 8}
    assert opts.cpus_needed == 1
    assert ClusterOptions(replicas=3, threads_per_replica=2).autoscaling_config() is None
    assert ClusterOptions(replicas=3, threads_per_replica=2).cpus_needed == 6
    # Only an upper bound given: at least one replica, at most that bound, the target half the replica's queue.
    assert ClusterOptions(max_replicas=3, max_ongoing_requests=10).autoscaling_config() == {
        "min_replicas": 1, "max_replicas": 3, "initial_replicas": 1, "target_ongoing_requests": 5.0}


def test_cluster_processes_get_patient_proxy_checks_unless_set(monkeypatch):
    from service.cluster.ray_runtime import PROXY_CHECK_DEFAULTS, local_cluster_env

    for name in PROXY_CHECK_DEFAULTS:
        monkeypatch.delenv(name, raising=False)
    env = local_cluster_env()
    assert {k: env[k] for k in PROXY_CHECK_DEFAULTS} == PROXY_CHECK_DEFAULTS
    assert all(float(v) > 5.0 for v in PROXY_CHECK_DEFAULTS.values())  # above Serve's own 5 s ready check
    monkeypatch.setenv("RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S", "7")
    assert local_cluster_env()["RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S"] == "7"  # the operator's value wins
