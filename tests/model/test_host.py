"""The machine description every results header carries (model.host)."""

from __future__ import annotations

import os
import re
import subprocess

from model.host import REPO, cores, cpu_model, machine_summary, memory_gib, source_commit


def test_the_machine_is_named_by_its_cpu_cores_and_memory():
    assert cpu_model().strip() and "\n" not in cpu_model()
    assert 1 <= cores() <= (os.cpu_count() or 1)
    assert memory_gib() > 0.1
    summary = machine_summary()
    assert summary.startswith(cpu_model())
    assert re.search(rf", {cores()} cores, \d+ GiB$", summary)


def test_the_commit_is_the_checkouts_head_and_unknown_outside_git(tmp_path):
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout
    assert source_commit() == (head.strip() or "unknown")
    assert source_commit(tmp_path) == "unknown"  # a directory that is no checkout (a wheel's site-packages)
