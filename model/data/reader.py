"""ETH/UCY reader: ``frame ped x y`` text files, tab- or space-separated.

A recording becomes a set of per-pedestrian tracks on a common step grid. ETH/UCY annotates every
10th video frame; the step between annotated frames is found per file (the most common positive
frame difference) so that other frame rates work too.

Gaps: a pedestrian missing from some annotated frames is split into separate tracks there, on
purpose; windows never bridge a gap. That is the only thing the reader skips.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class DataFormatError(ValueError):
    """A malformed data file; the message names the file and the line."""


@dataclass(frozen=True)
class Track:
    """One pedestrian over consecutive steps."""

    ped_id: float
    start_step: int  # step index of the first point on the recording's grid
    positions: np.ndarray  # (T, 2) meters, world frame


@dataclass(frozen=True)
class Recording:
    """All tracks of one file, on one step grid."""

    name: str
    tracks: tuple[Track, ...]
    frame_step: float  # video frames between consecutive steps


def parse_rows(path: Path) -> np.ndarray:
    """Parse a file into rows ``(N, 4)`` of frame, ped, x, y; raise DataFormatError on any defect."""
    try:
        return _parse_text(path)
    except UnicodeDecodeError as err:
        raise DataFormatError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from None


def _parse_text(path: Path) -> np.ndarray:
    rows: list[tuple[float, float, float, float]] = []
    last_frame = -np.inf
    with open(path, encoding="utf-8") as handle:
        for lineno, line in enumerate(handle, start=1):
            fields = line.split()
            if not fields:
                continue  # blank lines carry nothing
            if len(fields) != 4:
                raise DataFormatError(f"{path}:{lineno}: expected 4 columns (frame ped x y), got {len(fields)}")
            try:
                values = tuple(float(f) for f in fields)
            except ValueError:
                raise DataFormatError(f"{path}:{lineno}: not a number in {line.strip()!r}") from None
            if not all(np.isfinite(values)):
                raise DataFormatError(f"{path}:{lineno}: non-finite value in {line.strip()!r}")
            if values[0] < last_frame:
                raise DataFormatError(f"{path}:{lineno}: frame {values[0]:g} comes after frame {last_frame:g}")
            last_frame = values[0]
            rows.append(values)  # type: ignore[arg-type]
    if not rows:
        raise DataFormatError(f"{path}: no data rows")
    return np.asarray(rows, dtype=np.float64)


def frame_step_of(frames: np.ndarray) -> float:
    """The most common positive difference between the distinct frame numbers ``(N,)`` (1 for a single frame)."""
    diffs = np.diff(np.unique(frames))
    if diffs.size == 0:
        return 1.0
    values, counts = np.unique(diffs, return_counts=True)
    return float(values[np.argmax(counts)])


def _split_runs(steps: np.ndarray, positions: np.ndarray, ped: float) -> list[Track]:
    breaks = np.nonzero(np.diff(steps) != 1)[0] + 1
    tracks = []
    for idx in np.split(np.arange(steps.size), breaks):
        tracks.append(Track(ped_id=ped, start_step=int(steps[idx[0]]), positions=positions[idx]))
    return tracks


def rows_to_recording(rows: np.ndarray, name: str) -> Recording:
    """Group rows ``(N, 4)`` into per-pedestrian tracks of consecutive steps."""
    step = frame_step_of(rows[:, 0])
    steps_float = np.rint((rows[:, 0] - rows[:, 0].min()) / step)
    if not np.isfinite(steps_float).all() or steps_float.max() > 2 ** 40:
        raise DataFormatError(f"{name}: frame numbers span more than 2**40 steps of {step:g} (not a recording)")
    steps_all = steps_float.astype(np.int64)
    tracks: list[Track] = []
    for ped in np.unique(rows[:, 1]):
        sel = rows[:, 1] == ped
        steps, order = np.unique(steps_all[sel], return_index=True)  # a duplicate row keeps its first copy
        tracks.extend(_split_runs(steps, rows[sel][order, 2:4], float(ped)))
    return Recording(name=name, tracks=tuple(tracks), frame_step=step)


def read_recording(path: str | Path) -> Recording:
    """Read one ``frame ped x y`` file into a Recording."""
    path = Path(path)
    return rows_to_recording(parse_rows(path), path.name)
