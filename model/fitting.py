"""Fitting a network over a trained codec bundle with the shared loop: the baselines and the set generator.

The codec bundle (``codec_from``) supplies the data config, the codec and the reachable sets, which are
copied into the checkpoint. The windows are ``model.train.job_windows``' policy windows with the job's
context: the ETH/UCY train / val splits of a fold, or synthetic walkers. The epoch of lowest validation loss
is kept: a sampled minADE would need a sampler per network. No argparse here.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
from torch import nn

from model.bundle import BuildStep, LoadedModel, build_history, load_model
from model.checkpoint import software_version
from model.config import DataConfig, InferenceConfig, ReachConfig, TrainConfig, noise_law_problem, to_dict
from model.data.windows import Windows
from model.train import TrainJob, job_recordings, job_windows, noisy_history_windows
from model.training_loop import FitPlan, Split, fit

# FitConfig fields added after checkpoints were written without them, and the value that is what those did.
FIT_ADDED_KEYS: dict[str, Any] = {"augment_scale": 1.0, "history_noise_m": 0.0, "history_noise_per_track": False}


@dataclass(frozen=True)
class FitConfig:
    """How a network is fitted over a codec bundle; recorded as its checkpoint's ``train_config``."""

    seed: int = 0
    epochs: int = 40  # passes (of at most max_batches_per_epoch batches) over the training windows
    batch_size: int = 128
    lr: float = 1e-3  # AdamW, cosine-annealed over the epochs
    weight_decay: float = 1e-4
    max_batches_per_epoch: int = 400  # 0: the whole split each epoch
    # The data and weight options our policy's ``TrainConfig`` has too, named and checked as there.
    train_context: str = "recording"  # the windows' context: "recording" (every track) or "request" (the service's)
    augment_copies: int = 0  # rotated (and half of them mirrored) copies of every training recording
    augment_scale: float = 1.0  # those copies' positions (so speeds) scaled log-uniformly in [1/s, s] (1: off)
    ema_decay: float = 0.0  # EMA of the weights, validated and saved instead of the last step (0: off)
    # Std (m) of tracker noise added to every training history, drawn afresh each epoch (futures stay clean):
    # the served histories come from real trackers, the training ones from smoothed annotations. 0: off.
    history_noise_m: float = 0.0
    # Each track's std uniform in [0, history_noise_m] instead: trackers differ, and some histories are clean.
    history_noise_per_track: bool = False

    def __post_init__(self):
        problems = [f"{name} must be an integer >= {low}, got {getattr(self, name)!r}"
                    for name, low in (("epochs", 1), ("batch_size", 1), ("max_batches_per_epoch", 0))
                    if not isinstance(getattr(self, name), int) or getattr(self, name) < low]
        if not (isinstance(self.lr, int | float) and math.isfinite(self.lr) and self.lr > 0):
            problems.append(f"lr must be a finite number > 0, got {self.lr!r}")
        noise = self.history_noise_m
        if not (isinstance(noise, int | float) and math.isfinite(noise) and noise >= 0):
            problems.append(f"history_noise_m must be a finite number >= 0, got {noise!r}")
        law = noise_law_problem(noise, self.history_noise_per_track)
        if law:
            problems.append(law)
        if problems:
            raise ValueError("fit config: " + "; ".join(problems))

    def windows_config(self, val_stride: int) -> TrainConfig:
        """The ``TrainConfig`` that makes this job's windows; it checks the shared options when made."""
        return TrainConfig(seed=self.seed, val_stride=val_stride, train_context=self.train_context,
                           augment_copies=self.augment_copies, augment_scale=self.augment_scale,
                           ema_decay=self.ema_decay, weight_decay=self.weight_decay,
                           history_noise_m=self.history_noise_m,
                           history_noise_per_track=self.history_noise_per_track)

    def plan(self) -> FitPlan:
        return FitPlan(self.epochs, self.lr, self.weight_decay, self.batch_size, self.max_batches_per_epoch, self.seed,
                       ema_decay=self.ema_decay)


