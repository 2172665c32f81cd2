"""Tracker recordings read into frames, in the formats people have (pure python: clients import no model code):

- ``frame,id,x,y[,type]`` CSV (CITR and most trackers; ``type`` is ignored), or the same fields separated by
  whitespace (TrajNet and the ETH/UCY text files, whose ids are written as floats); the time column is a frame
  number, turned into seconds by the caller's frame rate;
- CSV whose header names a ``timestamp`` column, in seconds (VRU: ``,timestamp,x,y``, one person a file; without
  an ``id`` column every row is one agent).

A header line, when there is one, names the columns (any order; other columns are ignored); a header that names
neither a frame nor a timestamp column is skipped and the fields are read by position. The service resamples
timestamped histories to the model's dt, so the client never interpolates.
"""

from __future__ import annotations

from dataclasses import dataclass

POSITIONAL = {"frame": 0, "id": 1, "x": 2, "y": 3}  # frame,id,x,y[,type]


@dataclass(frozen=True)
class Row:
    frame: float  # the time column: a frame number, or seconds in a timestamped file
    id: str
    x: float
    y: float


@dataclass(frozen=True)
class Recording:
    rows: list[Row]  # in file order
    seconds: bool  # the time column is a timestamp in seconds (else a frame number)


def _split(line: str) -> list[str]:
    return [f.strip() for f in line.split(",")] if "," in line else line.split()


def _header(fields: list[str]) -> tuple[dict[str, int], bool] | None:
    """Column positions and whether time is in seconds, from a header line that names them; None otherwise."""
    names = [f.lower() for f in fields]
    time = "timestamp" if "timestamp" in names else "frame" if "frame" in names else None
    if time is None or "x" not in names or "y" not in names:
        return None
    wanted = (time, "x", "y") + (("id",) if "id" in names else ())
    index = {("frame" if n == time else n): names.index(n) for n in wanted}
    return index, time == "timestamp"


def read_recording(text: str, default_id: str = "1") -> Recording:
    """Every row, in file order; ``default_id`` is the id of a file without an id column.

    Raises ``ValueError`` naming the line of a malformed row.
    """
    rows: list[Row] = []
    columns, widths, seconds, first = POSITIONAL, (4, 5), False, True
    for lineno, line in enumerate(text.splitlines(), 1):
        fields = _split(line)
        if not fields or fields[0].startswith("#"):
            continue
        if first:
            first = False
            if not all(_is_number(f) for f in (fields[0], *fields[2:4])):
                header = _header(fields)
                if header is not None:
                    (columns, seconds), widths = header, (len(fields),)
                continue  # the header line
        if len(fields) not in widths:
            want = " or ".join(map(str, widths))
            raise ValueError(f"line {lineno}: expected {want} fields ({','.join(columns)}), got {len(fields)}")
        try:
            frame, x, y = (float(fields[columns[n]]) for n in ("frame", "x", "y"))
        except ValueError:
            raise ValueError(f"line {lineno}: {'timestamp' if seconds else 'frame'}, x and y must be numbers") \
                from None
        agent = fields[columns["id"]].removesuffix(".0") if "id" in columns else default_id  # ETH/UCY: float ids
        if not agent:
            raise ValueError(f"line {lineno}: empty id")
        rows.append(Row(frame, agent, x, y))
    return Recording(rows, seconds)


def read_rows(text: str) -> list[Row]:
    """``read_recording(text).rows``."""
    return read_recording(text).rows


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def frames(rows: list[Row]) -> list[tuple[float, dict[str, tuple[float, float]]]]:
    """``(frame number, {id: (x, y)})`` in increasing frame order; a repeated id in a frame keeps its last row."""
    by_frame: dict[float, dict[str, tuple[float, float]]] = {}
    for r in rows:
        by_frame.setdefault(r.frame, {})[r.id] = (r.x, r.y)
    return sorted(by_frame.items())


def tracks(rows: list[Row]) -> dict[str, list[Row]]:
    """Each id's rows sorted by frame, ids in order of first appearance."""
    out: dict[str, list[Row]] = {}
    for r in rows:
        out.setdefault(r.id, []).append(r)
    for track in out.values():
        track.sort(key=lambda r: r.frame)
    return out


def last_frame_tracks(rows: list[Row]) -> dict[str, list[Row]]:
    """The tracks of the ids present in the recording's last frame, up to that frame."""
    if not rows:
        return {}
    last = max(r.frame for r in rows)
    present = {r.id for r in rows if r.frame == last}
    return {i: track for i, track in tracks(rows).items() if i in present}
