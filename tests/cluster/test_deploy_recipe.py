"""The deployment recipe under deploy/ (a few seconds; no cluster, no Docker, no Kubernetes needed).

The KubeRay manifest is checked with check-jsonschema (PyPI) against deploy/kuberay/rayservice.schema.json,
its serveConfigV2 against Ray Serve's own config schema, and its application builder is built; the compose
file's commands are parsed with the real ``serve-ray`` parser.
"""

from __future__ import annotations

import argparse
import copy
import shlex
import subprocess
import sys

import pytest
import yaml

from service.cluster.cli import add_serve_ray_parser, options_from_args
from service.cluster.ray_runtime import PROXY_CALLBACK, PROXY_CALLBACK_VAR
from tests.serve_process import REPO

MANIFEST = REPO / "deploy" / "kuberay" / "rayservice.yaml"
SCHEMA = REPO / "deploy" / "kuberay" / "rayservice.schema.json"
COMPOSE = REPO / "deploy" / "ray" / "compose.yaml"
# Importing Ray Serve in this process raises pydantic's deprecation warnings about Ray's own models.
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def check_jsonschema(path):
    pytest.importorskip("check_jsonschema", reason="check-jsonschema (the dev extra) is not installed")
    return subprocess.run([sys.executable, "-m", "check_jsonschema", "--schemafile", str(SCHEMA), str(path)],
                          capture_output=True, text=True, timeout=120)


def manifest():
    return yaml.safe_load(MANIFEST.read_text())


def test_the_rayservice_manifest_matches_its_schema():
    r = check_jsonschema(MANIFEST)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("break_it", [
    lambda m: m["spec"]["rayClusterConfig"]["headGroupSpec"]["rayStartParams"].update({"num-cpus": 0}),
    lambda m: m["spec"]["rayClusterConfig"]["workerGroupSpecs"][0].update({"maxReplica": 4}),
    lambda m: m["spec"]["rayClusterConfig"]["workerGroupSpecs"][0]["template"]["spec"]["containers"][0].pop("image"),
    lambda m: m["spec"].pop("serveConfigV2"),
    lambda m: m.update({"apiVersion": "ray.io/v1alpha1"}),
], ids=["start-param-not-a-string", "misspelt-key", "no-image", "no-serve-config", "old-api-version"])
def test_the_schema_refuses_broken_manifests(tmp_path, break_it):
    broken = copy.deepcopy(manifest())
    break_it(broken)
    path = tmp_path / "broken.yaml"
    path.write_text(yaml.safe_dump(broken))
    r = check_jsonschema(path)
    assert r.returncode == 1, r.stdout + r.stderr


def test_every_node_gets_the_proxy_middleware():
    spec = manifest()["spec"]["rayClusterConfig"]
    groups = [spec["headGroupSpec"], *spec["workerGroupSpecs"]]
    for group in groups:
        for container in group["template"]["spec"]["containers"]:
            env = {e["name"]: e.get("value") for e in container["env"]}
            assert env[PROXY_CALLBACK_VAR] == PROXY_CALLBACK
    compose = yaml.safe_load(COMPOSE.read_text())
    for name in ("ray-head", "ray-worker"):
        assert compose["services"][name]["environment"][PROXY_CALLBACK_VAR] == PROXY_CALLBACK


def test_serve_config_is_valid_for_ray_serve_and_builds_the_app():
    pytest.importorskip("ray", reason="the [cluster] extra (Ray Serve) is not installed")
    from ray.serve.schema import ServeDeploySchema

    from service.cluster.deployment import app_builder

    config = ServeDeploySchema.model_validate(yaml.safe_load(manifest()["spec"]["serveConfigV2"]))
    (app,) = config.applications
    assert app.import_path == "service.cluster.deployment:app_builder"
    built = app_builder(app.args)
    deployment = built._bound_deployment
    assert deployment.ray_actor_options["num_cpus"] == app.args["threads_per_replica"]
    scaling = deployment._deployment_config.autoscaling_config
    assert (scaling.min_replicas, scaling.max_replicas) == (app.args["min_replicas"], app.args["max_replicas"])
    assert deployment.max_queued_requests == app.args["max_queued_requests"]
    with pytest.raises(ValueError, match="unknown reachcast args"):
        app_builder({"replica": 2})


def test_the_compose_commands_are_valid():
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    head = shlex.split(services["ray-head"]["command"])[2]  # sh -c "<script>"
    start, serve = (shlex.split(part) for part in head.split("&&"))
    assert start[:3] == ["ray", "start", "--head"] and "--port=6379" in start
    assert serve[:3] == ["exec", "reachcast", "serve-ray"]
    parser = argparse.ArgumentParser()
    add_serve_ray_parser(parser.add_subparsers(dest="command"))
    options = options_from_args(parser.parse_args(serve[2:]))
    assert options.address == "127.0.0.1:6379" and options.host == "0.0.0.0"
    worker = shlex.split(shlex.split(services["ray-worker"]["command"])[2])
    assert worker[:3] == ["ray", "start", "--address=ray-head:6379"] and "--block" in worker
