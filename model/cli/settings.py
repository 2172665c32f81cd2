"""Command-line pieces shared by the commands that write a bundle: inference flags and the build record.

``add_inference_args`` makes one flag per ``InferenceConfig`` field (``--encode-beam``, ``--sampler``...),
so a field added to the config is settable from ``train``, ``brs`` and ``set-inference`` at once. A flag
left out keeps the bundle's value (or the config default for a new bundle).
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from pathlib import Path
from typing import Any

from model.bundle import BuildStep, command_step
from model.cli.arg_types import parse_bool
from model.config import (
    CONTEXT_SOURCES,
    DEFAULT_ENGINES,
    FINAL_TOKENS,
    GUIDE_POINTS,
    PRECISIONS,
    SAMPLERS,
    SELECTIONS,
    SOFT_DECODES,
    InferenceConfig,
)

CHOICES = {"sampler": SAMPLERS, "guide_point": GUIDE_POINTS, "soft_decode": SOFT_DECODES,
           "context_source": CONTEXT_SOURCES, "precision": PRECISIONS, "selection": SELECTIONS,
           "final_tokens": FINAL_TOKENS, "default_engine": DEFAULT_ENGINES}
# Older names of inference flags, still accepted (the manifest's old keys read as the new ones too).
FLAG_ALIASES = {"default_engine": ("--generator",)}
HELP = {
    "sampler": "ddpm: ancestral over all K steps (the paper); ddim: deterministic, --steps of them",
    "steps": "DDIM steps (1 .. K); 0 means DDPM. Given alone, it also picks the sampler",
    "default_guidance_scale": "guidance scale of a request that gives none (0: off)",
    "guide_point": "where the guidance gradient is taken",
    "guide_last_steps": "guide only the last n reverse steps (0: every step)",
    "guide_gain": "multiplies the requested guidance scale",
    "bit_temperature": "soft relaxation bits -> code probabilities inside the guidance",
    "soft_decode": "table: E[decoded chunk]; code_vector: decoder(E[code vector]) (the paper)",
    "encode_beam": "beam of /v1/encode's closed-loop search",
    "context_source": "where the social context comes from",
    "default_tokens": "forecast length (tokens) of a request that gives none",
    "precision": "network arithmetic at serving time",
    "compile": "torch.compile the denoiser",
    "compile_guidance": "torch.compile the reachability lookup of guidance's gradient (compiled at load)",
    "default_draw": "samples drawn for a request without draw (0: its num_samples)",
    "selection": "how representatives are chosen when draw > num_samples",
    "final_tokens": "last reverse step: threshold the expected bits, or sample each code from the denoiser",
    "noise_scale": "std of the sampler's start noise A_K (1: the model's prior N(0, I))",
    "set_noise_scale": "std of the set generator's noise z (1: as trained)",
    "set_mirror": "draw half the set generator's samples (each with probability 1/2) in the mirrored world, "
                  "mirrored back: a mirror-symmetric generator",
    "set_beam": "beam of the search that turns the set generator's draws into tokens",
    "default_engine": "the engine of a request that names none: the diffusion policy, or the bundle's best-of-K "
                      "set generator (set: also --default-guidance-scale 0 unless given; --generator: its old name)",
}


def add_inference_args(p: argparse.ArgumentParser) -> None:
    """One ``--flag`` per InferenceConfig field; left out, it is absent from ``args`` (keep the bundle's value)."""
    group = p.add_argument_group("inference settings (recorded in the manifest; omitted: the bundle's, "
                                 "or for a new bundle the default shown)")
    hints = typing.get_type_hints(InferenceConfig)
    for f in dataclasses.fields(InferenceConfig):
        kind = hints[f.name]
        parse = parse_bool if kind is bool else kind
        group.add_argument("--" + f.name.replace("_", "-"), *FLAG_ALIASES.get(f.name, ()), dest=f"inference_{f.name}",
                           type=parse,
                           default=argparse.SUPPRESS, choices=CHOICES.get(f.name),
                           metavar=None if f.name in CHOICES else kind.__name__.upper(),
                           help=f"{HELP.get(f.name, 'inference setting')} (new bundle: {f.default})")


def inference_changes(args: argparse.Namespace) -> dict[str, Any]:
    """The InferenceConfig fields given on the command line, as ``dataclasses.replace`` takes them."""
    changes = {f.name: getattr(args, f"inference_{f.name}", None) for f in dataclasses.fields(InferenceConfig)}
    changes = {k: v for k, v in changes.items() if v is not None}
    if "steps" in changes and "sampler" not in changes:  # --steps alone picks the sampler: 0 is DDPM
        changes["sampler"] = "ddim" if changes["steps"] else "ddpm"
    if changes.get("sampler") == "ddpm" and "steps" not in changes:
        changes["steps"] = 0
    if changes.get("default_engine") == "set" and "default_guidance_scale" not in changes:
        changes["default_guidance_scale"] = 0.0  # the set generator cannot guide: its default is off
    return changes


def build_step(args: argparse.Namespace, bundle: str | Path) -> BuildStep:
    """This command as the manifest records it (``args.argv`` is set by ``model.cli.main.main``)."""
    return command_step(args.argv, bundle)
