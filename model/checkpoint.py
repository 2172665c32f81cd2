"""Checkpoint bundles: a directory with ``manifest.json`` and safetensors files, never pickle.

The manifest carries the format version, the configs, the normaliser statistics, data provenance,
metrics, and the sha256 and size of every tensor file. Loading checks all of that before any tensor
is read, and refuses anything off with a ``CheckpointError`` that says what is wrong and where.
Writes are atomic: a bundle is built in a sibling temporary directory and renamed into place.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
WEIGHTS = "weights.safetensors"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt, truncated, or of the wrong format."""


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_bundle(path: str | Path, manifest: dict[str, Any], files: dict[str, dict[str, torch.Tensor]]) -> Path:
    """Write tensors ``files[name] = {key: tensor}`` and the manifest atomically to directory ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        entries = {}
        for name, tensors in files.items():
            save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp / name))
            entries[name] = {"sha256": sha256_file(tmp / name), "bytes": (tmp / name).stat().st_size}
        full = dict(manifest, format_version=FORMAT_VERSION, files=entries)
        (tmp / MANIFEST).write_text(json.dumps(full, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        _swap_into_place(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _swap_into_place(tmp: Path, path: Path) -> None:
    if path.exists():
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The verified manifest of a bundle directory (format version and file list checked)."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {path} does not exist or is not a directory")
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise CheckpointError(f"checkpoint {path}: {MANIFEST} is missing")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"checkpoint {path}: {MANIFEST} is not valid JSON ({err})") from None
    if not isinstance(manifest, dict):
        raise CheckpointError(f"checkpoint {path}: {MANIFEST} is not a JSON object")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path}: format version {version!r}, this reachcast reads {FORMAT_VERSION}")
    if not isinstance(manifest.get("files"), dict) or WEIGHTS not in manifest["files"]:
        raise CheckpointError(f"checkpoint {path}: the manifest lists no {WEIGHTS}")
    return manifest


def load_tensors(path: str | Path, manifest: dict[str, Any], name: str) -> dict[str, torch.Tensor]:
    """Tensors of one file of the bundle, after checking its size and sha256 against the manifest."""
    path = Path(path)
    entry = manifest["files"].get(name)
    if not isinstance(entry, dict) or "sha256" not in entry:
        raise CheckpointError(f"checkpoint {path}: the manifest has no sha256 for {name}")
    fpath = path / name
    if not fpath.is_file():
        raise CheckpointError(f"checkpoint {path}: {name} is missing")
    if "bytes" in entry and fpath.stat().st_size != entry["bytes"]:
        raise CheckpointError(f"checkpoint {path}: {name} has {fpath.stat().st_size} bytes, the manifest says "
                              f"{entry['bytes']} (truncated or replaced)")
    if sha256_file(fpath) != entry["sha256"]:
        raise CheckpointError(f"checkpoint {path}: {name} fails its sha256 check (corrupt or replaced)")
    try:
        return load_file(str(fpath))
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path}: {name} cannot be read ({err})") from None


def prefixed(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The entries under ``prefix.``, with the prefix removed."""
    cut = len(prefix) + 1
    return {k[cut:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
