"""Format 1 -> format 2: the one explicit conversion of older bundles (``reachcast upgrade-checkpoint``).

Format 1 kept the serving settings as loose manifest keys, the guidance plan inside the reach config, and
let the reader fill any missing config key with the default of the day. The conversion makes each of those
explicit with the values the last format-1 reader used (the snapshots below, frozen here on purpose: they
must not follow later changes of the dataclass defaults). Tensor files are copied byte for byte.

What format 1 never recorded (the commands that built a bundle, the beam of its policy's training targets,
correct stage timings) can be declared at conversion; the declaration is marked as such in the manifest.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from model.bundle import BuildStep, build_history
from model.checkpoint import CheckpointError, read_raw_manifest, save_bundle, verified_file
from model.config import InferenceConfig, from_dict, to_dict

# Defaults of the format-1 reader (reachcast 0.1.0 at commit 0b90025), per config key of the manifest.
FORMAT1_CONFIG_DEFAULTS: dict[str, dict[str, Any]] = {
    "data": {"dt": 0.4, "obs_steps": 8, "future_steps": 24, "min_future_steps": 12, "min_history": 2,
             "context_sectors": 8, "context_radius": 4.0, "stationary_speed": 0.1,
             "history_keep": 8,  # format 1 hard-coded the 8 history points the reachability checks read
             "context_kind": "sectors", "context_neighbors": 4},  # format 1 knew only the sector context
    "codec": {"chunk_steps": 4, "codebook_size": 256, "code_dim": 128, "top_codebook_size": 64, "hidden": 256,
              "beta": 1.0, "hierarchical": True, "scale_floor": 0.12, "context_dim": 8, "ema_decay": 0.99,
              "dead_code_threshold": 0.03},
    "policy": {"denoiser": "transformer", "d_model": 128, "hidden": 256, "n_heads": 4, "n_layers": 2,
               "diffusion_steps": 10, "max_tokens": 6, "n_bits": 8, "prediction": "codes", "obs_steps": 8,
               "context_dim": 8, "history_dropout": 0.5},
    "reach": {"v_max": [1.0, 2.0, 3.0], "a_max": 1.5, "omega_max": 2.0, "extent_margin": 0.2, "nx": 31, "nv": 9,
              "ntheta": 20, "n_v0": 5, "target_radius": 0.3, "speed_tol": 0.3, "velocity_tol": 0.3,
              "heading_tol": 0.5, "min_tol_cells": 2.0, "substeps": 2, "tube": False, "speed_margin": 0.3,
              "softness": 0.1},
}
# The guidance plan lived in format 1's reach config; these were its defaults.
FORMAT1_PLAN = {"guide_point": "pred_x0", "guide_last_steps": 5, "guide_gain": 90.0, "bit_temperature": 0.25,
                "soft_decode": "table"}
# Format 1's Diffusion-BC ignored that plan: it guided as Algorithm 1 does, at the requested scale (gain 1).
FORMAT1_DBC_PLAN = {"guide_point": "provisional", "guide_last_steps": 0, "guide_gain": 1.0}
# format 1's TrainConfig defaults; val_stride was format 1's `reachcast train` default (not recorded then).
FORMAT1_TRAIN = {"seed": 0, "batch_size": 128, "codec_epochs": 30, "codec_lr": 1e-3, "policy_epochs": 40,
                 "policy_lr": 1e-3, "weight_decay": 1e-4, "max_batches_per_epoch": 0, "val_stride": 2, "extra": {}}


@dataclass(frozen=True)
class Format1Facts:
    """What a format-1 manifest did not record, declared by whoever converts it (None / empty: not declared)."""

    built_with: tuple[tuple[str, ...], ...] = ()  # argv of each command that built it, in order
    train_beam: int | None = None  # beam of the policy's training targets (default: the manifest's encode_beam)
    train_seconds: dict[str, float] | None = None  # replaces metrics.train_seconds


def _inference(m: dict[str, Any], plan: dict[str, Any]) -> dict[str, Any]:
    """The format-2 inference config of format-1 manifest ``m`` (its loose keys popped)."""
    ddim = m.pop("ddim_steps", 0)
    policy = m["configs"].get("policy")
    max_tokens = policy["max_tokens"] if policy else 6
    values = dict(plan, sampler="ddim" if ddim else "ddpm", steps=ddim,
                  default_guidance_scale=float(m.pop("default_guidance_scale", 0.0)),
                  encode_beam=m.pop("encode_beam", 1), context_source=m.pop("context_source", "neighbors"),
                  default_tokens=m.pop("default_tokens", min(3, max_tokens)))
    return to_dict(from_dict(InferenceConfig, {**to_dict(InferenceConfig()), **values}))


def upgrade_manifest(old: dict[str, Any], facts: Format1Facts, step: BuildStep | None) -> dict[str, Any]:
    """The format-2 manifest body (no files, no hash) of format-1 manifest ``old``; ValueError if it cannot be."""
    if old.get("format_version") != 1:
        raise ValueError(f"expected a format-1 manifest, got format {old.get('format_version')!r}")
    m = copy.deepcopy(old)
    for key in ("format_version", "files"):
        m.pop(key, None)
    configs = m.get("configs")
    if not isinstance(configs, dict):
        raise ValueError("the manifest has no configs")
    for key, defaults in FORMAT1_CONFIG_DEFAULTS.items():
        if key in configs:
            configs[key] = {**defaults, **configs[key]}
    reach = configs.get("reach", {})
    plan = {k: reach.pop(k, v) for k, v in FORMAT1_PLAN.items()}
    if m.get("kind") == "diffusion-bc":
        plan.update(FORMAT1_DBC_PLAN)
    configs["inference"] = _inference(m, plan)
    train_beam = facts.train_beam if facts.train_beam is not None else configs["inference"]["encode_beam"]
    if "kind" not in m and isinstance(m.get("train_config"), dict):
        m["train_config"] = {**FORMAT1_TRAIN, "encode_beam": train_beam, **m["train_config"]}
    if facts.train_seconds is not None:
        m["metrics"] = dict(m.get("metrics", {}), train_seconds=dict(facts.train_seconds))
    declared = [{"argv": list(argv), "declared": "at upgrade from format 1, which recorded no commands"}
                for argv in facts.built_with]
    m["build"] = declared + build_history(None, step)
    return m


def upgrade_checkpoint(src: str | Path, out: str | Path | None, facts: Format1Facts,
                       step: BuildStep | None) -> Path:
    """Convert format-1 bundle ``src`` to format 2 at ``out`` (default: in place); returns the written path.

    Every file is checked against its format-1 sha256 and copied byte for byte.
    """
    src = Path(src)
    old = read_raw_manifest(src)
    if old.get("format_version") != 1:
        raise CheckpointError(f"checkpoint {src}: format version {old.get('format_version')!r}; "
                              "upgrade-checkpoint converts format 1 only")
    if not isinstance(old.get("files"), dict) or not old["files"]:
        raise CheckpointError(f"checkpoint {src}: the manifest lists no files")
    copies = {name: verified_file(src, old, name) for name in old["files"]}
    try:
        body = upgrade_manifest(old, facts, step)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {src}: cannot convert its manifest ({err})") from None
    return save_bundle(src if out is None else out, body, {}, copies)
