"""Baseline checkpoints: the conventions of ``model.bundle`` (manifest.json + safetensors, no pickle).

The manifest carries ``"kind"`` (``model.engines.registry`` loads by it), the frozen configs under
``configs`` (``data``, the model's, ``codec`` where one is used, ``reach`` when the reachable sets are
copied in), provenance, metrics and ``train_seconds``. ``weights.safetensors`` holds each module's
state under its prefix (``model.``, ``codec.``); ``reach.safetensors`` the reachable sets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.bundle import REACH_FILE, config_of
from model.checkpoint import IDENTITY, WEIGHTS, CheckpointError, load_tensors, prefixed, read_manifest, save_bundle
from model.config import DataConfig, InferenceConfig, ReachConfig, to_dict


@dataclass
class LoadedBaseline:
    path: Path
    manifest: dict[str, Any]
    data_cfg: DataConfig
    tensors: dict[str, torch.Tensor]  # weights.safetensors, still prefixed
    reach_cfg: ReachConfig | None
    reach_tensors: dict[str, torch.Tensor] | None
    inference: InferenceConfig

    @property
    def identity(self) -> str:
        """The bundle's identity hash (manifest and every file)."""
        return self.manifest[IDENTITY]

    def config(self, key: str, cls):
        """The frozen config ``cls`` stored under ``configs[key]``; CheckpointError if absent or bad."""
        return config_of(self.manifest, key, cls, self.path)

    def load_into(self, module: nn.Module, prefix: str) -> nn.Module:
        """Load the ``prefix.*`` weights into ``module`` (strictly) and put it in eval mode."""
        try:
            module.load_state_dict(prefixed(self.tensors, prefix), strict=True)
        except RuntimeError as err:
            raise CheckpointError(f"checkpoint {self.path}: {prefix} weights do not match the manifest's config "
                                  f"({err})") from None
        return module.eval()


def save_baseline(path: str | Path, kind: str, data_cfg: DataConfig, configs: dict[str, Any],
                  modules: dict[str, nn.Module], info: dict[str, Any], inference: InferenceConfig,
                  reach: tuple[ReachConfig, dict[str, torch.Tensor]] | None = None) -> Path:
    """Write a baseline checkpoint: configs (frozen dataclasses by key), modules by weight prefix."""
    weights = {f"{p}.{k}": v for p, m in modules.items() for k, v in m.state_dict().items()}
    cfgs = {"data": to_dict(data_cfg), "inference": to_dict(inference), **{k: to_dict(v) for k, v in configs.items()}}
    files = {WEIGHTS: weights}
    if reach is not None:
        cfgs["reach"] = to_dict(reach[0])
        files[REACH_FILE] = reach[1]
    return save_bundle(path, dict(info, kind=kind, configs=cfgs), files)


def load_baseline(path: str | Path, kind: str) -> LoadedBaseline:
    """Read and verify a baseline checkpoint of ``kind``; raises CheckpointError for anything wrong."""
    path = Path(path)
    manifest = read_manifest(path)
    if manifest.get("kind") != kind:
        raise CheckpointError(f"checkpoint {path}: kind {manifest.get('kind')!r}, expected {kind!r}")
    if not isinstance(manifest.get("configs"), dict):
        raise CheckpointError(f"checkpoint {path}: the manifest has no configs")
    inference = config_of(manifest, "inference", InferenceConfig, path)
    if inference.final_tokens != "threshold":  # no baseline samples codes from a denoiser's distribution
        raise CheckpointError(f"checkpoint {path}: inference final_tokens {inference.final_tokens!r} is for our "
                              f"policy only; a {kind} baseline takes 'threshold'")
    tensors = load_tensors(path, manifest, WEIGHTS)
    data_cfg = config_of(manifest, "data", DataConfig, path)
    reach_cfg = reach_tensors = None
    if REACH_FILE in manifest["files"]:
        reach_cfg = config_of(manifest, "reach", ReachConfig, path)
        reach_tensors = load_tensors(path, manifest, REACH_FILE)
    return LoadedBaseline(path, manifest, data_cfg, tensors, reach_cfg, reach_tensors, inference)
