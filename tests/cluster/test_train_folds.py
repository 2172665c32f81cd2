"""scripts/train_folds.py: serial without an address, one Ray task per fold with one (about 40 s).

Two tiny folds on synthetic walkers written in the ETH/UCY layout (never the real data set): the fold
trained as a Ray task on a local cluster must be the same checkpoint, weight for weight, as the fold
trained serially, and a second run must skip the folds it finds.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import uuid

import pytest
from safetensors.numpy import load_file

from model.data.splits import SPLITS
from model.data.synthetic import synthetic_recordings, write_recording
from tests.cluster.ray_process import MARKER_VAR, marked_pids
from tests.serve_process import REPO

SCRIPT = REPO / "scripts" / "train_folds.py"
TINY = ["--codec-epochs", "1", "--policy-epochs", "1", "--max-batches", "2", "--batch-size", "32",
        "--d-model", "32", "--beam", "1", "--val-stride", "20", "--future-steps", "12", "--threads", "1"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("eth_ucy_like")
    for s, scene in enumerate(("eth", "hotel")):
        for k, split in enumerate(SPLITS):
            folder = root / scene / split
            folder.mkdir(parents=True)
            for rec in synthetic_recordings(seed=10 * s + k, n_recordings=2, walkers=4, steps=40):
                write_recording(rec, folder / f"{rec.name}.txt")
    return root


def train_folds(data_dir, out, *extra, env=None):
    marker = uuid.uuid4().hex
    full_env = {**os.environ, MARKER_VAR: marker, "OMP_NUM_THREADS": "1", **(env or {})}
    full_env.pop("REACHCAST_RAY_ADDRESS", None)
    try:
        return subprocess.run([sys.executable, str(SCRIPT), str(data_dir), str(out), *extra, *TINY], cwd=REPO,
                              env=full_env, capture_output=True, text=True, timeout=400)
    finally:
        for pid in marked_pids(marker):  # whatever of a local Ray cluster outlived the script
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def weights(fold):
    return load_file(str(fold / "weights.safetensors"))


def test_folds_as_ray_tasks_equal_the_serial_folds(data_dir, tmp_path):
    pytest.importorskip("ray", reason="the [cluster] extra (Ray Serve) is not installed")
    serial = train_folds(data_dir, tmp_path / "serial", "--scenes", "eth")
    assert serial.returncode == 0, serial.stdout + serial.stderr
    on_ray = train_folds(data_dir, tmp_path / "ray", "--scenes", "eth", "hotel", "--address", "local")
    assert on_ray.returncode == 0, on_ray.stdout + on_ray.stderr
    assert "2 folds as Ray tasks of 1 CPUs" in on_ray.stdout
    for scene in ("eth", "hotel"):
        assert (tmp_path / "ray" / scene / "manifest.json").is_file()
        assert f"fold {scene}: written" in on_ray.stdout
    a, b = weights(tmp_path / "serial" / "eth"), weights(tmp_path / "ray" / "eth")
    assert a.keys() == b.keys()
    for name in a:
        assert (a[name] == b[name]).all(), name
    # The checkpoints differ by fold: the hotel fold was trained on other data.
    hotel = weights(tmp_path / "ray" / "hotel")
    assert any((hotel[name] != a[name]).any() for name in a)

    again = train_folds(data_dir, tmp_path / "ray", "--scenes", "eth", "hotel", "--address", "local")
    assert again.returncode == 0 and again.stdout.count("exists, skipped") == 2, again.stdout


def test_a_failed_fold_exits_1_and_says_why(data_dir, tmp_path):
    broken = tmp_path / "data"
    (broken / "eth" / "train").mkdir(parents=True)  # no recordings: training stops with an error
    r = train_folds(broken, tmp_path / "bad", "--scenes", "eth")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "fold eth: training failed" in r.stdout and "no .txt files" in r.stderr
    assert not (tmp_path / "bad" / "eth").exists()
