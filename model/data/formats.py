"""Readers for the trajectory formats people have, resampled onto the model's step grid (dt) by linear interpolation.

Three formats (``FORMATS``), each giving the project's ``Recording`` / ``Track`` (``model.data.reader``):

- ``trajnet``: whitespace-separated ``frame id x y`` (TrajNet, ETH/UCY), with a frame step: the frame numbers
  per dt (10 for ETH/UCY and TrajNet at 0.4 s; omitted, the most common frame difference is taken as one step);
- ``csv``: ``frame,id,x,y[,type]`` with ``fps`` (the frame numbers per second); a header line, when present,
  names the columns (any order, other columns ignored; ``type`` is read as text and not used);
- ``timestamp``: CSV whose header names a ``timestamp`` column (seconds), ``x``, ``y`` and optionally ``id``
  (VRU: ``,timestamp,x,y``, one person per file); other columns, such as a row number, are ignored.

Positions are metres. Rows may come in any order; a repeated (id, time) keeps its first row. Several files can make
one recording when they share a clock (CITR: one file per pedestrian of a recording); their tracks never merge.
A malformed file raises ``DataFormatError`` naming the file and the line.

Resampling: each track is cut where two of its samples are farther apart than one step and more than 1.5 times the
recording's usual sample interval (a missed detection is never bridged by a made-up walk), then every grid time
``origin + k`` (in steps) inside a piece gets the linear interpolation of its samples (``np.interp``). Times are
counted in steps from the recording's first row, so data already at dt (ETH/UCY) lands on the grid unchanged.

Why not NVlabs ``trajdata``: its loaders and resampling do not serve here. Its resampling only interpolates to a
dt that divides the data's dt by an integer (``interpolate_scene_dt`` raises otherwise, and subsampling is not
implemented), so neither 29.97 fps (CITR: 11.988 frames a step) nor 50 Hz (VRU) reaches 0.4 s. It has no TrajNet
or timestamp reader, and its ETH/UCY loader expects eight whole recordings split by frame index, not the
Trajectron++ part files. And it is a large install that cannot live in this environment: it requires pandas,
pyarrow, zarr, kornia, geopandas, opencv, bokeh, seaborn and matplotlib, and pins ``protobuf==3.19.4`` against the
``protobuf>=7`` the gRPC service needs. What is needed here is about a hundred lines of numpy.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.data.reader import DataFormatError, Recording, Track, frame_step_of

FORMATS = ("trajnet", "csv", "timestamp")
COLUMNS = {"trajnet": ("frame", "id", "x", "y"), "csv": ("frame", "id", "x", "y"), "timestamp": ("timestamp", "x", "y")}
GAP_FACTOR = 1.5  # samples farther apart than this many usual intervals (and one step) are a gap
EPS = 1e-9  # steps: grid times this close to a piece's ends are inside it
NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")  # a decimal number, as a CSV row's frame is


@dataclass(frozen=True)
class TimedTrack:
    """One pedestrian's samples without a gap, at their own times."""

    ped_id: float
    steps: np.ndarray  # (T,) time in model steps since the recording's first row, strictly increasing
    positions: np.ndarray  # (T, 2) metres


@dataclass(frozen=True)
class TimedRecording:
    """The tracks of one recording as read, before resampling."""

    name: str
    tracks: tuple[TimedTrack, ...]
    frame_step: float  # units of the files' time column per model step

    def resample(self, origin: float = 0.0) -> Recording:
        """The tracks on the grid ``origin + k`` steps (k >= 0); a piece with no grid time inside is left out."""
        tracks = []
        for t in self.tracks:
            first = max(0, math.ceil(t.steps[0] - origin - EPS))
            last = math.floor(t.steps[-1] - origin + EPS)
            if last >= first:
                grid = origin + np.arange(first, last + 1)
                tracks.append(Track(t.ped_id, first, interpolate(t, grid)))
        return Recording(name=self.name, tracks=tuple(tracks), frame_step=self.frame_step)


