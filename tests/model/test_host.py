"""The machine description every results header carries (model.host)."""

from __future__ import annotations

import os
import re

from model.host import cores, cpu_model, machine_summary, memory_gib


def test_the_machine_is_named_by_its_cpu_cores_and_memory():
    assert cpu_model().strip() and "\n" not in cpu_model()
    assert 1 <= cores() <= (os.cpu_count() or 1)
    assert memory_gib() > 0.1
    summary = machine_summary()
    assert summary.startswith(cpu_model())
    assert re.search(rf", {cores()} cores, \d+ GiB$", summary)
