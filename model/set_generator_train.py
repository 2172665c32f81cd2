"""Training the best-of-K set generator (``model.set_generator``) over a codec bundle into a set-generator
checkpoint: ``reachcast train --stage set-generator``. ``reachcast attach-set-generator`` adds one or several
(an ensemble, trained alike from different seeds) to the bundle whose codec they were trained over.

It is fitted with the shared loop (``model.fitting``): the epoch of lowest best-of-K validation loss is kept.
No argparse here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.baselines.store import save_baseline
from model.bundle import BuildStep, LoadedModel
from model.config import DataConfig
from model.data.windows import Windows
from model.diffusion.history import window_features
from model.diffusion.train import NOISE_STREAM
from model.fitting import FitConfig, fit_metrics, fit_over_codec
from model.set_generator import KIND, SetGenerator, SetGeneratorConfig, future_local
from model.training_loop import Split


@dataclass(frozen=True)
class SetGeneratorJob:
    out: Path
    codec_from: Path  # the bundle giving the data config, the codec and the reachable sets
    data_dir: Path | None = None  # None: synthetic walkers (tests, smoke runs)
    scene: str = "all"
    model: SetGeneratorConfig = SetGeneratorConfig()  # its history, context and horizon follow the codec bundle's
    train: FitConfig = FitConfig()
    val_stride: int = 1  # use every n-th validation window (speed)
    synthetic_recordings: int = 4  # recordings of synthetic walkers when data_dir is None
    # Serving settings of the checkpoint: the codec bundle's, unguided, with these changes.
    inference_changes: dict[str, Any] = field(default_factory=dict)
    progress: bool = True
    build: BuildStep | None = None  # the command running this job, recorded in the manifest


def set_generator_config(cfg: SetGeneratorConfig, dc: DataConfig, chunk_steps: int) -> SetGeneratorConfig:
    """The set generator's config as trained on a bundle: its history, context and horizon follow the bundle's."""
    max_steps = (dc.future_steps // chunk_steps) * chunk_steps
    return dataclasses.replace(cfg, obs_steps=dc.obs_steps, context_dim=dc.context_dim, chunk_steps=chunk_steps,
                               max_steps=max_steps, horizons=tuple(h for h in cfg.horizons if h <= max_steps))


def train_set_generator(job: SetGeneratorJob, source: LoadedModel, train: Windows, val: Windows,
                        noisy_train: Callable[[np.random.Generator], Windows] | None = None):
    """A ``SetGenerator`` fitted on ``train``: its metrics, configs and modules (``model.fitting.Trainer``).

    ``noisy_train(rng)``: a draw of ``train`` with noisy histories, a fresh one each epoch; the targets are then
    the true futures in the frame of the *noisy* history, which is what a served forecast is anchored to.
    """
    dc, codec = source.data_cfg, source.codec
    cfg = set_generator_config(job.model, dc, codec.cfg.chunk_steps)

    def split(w: Windows) -> Split:
        future, mask = future_local(w, cfg.max_steps, dc.stationary_speed * dc.dt)
        return Split(window_features(w, dc), torch.as_tensor(future, dtype=torch.float32), torch.as_tensor(mask))

    model = SetGenerator(cfg)
    tr = split(train)
    model.history.normalizer.fit(torch.as_tensor(tr.feats, dtype=torch.float32))
    refresh = None
    if noisy_train is not None:
        noise_rng = np.random.default_rng([job.train.seed, NOISE_STREAM])  # the loop's own stream stays as it was

        def refresh(epoch: int) -> Split:
            return split(noisy_train(noise_rng))

    metrics = fit_metrics(model, tr, split(val), job.train, dc.min_history, KIND, job.progress, refresh)
    return metrics, {"set_generator": cfg, "codec": codec.cfg}, {"model": model, "codec": codec}


def run_set_generator_training(job: SetGeneratorJob) -> Path:
    """Train a set generator over ``job.codec_from`` and write its checkpoint to ``job.out``; returns its path."""
    changes = {"default_guidance_scale": 0.0, **job.inference_changes}  # a set generator cannot guide
    return save_baseline(job.out, *fit_over_codec(job, KIND, train_set_generator, changes))
