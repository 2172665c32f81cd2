import numpy as np
import pytest

from model.config import DataConfig
from model.data.reader import DataFormatError, read_recording
from model.data.splits import load_split, split_files
from model.data.synthetic import synthetic_recordings, write_recording
from model.data.windows import make_windows


def _write(path, text):
    path.write_text(text)
    return path


def test_reader_tab_and_space_separated_agree(tmp_path):
    rec = synthetic_recordings(3, n_recordings=1, walkers=3, steps=30)[0]
    write_recording(rec, tmp_path / "tab.txt", sep="\t")
    write_recording(rec, tmp_path / "space.txt", sep="  ")
    a, b = read_recording(tmp_path / "tab.txt"), read_recording(tmp_path / "space.txt")
    assert len(a.tracks) == len(b.tracks) == 3
    for ta, tb, orig in zip(a.tracks, b.tracks, rec.tracks):
        np.testing.assert_allclose(ta.positions, tb.positions)
        np.testing.assert_allclose(ta.positions, orig.positions, atol=1e-4)
    assert a.frame_step == 10


@pytest.mark.parametrize("text, needle", [
    ("0\t1\t1.0\t2.0\n10\t1\t1.0\n", ":2: expected 4 columns"),
    ("0\t1\t1.0\t2.0\n10\t1\tabc\t2.0\n", ":2: not a number"),
    ("10\t1\t1.0\t2.0\n0\t1\t1.0\t2.0\n", ":2: frame 0 comes after frame 10"),
    ("0\t1\tnan\t2.0\n", ":1: non-finite"),
    ("", "no data rows"),
])
def test_reader_rejects_malformed_files_naming_file_and_line(tmp_path, text, needle):
    path = _write(tmp_path / "bad.txt", text)
    with pytest.raises(DataFormatError) as err:
        read_recording(path)
    assert "bad.txt" in str(err.value) and needle in str(err.value)


def test_gaps_split_tracks_and_windows_never_bridge_them(tmp_path):
    rows = [f"{f * 10}\t1\t{f * 0.4:.2f}\t0.0" for f in range(25) if f != 12]
    rec = read_recording(_write(tmp_path / "gap.txt", "\n".join(rows) + "\n"))
    assert [len(t.positions) for t in rec.tracks] == [12, 12]
    w = make_windows([rec], DataConfig(obs_steps=4, future_steps=4, min_future_steps=4))
    steps = np.diff(np.concatenate([w.history, w.future], 1)[..., 0], axis=1)
    np.testing.assert_allclose(steps, 0.4, atol=1e-6)  # no window spans the missing frame
    assert len(w) == 2 * (12 - 8 + 1)


def test_windows_shapes_variable_future_and_past_only_context():
    recs = synthetic_recordings(0, n_recordings=1, walkers=4, steps=40)
    cfg = DataConfig(obs_steps=8, future_steps=24, min_future_steps=12)
    w = make_windows(recs, cfg)
    assert w.history.shape[1:] == (8, 2) and w.future.shape[1:] == (24, 2)
    assert w.future_len.min() == 12 and w.future_len.max() == 24
    assert np.isnan(w.future[w.future_len < 24, -1]).all()
    # Context at a step depends only on that step: moving a pedestrian later changes nothing earlier.
    moved = [synthetic_recordings(0, n_recordings=1, walkers=4, steps=40)[0]]
    moved[0].tracks[1].positions[20:] += 1.0
    w2 = make_windows(moved, cfg)
    np.testing.assert_allclose(w.context[0, :20], w2.context[0, :20])


def test_synthetic_generator_is_seeded():
    a, b, c = synthetic_recordings(5), synthetic_recordings(5), synthetic_recordings(6)
    np.testing.assert_array_equal(a[0].tracks[0].positions, b[0].tracks[0].positions)
    assert not np.allclose(a[0].tracks[0].positions, c[0].tracks[0].positions)


def test_splits_from_folder_layout(tmp_path):
    for scene in ("eth", "hotel"):
        for split in ("train", "val", "test"):
            (tmp_path / scene / split).mkdir(parents=True)
            write_recording(synthetic_recordings(1, 1, 2, 30)[0], tmp_path / scene / split / f"{scene}_{split}.txt")
    write_recording(synthetic_recordings(1, 1, 2, 30)[0], tmp_path / "hotel" / "train" / "eth_train.txt")
    names = [p.name for p in split_files(tmp_path, "hotel", "train")]
    assert names == ["eth_train.txt", "hotel_train.txt"]
    assert len(load_split(tmp_path, "eth", "test")) == 1
    with pytest.raises(ValueError):
        split_files(tmp_path, "nowhere", "train")
    with pytest.raises(FileNotFoundError):
        split_files(tmp_path / "missing", "eth", "train")
