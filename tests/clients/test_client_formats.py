"""``reachcast-client`` on the recording formats people have (clients.recording): CSV ``frame,id,x,y[,type]`` with
``--fps``, TrajNet ``frame id x y``, and CSV with a timestamp column (one person a file); read here, then sent to a
live server."""

from __future__ import annotations

import json

import pytest

from clients.cli import main as client_main
from clients.cli import read_csv
from clients.recording import read_recording
from service.settings import Settings
from tests.live_server import LiveServer

KEY = "key"


def _citr(tmp_path, frames=120):
    """One pedestrian of a CITR recording: header, a type column, 29.97 fps frame numbers."""
    rows = [f"{100 + f},3,{1.3 * f / 29.97:.4f},{0.02 * f / 29.97:.4f},ped" for f in range(frames)]
    path = tmp_path / "p3.csv"
    path.write_text("frame,id,x,y,type\n" + "\n".join(rows) + "\n")
    return path


def _vru(tmp_path, seconds=4.0):
    """A VRU track: a row number, seconds from the track's start, metres; 50 Hz; no id column."""
    rows = [f"{k},{k * 0.02:.2f},{1.2 * k * 0.02:.4f},-0.5" for k in range(int(seconds * 50))]
    path = tmp_path / "193_2.csv"
    path.write_text(",timestamp,x,y\n" + "\n".join(rows) + "\n")
    return path


def test_the_three_formats_read_into_rows(tmp_path):
    citr = read_recording(_citr(tmp_path).read_text())
    assert not citr.seconds and citr.rows[0].frame == 100 and citr.rows[0].id == "3"
    vru = read_recording(_vru(tmp_path).read_text(), default_id="193_2")
    assert vru.seconds and vru.rows[1].frame == pytest.approx(0.02) and {r.id for r in vru.rows} == {"193_2"}
    trajnet = read_recording("0 1 -18.56 -3.86\n10 1 -18.06 -3.86\n0 2 1.0 2.0\n")
    assert [(r.frame, r.id) for r in trajnet.rows] == [(0, "1"), (10, "1"), (0, "2")]
    reordered = read_recording("id,y,frame,x,extra\n7,2.5,12,1.5,z\n")
    assert reordered.rows[0] == type(reordered.rows[0])(12.0, "7", 1.5, 2.5)


@pytest.mark.parametrize("text, needle", [
    ("frame,id,x,y,type\n0,1,0,0,ped\n12,1,0,0\n", "line 3: expected 5 fields"),
    (",timestamp,x,y\n0,0.0,1,1\n1,0.02,zz,1\n", "line 3: timestamp, x and y must be numbers"),
    ("0,1,0,0\n12,,0,0\n", "line 2: empty id"),
    ("0 1 0 0\n10 1 0 0 0 0\n", "line 2: expected 4 or 5 fields"),
])
def test_malformed_rows_name_their_line(text, needle):
    with pytest.raises(ValueError, match=needle):
        read_recording(text)


def test_timestamped_files_send_seconds_and_frame_files_their_frames_over_fps(tmp_path):
    (vru,) = read_csv(_vru(tmp_path).read_text(), None, default_id="193_2")
    assert vru["id"] == "193_2" and vru["timestamps"][:2] == pytest.approx([0.0, 0.02])
    (citr,) = read_csv(_citr(tmp_path).read_text(), 1 / 29.97)
    assert citr["timestamps"][0] == pytest.approx(100 / 29.97) and len(citr["history"]) == 120


@pytest.fixture(scope="module")
def live(tiny_checkpoint):
    with LiveServer(Settings(checkpoint=str(tiny_checkpoint), api_key=KEY, max_wait_ms=5)) as server:
        yield server


@pytest.mark.parametrize("make, extra", [(_vru, []), (_citr, ["--fps", "29.97"])])
def test_forecast_takes_a_timestamped_file_and_a_frame_csv_with_fps(live, tmp_path, make, extra):
    out = tmp_path / "out.json"
    argv = ["forecast", "--url", live.url, "--input", str(make(tmp_path)), "--out", str(out), "--api-key", KEY,
            "--num-samples", "2", "--seed", "1", *extra]
    assert client_main(argv) == 0
    (forecast,) = json.loads(out.read_text())["forecasts"]
    assert forecast["id"] in ("193_2", "3") and len(forecast["trajectories"]) == 2


def test_replay_reads_timestamps_as_seconds_and_asks_a_frame_file_for_its_rate(live, tmp_path, capsys):
    argv = ["replay", "--url", live.url, "--input", str(_vru(tmp_path, seconds=2.0)), "--speed", "4",
            "--api-key", KEY, "--num-samples", "2", "--seed", "2"]
    assert client_main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["frames"] == 100 and summary["errors"] == 0 and summary["forecasts"] >= 1
    argv = ["replay", "--url", live.url, "--input", str(_citr(tmp_path)), "--api-key", KEY]
    assert client_main(argv) == 2
    assert "give their rate with --fps" in capsys.readouterr().err
