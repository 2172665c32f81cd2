"""Property-based fuzzing of the ETH/UCY reader: any file either parses into sane tracks or raises
DataFormatError (never another exception). Bounded for CI: a few hundred small files, no deadline;
``REACHCAST_FUZZ_EXAMPLES=3000`` runs a longer, randomised search by hand.

Two defects found here are fixed in model/data/reader.py and guarded below: bytes that are not UTF-8, and
frame numbers whose span overflows the step grid, both now raise DataFormatError.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from model.data.reader import DataFormatError, Recording, parse_rows, read_recording

CI = settings(max_examples=int(os.environ.get("REACHCAST_FUZZ_EXAMPLES", "300")), deadline=None,
              suppress_health_check=[HealthCheck.too_slow],
              derandomize="REACHCAST_FUZZ_EXAMPLES" not in os.environ)  # CI: the same cases every run

# Fields a real file has, and the odd things a broken, hand-edited or hostile one may hold instead.
ODD_FIELDS = ["nan", "NaN", "inf", "-inf", "Infinity", "1e999", "-1e999", "1e308", "-1e308", "1e-320", "0x10",
              "1_000", "+1", "-0", ".5", "5.", "1e", "e1", "--1", "abc", "", "\x00", "\u0661\u0662", "\uff11",
              "1,5", "null", "\ufeff1", "١", "9" * 400]
number = st.one_of(st.integers(-10**6, 10**6).map(str),
                   st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.floats(-1e4, 1e4).map(lambda v: f"{v:.3f}"))
field = st.one_of(number, number, st.sampled_from(ODD_FIELDS), st.text(max_size=6))
separator = st.sampled_from([" ", "\t", "  ", " \t ", "\u2003", "\x0b", "\x1c"])
newline = st.sampled_from(["\n", "\r\n", "\r", "\n\n"])


@st.composite
def garbage_files(draw) -> str:
    """Lines of 0..6 arbitrary fields with mixed separators and newlines."""
    lines = draw(st.lists(st.lists(field, max_size=6), max_size=12))
    sep, nl = draw(separator), draw(newline)
    return nl.join(sep.join(fields) for fields in lines) + draw(st.sampled_from(["", nl]))


@st.composite
def plausible_files(draw) -> str:
    """Mostly well-formed recordings (ordered frames, a few pedestrians), with the odd twist."""
    step = draw(st.sampled_from([1, 6, 10, 0.5, 1e-9, 1e300]))
    n = draw(st.integers(1, 40))
    frames = sorted(draw(st.lists(st.integers(0, 30), min_size=n, max_size=n)))
    rows = []
    for f in frames:
        ped = draw(st.sampled_from(["1", "2", "3.5", "-1", "1e20"]))
        x, y = draw(st.floats(-1e6, 1e6)), draw(st.floats(-1e308, 1e308))
        rows.append(f"{f * step!r}\t{ped}\t{x!r}\t{y!r}")
    if draw(st.booleans()) and rows:  # one damaged line somewhere
        at = draw(st.integers(0, len(rows) - 1))
        rows[at] = draw(st.sampled_from(["", "1 2 3", "a b c d", "0 1 nan 2", "1 2 3 4 5", "-5 1 0 0"]))
    return "\n".join(rows) + "\n"


def _check(path: Path) -> None:
    try:
        rows = parse_rows(path)
        recording = read_recording(path)
    except DataFormatError as err:
        assert path.name in str(err)  # the message names the file (and, for a bad line, the line)
        return
    assert rows.ndim == 2 and rows.shape[1] == 4 and np.isfinite(rows).all()
    assert np.all(np.diff(rows[:, 0]) >= 0)
    assert isinstance(recording, Recording) and math.isfinite(recording.frame_step)
    assert sum(len(t.positions) for t in recording.tracks) <= len(rows)
    for track in recording.tracks:
        assert track.start_step >= 0
        assert track.positions.ndim == 2 and track.positions.shape[1] == 2 and np.isfinite(track.positions).all()


def _write(text: str, directory: str) -> Path:
    path = Path(directory) / "recording.txt"
    path.write_text(text, encoding="utf-8", newline="")  # newline="": the drawn line endings stay as drawn
    return path


@CI
@given(text=st.one_of(garbage_files(), plausible_files()))
def test_reader_parses_or_raises_data_format_error(text):
    with tempfile.TemporaryDirectory() as tmp:
        _check(_write(text, tmp))


@CI
@given(blob=st.binary(max_size=200))
def test_reader_on_arbitrary_bytes(blob):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "recording.txt"
        path.write_bytes(blob)
        _check(path)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_frame_span_that_overflows_the_step_grid(tmp_path):
    path = tmp_path / "recording.txt"
    path.write_text("0 1 0 0\n1e-300 1 0 0\n1e308 1 0 0\n1e308 2 0 0\n")  # frame step 1e-300, span 1e308
    _check(path)