def interpolate(track: TimedTrack, steps: np.ndarray) -> np.ndarray:
    """Positions (S, 2) of the track at ``steps`` (S,), linearly interpolated (held at its ends)."""
    return np.stack([np.interp(steps, track.steps, track.positions[:, c]) for c in (0, 1)], axis=-1)


@dataclass
class _Rows:
    times: list[float]
    keys: list[tuple[int, str]]  # (file index, id as written): tracks of different files never merge
    xy: list[tuple[float, float]]


def read_timed(paths: str | Path | list, fmt: str, *, dt: float = 0.4, fps: float | None = None,
               frame_step: float | None = None, name: str | None = None) -> TimedRecording:
    """One recording from one file or several that share a clock; see the module docstring for ``fmt``.

    ``fps`` is required for ``csv``; ``frame_step`` (``trajnet``) defaults to the most common frame difference.
    Raises DataFormatError (a malformed file, naming it and the line) or ValueError (bad arguments).
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; expected one of {FORMATS}")
    paths = [Path(p) for p in (paths if isinstance(paths, list | tuple) else [paths])]
    if not paths:
        raise ValueError("no files to read")
    rows = _Rows([], [], [])
    for index, path in enumerate(paths):
        _parse_file(path, index, fmt, rows)
    times = np.asarray(rows.times)
    per_step = _units_per_step(fmt, times, dt, fps, frame_step)
    steps = (times - times.min()) / per_step
    label = name or (paths[0].name if len(paths) == 1 else paths[0].parent.name)
    return TimedRecording(label, _tracks(steps, rows), per_step)


def read_trajnet(path: str | Path, frame_step: float | None = 10.0, dt: float = 0.4) -> Recording:
    """A whitespace ``frame id x y`` file on the dt grid; ``frame_step`` frame numbers make one step."""
    return read_timed(path, "trajnet", dt=dt, frame_step=frame_step).resample()


def read_frame_csv(paths: str | Path | list, fps: float, dt: float = 0.4) -> Recording:
    """``frame,id,x,y[,type]`` file(s) of one recording at ``fps`` frames a second, on the dt grid."""
    return read_timed(paths, "csv", dt=dt, fps=fps).resample()


def read_timestamp_csv(paths: str | Path | list, dt: float = 0.4) -> Recording:
    """CSV file(s) with ``timestamp`` (seconds), ``x``, ``y`` [and ``id``] columns, on the dt grid."""
    return read_timed(paths, "timestamp", dt=dt).resample()


def _units_per_step(fmt: str, times: np.ndarray, dt: float, fps: float | None, frame_step: float | None) -> float:
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a number > 0, got {dt}")
    if fmt == "csv":
        if fps is None or not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"a frame,id,x,y CSV needs its frame rate: fps must be a number > 0, got {fps}")
        return fps * dt
    if fmt == "trajnet":
        step = frame_step_of(times) if frame_step is None else frame_step
        if not (math.isfinite(step) and step > 0):
            raise ValueError(f"frame_step must be a number > 0, got {step}")
        return step
    return dt  # timestamps are seconds


def _tracks(steps: np.ndarray, rows: _Rows) -> tuple[TimedTrack, ...]:
    """Per (file, id): samples sorted in time, a repeated time dropped, cut at gaps."""
    xy = np.asarray(rows.xy)
    by_key: dict[tuple[int, str], list[int]] = {}
    for i, key in enumerate(rows.keys):
        by_key.setdefault(key, []).append(i)
    pieces = []
    for key, idx in by_key.items():
        idx = np.asarray(idx)
        idx = idx[np.argsort(steps[idx], kind="stable")]
        keep = np.concatenate([[True], np.diff(steps[idx]) > 0])  # a repeated time keeps its first row
        pieces.append((key, steps[idx[keep]], xy[idx[keep]]))
    diffs = np.concatenate([np.diff(s) for _, s, _ in pieces])
    max_gap = max(1.0, GAP_FACTOR * float(np.median(diffs))) if diffs.size else 1.0
    ids = _numeric_ids([key for key, _, _ in pieces])
    out = []
    for (key, s, p) in pieces:
        for part in np.split(np.arange(s.size), np.nonzero(np.diff(s) > max_gap + EPS)[0] + 1):
            out.append(TimedTrack(ids[key], s[part], p[part]))
    return tuple(out)


def _numeric_ids(keys: list[tuple[int, str]]) -> dict[tuple[int, str], float]:
    """An id's number as written, or, for ids that are not numbers, its order of first appearance."""
    out = {}
    for order, key in enumerate(keys):
        try:
            out[key] = float(key[1]) if math.isfinite(float(key[1])) else float(order)
        except ValueError:
            out[key] = float(order)
    return out


