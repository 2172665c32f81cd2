"""Ray itself: import it (a clear error without the ``[cluster]`` extra), start or join a cluster, stop.

A local cluster is kept small (the CPUs asked for, no dashboard, a small object store). Its processes
inherit this process's environment, which is how the HTTP proxy learns of ``service.cluster.proxy``
(``RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH``) and how every worker imports this source tree. A joined
cluster must have been started with that variable (deploy/ says how): the proxy is one per node, and it
reads its environment when its node starts.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from pathlib import Path
from types import ModuleType

from service.cluster.options import ClusterOptions, parse_address

logger = logging.getLogger("reachcast.cluster")
SOURCE_ROOT = Path(__file__).resolve().parents[2]  # the folder holding service/ and model/
PROXY_CALLBACK = "service.cluster.proxy:proxy_middlewares"
PROXY_CALLBACK_VAR = "RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH"
CONNECT_TIMEOUT_S = 5.0  # a head node that does not accept a TCP connection in this long is not there
INSTALL_HINT = "pip install 'reachcast[cluster]'"
# Serve gives a new HTTP proxy 5 s to answer its ready check (10 s its health check), three times, then kills
# it; serve.start then fails. A proxy process that starts on a busy 2-core node (replicas warming up beside
# it) can take longer than that, so a cluster started here allows 30 s unless the caller set them.
PROXY_CHECK_DEFAULTS = {"RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S": "30", "RAY_SERVE_PROXY_HEALTH_CHECK_TIMEOUT_S": "30"}


class RayMissing(RuntimeError):
    """Ray (the ``[cluster]`` extra) is not installed."""


def require_ray() -> ModuleType:
    """The ``ray`` module with Ray Serve, or RayMissing saying how to install it."""
    try:
        import ray
        import ray.serve  # noqa: F401 - ray without its serve extra has no ray.serve deps (fastapi ok, aiohttp no)
    except ImportError as exc:
        raise RayMissing(f"Ray Serve is not installed ({exc.msg}); install the cluster extra: {INSTALL_HINT}") from None
    return ray


def local_cluster_env() -> dict[str, str]:
    """Variables a local cluster's processes must inherit: the proxy's middleware, this source tree, and
    proxy check timeouts for small busy nodes (each kept where the environment already sets it)."""
    path = os.environ.get("PYTHONPATH", "")
    parts = [str(SOURCE_ROOT), *[p for p in path.split(os.pathsep) if p and p != str(SOURCE_ROOT)]]
    checks = {k: os.environ.get(k, v) for k, v in PROXY_CHECK_DEFAULTS.items()}
    return {PROXY_CALLBACK_VAR: PROXY_CALLBACK, "PYTHONPATH": os.pathsep.join(parts), **checks}


def connect(options: ClusterOptions) -> bool:
    """Start a local cluster, or join ``options.address``; True when this process started it.

    Raises ValueError for settings the cluster cannot satisfy, ConnectionError when no cluster answers.
    """
    ray = require_ray()
    if options.address is None:
        cpus = options.local_cpus()
        if options.cpus_needed > cpus:
            raise ValueError(f"{options.replica_bounds[0]} replicas x {options.threads_per_replica} threads need "
                             f"{options.cpus_needed} CPUs; this local cluster has {cpus} (--num-cpus)")
        os.environ.update(local_cluster_env())
        # address="local": always a new cluster; without it Ray attaches to one that `ray start` left running.
        ray.init(address="local", num_cpus=cpus, include_dashboard=False,
                 object_store_memory=options.object_store_mb * 2**20, logging_level=logging.WARNING)
        return True
    host_port = parse_address(options.address)
    if host_port is not None and not _answers(*host_port):
        raise ConnectionError(f"no Ray cluster answers at {options.address} (is the head node started, "
                              f"`ray start --head --port {host_port[1]}`?)")
    try:
        ray.init(address=options.address, logging_level=logging.WARNING)
    except ConnectionError as exc:
        raise ConnectionError(f"cannot join the Ray cluster at {options.address}: {exc}") from None
    _wait_for_cpus(ray, options)
    if os.environ.get(PROXY_CALLBACK_VAR) != PROXY_CALLBACK:
        logger.warning("joining a cluster: its nodes must have been started with %s=%s, or Ray's own errors "
                       "(a full queue, a failed replica) reach clients as plain text (deploy/README.md)",
                       PROXY_CALLBACK_VAR, PROXY_CALLBACK)
    return False


def _wait_for_cpus(ray: ModuleType, options: ClusterOptions) -> None:
    """Worker nodes may still be joining: wait (up to the deploy timeout) until the fewest replicas fit."""
    deadline = time.monotonic() + options.deploy_timeout_s
    while (cpus := int(ray.cluster_resources().get("CPU", 0))) < options.cpus_needed:
        if time.monotonic() > deadline:
            ray.shutdown()
            raise ValueError(f"the cluster at {options.address} has {cpus} CPUs; {options.replica_bounds[0]} "
                             f"replicas x {options.threads_per_replica} threads need {options.cpus_needed}")
        logger.info("the cluster has %d CPUs, the replicas need %d: waiting for worker nodes", cpus,
                    options.cpus_needed)
        time.sleep(5.0)


def _answers(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            return True
    except OSError:
        return False


def disconnect() -> None:
    """Leave the cluster (and stop it, when this process started it)."""
    import ray

    if ray.is_initialized():
        ray.shutdown()
