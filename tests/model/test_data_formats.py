"""Readers of TrajNet ``frame id x y``, ``frame,id,x,y[,type]`` CSV with fps and timestamp CSV (model.data.formats):
real files written here, resampled to 0.4 s and checked against np.interp; malformed files name file and line."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.formats import read_frame_csv, read_timed, read_timestamp_csv, read_trajnet
from model.data.reader import DataFormatError, read_recording

DT = 0.4


def _write(path, text):
    path.write_text(text)
    return path


def _walk(rng, n):
    return np.cumsum(rng.normal(0.0, 0.05, (n, 2)), axis=0) + rng.uniform(-5, 5, 2)


def test_a_29_97_fps_csv_resamples_to_the_points_linear_interpolation_gives(tmp_path):
    rng = np.random.default_rng(0)
    fps, starts, lengths = 29.97, {"1": 0, "2": 50}, {"1": 300, "2": 200}
    walks = {i: _walk(rng, lengths[i]) for i in starts}
    lines = ["frame,id,x,y,type"] + [f"{starts[i] + k},{i},{float(x)!r},{float(y)!r},ped" for i in starts
                                     for k, (x, y) in enumerate(walks[i])]
    rec = read_frame_csv(_write(tmp_path / "rec.csv", "\n".join(lines) + "\n"), fps=fps)
    assert rec.frame_step == pytest.approx(fps * DT)
    assert [t.ped_id for t in rec.tracks] == [1.0, 2.0]
    for track, i in zip(rec.tracks, starts):
        seconds = (starts[i] + np.arange(lengths[i])) / fps  # the recording's first frame is 0
        grid = DT * np.arange(track.start_step, track.start_step + len(track.positions))
        assert grid[0] >= seconds[0] - 1e-9 and grid[0] - DT < seconds[0]  # the first grid time inside the track
        assert grid[-1] <= seconds[-1] + 1e-9 and grid[-1] + DT > seconds[-1]  # and the last
        expected = np.stack([np.interp(grid, seconds, walks[i][:, c]) for c in (0, 1)], -1)
        np.testing.assert_allclose(track.positions, expected, rtol=0, atol=1e-12)


def test_trajnet_with_frame_step_10_reads_as_0_4_s_steps_in_any_row_order(tmp_path):
    rng = np.random.default_rng(1)
    a, b = _walk(rng, 12), _walk(rng, 9)
    rows = [f"{(3 + k) * 10} 7 {x} {y}" for k, (x, y) in enumerate(a)]
    rows += [f"{(5 + k) * 10} 8 {x} {y}" for k, (x, y) in enumerate(b)][::-1]  # rows by id, one backwards
    rec = read_trajnet(_write(tmp_path / "chunks.txt", "\n".join(rows) + "\n"), frame_step=10)
    assert rec.frame_step == 10
    assert [(t.ped_id, t.start_step, len(t.positions)) for t in rec.tracks] == [(7.0, 0, 12), (8.0, 2, 9)]
    np.testing.assert_array_equal(rec.tracks[0].positions, a)  # on the grid already: exactly the rows
    np.testing.assert_array_equal(rec.tracks[1].positions, b)
    # Annotated every 5 frames (0.2 s) with the same frame step: every other row is a 0.4 s step.
    fine = _walk(rng, 21)
    rows = [f"{k * 5}\t1\t{x}\t{y}" for k, (x, y) in enumerate(fine)]
    rec = read_trajnet(_write(tmp_path / "fine.txt", "\n".join(rows) + "\n"), frame_step=10)
    np.testing.assert_array_equal(rec.tracks[0].positions, fine[::2])


def test_trajnet_reads_an_eth_ucy_file_as_the_eth_ucy_reader_does(tmp_path):
    rng = np.random.default_rng(2)
    rows = [f"{780 + 10 * f}\t{float(p)}\t{x:.2f}\t{y:.2f}" for f in range(30) for p in (1, 2, 3)
            if not (p == 2 and f == 14) for x, y in [rng.uniform(-9, 9, 2)]]  # ped 2 misses a frame: two tracks
    path = _write(tmp_path / "eth_like.txt", "\n".join(rows) + "\n")
    ours, theirs = read_trajnet(path, frame_step=None), read_recording(path)
    assert ours.frame_step == theirs.frame_step == 10
    key = lambda r: sorted((t.ped_id, t.start_step, t.positions.tobytes()) for t in r.tracks)  # noqa: E731
    assert key(ours) == key(theirs) and len(ours.tracks) == 4


def test_timestamp_csv_one_person_per_file_and_short_gaps_bridged(tmp_path):
    rng = np.random.default_rng(3)
    times = np.round(np.arange(0, 8.0, 0.02), 2)
    times = times[(times < 3.0) | (times > 3.1)]  # a 0.12 s dropout: shorter than a step, interpolated over
    walk = _walk(rng, times.size)
    lines = [",timestamp,x,y"] + [f"{i},{t},{x},{y}" for i, (t, (x, y)) in enumerate(zip(times, walk))]
    rec = read_timestamp_csv(_write(tmp_path / "193_2.csv", "\n".join(lines) + "\n"))
    (track,) = rec.tracks
    grid = DT * np.arange(len(track.positions))
    assert track.start_step == 0 and grid[-1] == pytest.approx(7.6)
    expected = np.stack([np.interp(grid, times, walk[:, c]) for c in (0, 1)], -1)
    np.testing.assert_allclose(track.positions, expected, rtol=0, atol=1e-12)


def test_a_missed_detection_longer_than_a_step_splits_the_track(tmp_path):
    lines = ["timestamp,id,x,y"] + [f"{t / 10},a,{t},0" for t in range(0, 40) if not 15 <= t <= 22]
    rec = read_timestamp_csv(_write(tmp_path / "gap.csv", "\n".join(lines) + "\n"))
    assert [(t.start_step, len(t.positions)) for t in rec.tracks] == [(0, 4), (6, 4)]  # 0.7 s missed: cut
    assert [t.ped_id for t in rec.tracks] == [0.0, 0.0]  # a text id gets its order of appearance


def test_files_of_one_recording_share_its_clock_and_keep_their_tracks_apart(tmp_path):
    one = _write(tmp_path / "p1.csv", "frame,id,x,y,type\n" + "".join(f"{f},1,{f},0,ped\n" for f in range(0, 60)))
    two = _write(tmp_path / "p2.csv", "frame,id,x,y,type\n" + "".join(f"{f},1,0,{f},ped\n" for f in range(24, 90)))
    rec = read_frame_csv([one, two], fps=30.0)
    assert [(t.start_step, len(t.positions)) for t in rec.tracks] == [(0, 5), (2, 6)]  # 12 frames a step
    np.testing.assert_allclose(rec.tracks[1].positions[:, 1], 24 + 12 * np.arange(6))
    headerless = read_timed(_write(tmp_path / "plain.csv", "0,3,1.0,2.0\n12,3,1.5,2.0\n"), "csv", fps=30.0)
    assert headerless.resample().tracks[0].positions.tolist() == [[1.0, 2.0], [1.5, 2.0]]


@pytest.mark.parametrize("fmt, text, needle", [
    ("trajnet", "0 1 1.0 2.0\n10 1 1.0\n", ":2: expected 4 columns"),
    ("trajnet", "0 1 1.0 2.0\n10 1 abc 2.0\n", ":2: not a number"),
    ("trajnet", "0 1 inf 2.0\n", ":1: non-finite"),
    ("csv", "frame,id,x,y\n0,1,1.0,2.0\n12,1,2.0\n", ":3: expected 4 columns"),
    ("csv", "frame,id,x,y\n0,1,1.0,2.0\n\n12,1,x,2.0\n", ":4: not a number"),
    ("csv", "frame,ped,x,y\n0,1,1.0,2.0\n", ":1: the header 'frame,ped,x,y' lacks id"),
    ("csv", "0,1,1.0,2.0\n12,,1.0,2.0\n", ":2: empty id"),
    ("timestamp", ",t,x,y\n0,0.0,1.0,2.0\n", ":1: the header ',t,x,y' lacks timestamp"),
    ("timestamp", ",timestamp,x,y\n0,0.0,1.0,2.0\n1,0.02,1.0,2.0,9\n", ":3: expected 4 columns"),
    ("timestamp", ",timestamp,x,y\n", "no data rows"),
    ("timestamp", "", "no data rows"),
])
def test_malformed_files_are_rejected_naming_the_file_and_the_line(tmp_path, fmt, text, needle):
    path = _write(tmp_path / "bad_input.txt", text)
    with pytest.raises(DataFormatError) as err:
        read_timed(path, fmt, fps=30.0)
    assert str(err.value).startswith(str(path)) and needle in str(err.value)


def test_bad_arguments_and_unreadable_files_are_clear_errors(tmp_path):
    path = _write(tmp_path / "ok.csv", "0,1,1.0,2.0\n")
    with pytest.raises(ValueError, match="fps must be a number > 0"):
        read_timed(path, "csv")
    with pytest.raises(ValueError, match="unknown format"):
        read_timed(path, "parquet")
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(DataFormatError, match="binary.csv: not UTF-8"):
        read_timed(tmp_path / "binary.csv", "csv", fps=30.0)
    with pytest.raises(DataFormatError, match="missing.csv: cannot read"):
        read_timed(tmp_path / "missing.csv", "csv", fps=30.0)
