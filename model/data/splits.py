"""Leave-one-scene-out splits taken from the folder layout ``<data_dir>/<scene>/<split>/*.txt``."""

from __future__ import annotations

from pathlib import Path

from model.data.reader import Recording, read_recording

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")


def split_files(data_dir: str | Path, scene: str, split: str) -> list[Path]:
    """The files of one split; ``scene="all"`` takes the union over the scenes, one copy per file name.

    The upstream layout copies the same ``*_train.txt`` into several scene folders byte for byte, so
    the union is taken by file name.
    """
    data_dir = Path(data_dir)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    scenes = SCENES if scene == "all" else (scene,)
    if scene != "all" and scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; expected 'all' or one of {SCENES}")
    files: dict[str, Path] = {}
    for name in scenes:
        folder = data_dir / name / split
        if not folder.is_dir():
            raise FileNotFoundError(f"missing data folder {folder} (expected <data-dir>/<scene>/<split>/)")
        for path in sorted(folder.glob("*.txt")):
            files.setdefault(path.name, path)
    if not files:
        raise FileNotFoundError(f"no .txt files for scene={scene!r} split={split!r} under {data_dir}")
    return [files[k] for k in sorted(files)]


def load_split(data_dir: str | Path, scene: str, split: str) -> list[Recording]:
    """Read every recording of one split."""
    return [read_recording(path) for path in split_files(data_dir, scene, split)]
