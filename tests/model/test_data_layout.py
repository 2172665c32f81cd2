"""``reachcast data eth-ucy``: the leave-one-scene-out layout built from the unique raw files in data/eth_ucy/raw."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from model.cli.data import add_data_parser
from model.data.layout import DEFAULT_RAW_DIR, REPO_DATA, TEST_RECORDINGS, build_layout, recording_of
from model.data.splits import SCENES, split_files

SHARED_LAYOUT = REPO_DATA.parent.parent / "shared" / "data" / "eth_ucy"  # the upstream layout beside a checkout


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eth_ucy")
    parser = argparse.ArgumentParser()
    add_data_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["data", "eth-ucy", "--out", str(out)])
    assert args.func(args) == 0
    return out


def _txt_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.glob("*/*/*.txt"))}


def test_layout_equals_the_upstream_layout_byte_for_byte(built):
    if not SHARED_LAYOUT.is_dir():
        pytest.skip(f"no upstream layout at {SHARED_LAYOUT} to compare with")
    ours, upstream = _txt_files(built), _txt_files(SHARED_LAYOUT)
    assert sorted(ours) == sorted(upstream)
    assert [name for name in ours if ours[name] != upstream[name]] == []


def test_every_test_split_is_its_scenes_recordings_and_never_in_its_train_or_val(built):
    for scene in SCENES:
        test = {recording_of(p.name) for p in split_files(built, scene, "test")}
        assert test == set(TEST_RECORDINGS[scene])
        for split in ("train", "val"):
            parts = [p.name for p in split_files(built, scene, split)]
            assert parts and all(name.endswith(f"_{split}.txt") for name in parts)
            assert not test & {recording_of(name) for name in parts}, (scene, split)
            # every recording that is not held out is trained on
            assert {recording_of(n) for n in parts} == {recording_of(p.name) for p in DEFAULT_RAW_DIR.glob("*.txt")
                                                        } - test
    assert (built / "SOURCE.md").is_file()


def test_refuses_a_split_folder_with_other_files_and_a_missing_raw_folder(tmp_path):
    (tmp_path / "eth" / "train").mkdir(parents=True)
    (tmp_path / "eth" / "train" / "mine.txt").write_text("0 1 0 0\n")
    with pytest.raises(ValueError, match="mine.txt"):
        build_layout(tmp_path)
    with pytest.raises(FileNotFoundError, match="--raw-dir"):
        build_layout(tmp_path / "out", tmp_path / "no_raw")