class CodecBundleJob(Protocol):
    """What ``fit_over_codec`` reads of a job (``BaselineJob``, ``SetGeneratorJob``)."""

    out: Path
    codec_from: Path  # the bundle giving the data config, the codec and the reachable sets
    data_dir: Path | None  # None: synthetic walkers
    scene: str
    train: FitConfig
    val_stride: int  # use every n-th validation window
    synthetic_recordings: int  # recordings of synthetic walkers when data_dir is None
    progress: bool
    build: BuildStep | None  # the command running this job, recorded in the manifest


class Fitted(NamedTuple):
    """A fitted checkpoint, as ``model.baselines.store.save_baseline`` takes it after its path."""

    kind: str
    data_cfg: DataConfig
    configs: dict[str, Any]  # frozen configs by manifest key
    modules: dict[str, nn.Module]  # by weight prefix
    info: dict[str, Any]
    inference: InferenceConfig
    reach: tuple[ReachConfig, dict[str, torch.Tensor]] | None


# A network's trainer: (job, codec bundle, train windows, val windows, noisy draws of the train windows or None)
# -> (metrics, configs, modules). The noisy draws come with the job's history_noise_m > 0; a trainer that cannot
# use them refuses them.
Trainer = Callable[[Any, LoadedModel, Windows, Windows, Callable[[np.random.Generator], Windows] | None],
                   tuple[dict, dict[str, Any], dict[str, nn.Module]]]


def fit_metrics(model: nn.Module, train: Split, val: Split, tc: FitConfig, min_history: int, desc: str,
                progress: bool, refresh: Callable[[int], Split] | None = None) -> dict:
    """Train ``model`` in place (the epoch of lowest validation loss kept); returns its metrics.
    ``refresh(epoch)``: that epoch's training split instead of ``train`` (``model.training_loop.fit``)."""
    result = fit(model, train, val, tc.plan(), min_history, desc, progress, refresh=refresh)
    return {"val_loss": result.best["val_loss"], "best_epoch": result.best["epoch"], "epochs": len(result.history),
            "epoch_seconds": result.epoch_seconds()}


def fit_over_codec(job: CodecBundleJob, kind: str, trainer: Trainer, inference_changes: dict[str, Any]) -> Fitted:
    """Fit ``kind``'s network with ``trainer`` over ``job.codec_from``; its serving settings are the codec bundle's
    with ``inference_changes``. ValueError for a bad option or no windows, before any training."""
    windows_config = job.train.windows_config(job.val_stride)  # a bad option fails here, before any loading
    source = load_model(job.codec_from)
    inference = dataclasses.replace(source.inference, **inference_changes)
    t0 = time.time()
    windows_job = TrainJob(out=job.out, data_dir=job.data_dir, scene=job.scene, data=source.data_cfg,
                           train=windows_config, synthetic_recordings=job.synthetic_recordings, progress=job.progress)
    recordings = job_recordings(windows_job)
    _, _, train, val, provenance = job_windows(windows_job, recordings)  # the policy windows, the job's context
    if not len(train) or not len(val):
        raise ValueError(f"no training or validation windows (train {len(train)}, val {len(val)})")
    noisy = None
    if job.train.history_noise_m > 0:
        noisy = noisy_history_windows(recordings[0], train, source.data_cfg, job.train.train_context,
                                      job.train.history_noise_m, job.train.history_noise_per_track)
    torch.manual_seed(job.train.seed)  # before the network is built: the seed fixes its initial weights too
    metrics, configs, modules = trainer(job, source, train, val, noisy)
    metrics["train_seconds"] = round(time.time() - t0, 1)
    metrics["train_windows"] = len(train)  # augmented copies included
    info = {
        "name": f"{kind}-{provenance.get('scene', provenance['source'])}", "version": software_version(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "provenance": dict(provenance, codec_from=str(job.codec_from), codec_from_sha256=source.identity),
        "train_config": to_dict(job.train), "metrics": metrics, "train_seconds": metrics["train_seconds"],
        "build": build_history(None, job.build),
    }
    reach = None if source.reach_tensors is None else (source.reach_cfg, source.reach_tensors)
    return Fitted(kind, source.data_cfg, configs, modules, info, inference, reach)