def _parse_file(path: Path, index: int, fmt: str, rows: _Rows) -> None:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise DataFormatError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    except OSError as err:
        raise DataFormatError(f"{path}: cannot read ({err.strerror or err})") from None
    layout, count = None, len(rows.times)
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split() if fmt == "trajnet" else [f.strip() for f in line.split(",")]
        if not line.strip() or fields[0].startswith("#"):
            continue  # blank lines and comments carry nothing
        if layout is None:
            layout = _layout(path, lineno, fmt, fields)
            if layout.header:
                continue
        _parse_row(f"{path}:{lineno}", line.strip(), fields, layout, index, rows)
    if len(rows.times) == count:
        raise DataFormatError(f"{path}: no data rows")


@dataclass(frozen=True)
class _Layout:
    """Where a file's columns are: from its header line, or by position."""

    index: dict[str, int]  # column name -> position (the time column, x, y and id where there is one)
    widths: tuple[int, ...]  # the field counts a row may have
    header: bool  # the first line was the header
    time: str  # the time column's name


def _layout(path: Path, lineno: int, fmt: str, fields: list[str]) -> _Layout:
    need = COLUMNS[fmt]
    if fmt == "trajnet":
        return _Layout({n: i for i, n in enumerate(need)}, (4,), False, "frame")
    if fmt == "csv" and NUMBER.fullmatch(fields[0]):  # no header: the first line is already a row
        return _Layout({n: i for i, n in enumerate(need)}, (4, 5), False, "frame")  # frame,id,x,y[,type]
    names = [f.lower() for f in fields]
    missing = [n for n in need if n not in names]
    if missing:
        want = "frame,id,x,y[,type]" if fmt == "csv" else "timestamp,x,y[,id]"
        raise DataFormatError(f"{path}:{lineno}: the header {','.join(fields)!r} lacks {', '.join(missing)} "
                              f"(expected the columns {want})")
    named = need + (("id",) if fmt == "timestamp" and "id" in names else ())
    return _Layout({n: names.index(n) for n in named}, (len(fields),), True, need[0])


def _parse_row(where: str, line: str, fields: list[str], layout: _Layout, index: int, rows: _Rows) -> None:
    """Append one data row; ``where`` is ``file:line`` for the error messages."""
    if len(fields) not in layout.widths:
        want = " or ".join(map(str, layout.widths))
        raise DataFormatError(f"{where}: expected {want} columns ({', '.join(layout.index)}), got {len(fields)}")
    try:
        t, x, y = (float(fields[layout.index[n]]) for n in (layout.time, "x", "y"))
    except ValueError:
        raise DataFormatError(f"{where}: not a number in {line!r}") from None
    if not all(map(math.isfinite, (t, x, y))):
        raise DataFormatError(f"{where}: non-finite value in {line!r}")
    ped = fields[layout.index["id"]] if "id" in layout.index else ""
    if "id" in layout.index and not ped:
        raise DataFormatError(f"{where}: empty id")
    rows.times.append(t)
    rows.keys.append((index, ped.removesuffix(".0")))  # ETH/UCY writes ids as floats
    rows.xy.append((x, y))


