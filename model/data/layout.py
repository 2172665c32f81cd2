"""ETH/UCY's leave-one-scene-out layout, built from the unique raw files that ship in ``data/eth_ucy/raw``.

The upstream layout (Trajectron++'s ``<scene>/<split>/*.txt``, the Social-GAN splits) copies the same files into
several scene folders; the repository keeps each file once. A recording is named by its file stem without
``_train`` / ``_val``. Every recording has a ``<rec>_train.txt`` and a ``<rec>_val.txt`` part; the recordings
that are some scene's test set also have the whole recording as ``<rec>.txt``. For a scene S:

- ``S/test``: the whole files of S's recordings (``TEST_RECORDINGS``);
- ``S/train`` and ``S/val``: the ``_train`` / ``_val`` parts of every other recording (the two UCY recordings that
  are no scene's test set, ``crowds_zara03`` and ``uni_examples``, are in every scene's train and val).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from model.data.splits import SCENES, SPLITS

REPO_DATA = Path(__file__).resolve().parents[2] / "data"  # a source checkout's data/; absent in a wheel install
DEFAULT_RAW_DIR = REPO_DATA / "eth_ucy" / "raw"
TEST_RECORDINGS: dict[str, tuple[str, ...]] = {
    "eth": ("biwi_eth",), "hotel": ("biwi_hotel",), "univ": ("students001", "students003"),
    "zara1": ("crowds_zara01",), "zara2": ("crowds_zara02",),
}
PARTS = ("train", "val")


def recording_of(file_name: str) -> str:
    """The recording a file holds: ``biwi_hotel_train.txt`` and ``biwi_hotel.txt`` -> ``biwi_hotel``."""
    stem = file_name.removesuffix(".txt")
    for part in PARTS:
        stem = stem.removesuffix(f"_{part}")
    return stem


def layout_files(raw_dir: str | Path = DEFAULT_RAW_DIR) -> dict[tuple[str, str], list[Path]]:
    """``(scene, split) -> raw files`` of the leave-one-scene-out layout; FileNotFoundError names what is missing."""
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise FileNotFoundError(f"no ETH/UCY raw folder {raw_dir} (a source checkout has it as data/eth_ucy/raw; "
                                "pass --raw-dir)")
    recordings = sorted({recording_of(p.name) for p in raw_dir.glob("*.txt")})
    needed = [raw_dir / f"{rec}_{part}.txt" for rec in recordings for part in PARTS]
    needed += [raw_dir / f"{rec}.txt" for recs in TEST_RECORDINGS.values() for rec in recs]
    missing = [p.name for p in needed if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{raw_dir} lacks {', '.join(missing)}")
    out: dict[tuple[str, str], list[Path]] = {}
    for scene in SCENES:
        held_out = TEST_RECORDINGS[scene]
        out[scene, "test"] = [raw_dir / f"{rec}.txt" for rec in held_out]
        for part in PARTS:
            out[scene, part] = [raw_dir / f"{rec}_{part}.txt" for rec in recordings if rec not in held_out]
    return out


def build_layout(out_dir: str | Path, raw_dir: str | Path = DEFAULT_RAW_DIR) -> dict[tuple[str, str], list[Path]]:
    """Write ``out_dir/<scene>/<split>/*.txt`` (copies of the raw files) and the raw folder's SOURCE.md.

    Refuses (ValueError) a split folder that already holds other ``.txt`` files: they would be read as part of
    that split. Files already there are overwritten. Returns ``(scene, split) -> written files``.
    """
    out_dir = Path(out_dir)
    plan = layout_files(raw_dir)
    for (scene, split), files in plan.items():
        folder = out_dir / scene / split
        extra = sorted({p.name for p in folder.glob("*.txt")} - {f.name for f in files}) if folder.is_dir() else []
        if extra:
            raise ValueError(f"{folder} already holds {', '.join(extra)}, which are not in the {scene} {split} "
                             "split; use an empty --out")
    written: dict[tuple[str, str], list[Path]] = {}
    for (scene, split), files in plan.items():
        folder = out_dir / scene / split
        folder.mkdir(parents=True, exist_ok=True)
        written[scene, split] = [Path(shutil.copyfile(f, folder / f.name)) for f in files]
    source = Path(raw_dir).parent / "SOURCE.md"
    if source.is_file():
        shutil.copyfile(source, out_dir / "SOURCE.md")
    return written


def layout_summary(written: dict[tuple[str, str], list[Path]]) -> str:
    """One line per scene: its splits' file counts, and the test recordings."""
    lines = []
    for scene in SCENES:
        counts = ", ".join(f"{split} {len(written[scene, split])}" for split in SPLITS)
        lines.append(f"{scene}: {counts} files (test: {', '.join(TEST_RECORDINGS[scene])})")
    return "\n".join(lines)
