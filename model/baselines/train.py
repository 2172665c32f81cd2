"""Training the baselines on the same windows as our policy, and writing their checkpoints. No argparse here.

The codec bundle (``codec_from``) supplies the data config, the codec (Transformer-discrete's tokens
and their closed-loop encoding beam) and the reachable sets, which are copied into the checkpoint.
Windows are ``model.train.job_windows``: ETH/UCY train / val splits of a fold, or synthetic walkers.
"""

from __future__ import annotations

import dataclasses
import datetime
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from model.baselines.autoregressive import KIND as AR_KIND
from model.baselines.autoregressive import ARConfig, TokenTransformer
from model.baselines.diffusion_bc import GUIDANCE_PLAN as DBC_GUIDANCE_PLAN
from model.baselines.diffusion_bc import KIND as DBC_KIND
from model.baselines.diffusion_bc import DiffusionBC, DiffusionBCConfig, future_displacements
from model.baselines.store import save_baseline
from model.bundle import BuildStep, LoadedModel, build_history, load_model
from model.checkpoint import software_version
from model.config import DataConfig, TrainConfig, to_dict
from model.data.windows import Windows
from model.diffusion.history import window_features
from model.diffusion.train import window_tokens
from model.set_generator import KIND as SET_KIND
from model.set_generator import SetGenerator, SetGeneratorConfig, future_local
from model.train import TrainJob, geometry, job_windows
from model.training_loop import FitPlan, Split, fit

KINDS = (DBC_KIND, AR_KIND, SET_KIND)


@dataclass(frozen=True)
class BaselineTrainConfig:
    seed: int = 0
    epochs: int = 40  # passes (of at most max_batches_per_epoch batches) over the training windows
    batch_size: int = 128
    lr: float = 1e-3  # AdamW, cosine-annealed over the epochs
    weight_decay: float = 1e-4
    max_batches_per_epoch: int = 400  # 0: the whole split each epoch
    # The new recipe's data and weight options, as ``TrainConfig`` names and checks them (defaults: the old one).
    # Epochs are still chosen by the validation loss: the val minADE needs a sampler per kind.
    train_context: str = "recording"  # the windows' context: "recording" (every track) or "request" (the service's)
    augment_copies: int = 0  # rotated (and half of them mirrored) copies of every training recording
    augment_scale: float = 1.0  # those copies' positions (so speeds) scaled log-uniformly in [1/s, s] (1: off)
    ema_decay: float = 0.0  # EMA of the weights, validated and saved instead of the last step (0: off)

    def windows_config(self, val_stride: int) -> TrainConfig:
        """The ``TrainConfig`` that makes this job's windows; it checks the shared options when made."""
        return TrainConfig(seed=self.seed, val_stride=val_stride, train_context=self.train_context,
                           augment_copies=self.augment_copies, augment_scale=self.augment_scale,
                           ema_decay=self.ema_decay)


@dataclass(frozen=True)
class BaselineJob:
    kind: str  # one of KINDS
    out: Path
    codec_from: Path  # bundle giving the data config, the codec, the encode beam and the reachable sets
    data_dir: Path | None = None  # None: synthetic walkers (tests, smoke runs)
    scene: str = "all"
    diffusion: DiffusionBCConfig = DiffusionBCConfig()
    autoregressive: ARConfig = ARConfig()
    set_generator: SetGeneratorConfig = SetGeneratorConfig()
    train: BaselineTrainConfig = BaselineTrainConfig()
    encode_beam: int = 0  # closed-loop encoding beam of the AR targets (0: the bundle's, as its policy used)
    val_stride: int = 1  # use every n-th validation window (speed)
    synthetic_recordings: int = 4  # recordings of synthetic walkers when data_dir is None
    progress: bool = True
    build: BuildStep | None = None  # the command running this job, recorded in the manifest


def _fit(model: nn.Module, train: Split, val: Split, tc: BaselineTrainConfig, min_history: int, desc: str,
         progress: bool) -> dict:
    """Train ``model`` in place (the epoch of lowest validation loss kept); returns its metrics."""
    plan = FitPlan(tc.epochs, tc.lr, tc.weight_decay, tc.batch_size, tc.max_batches_per_epoch, tc.seed,
                   ema_decay=tc.ema_decay)
    result = fit(model, train, val, plan, min_history, desc, progress)
    return {"val_loss": result.best["val_loss"], "best_epoch": result.best["epoch"], "epochs": len(result.history),
            "epoch_seconds": result.epoch_seconds()}


def diffusion_split(w: Windows, dc: DataConfig, max_steps: int) -> Split:
    """Diffusion-BC's tensors: features (N, obs, F), displacements (N, max_steps, 2) and their mask (N, max_steps)."""
    disp, mask = future_displacements(w.history, w.future[:, :max_steps], w.future_len, dc.stationary_speed * dc.dt)
    return Split(window_features(w, dc), torch.as_tensor(disp, dtype=torch.float32), torch.as_tensor(mask))


def train_diffusion_bc(job: BaselineJob, source: LoadedModel, train: Windows, val: Windows):
    """A trained ``DiffusionBC``, its metrics and its config."""
    dc, chunk = source.data_cfg, source.codec.cfg.chunk_steps
    cfg = dataclasses.replace(job.diffusion, obs_steps=dc.obs_steps, context_dim=dc.context_dim, chunk_steps=chunk,
                              max_steps=(dc.future_steps // chunk) * chunk)
    tr, va = diffusion_split(train, dc, cfg.max_steps), diffusion_split(val, dc, cfg.max_steps)
    model = DiffusionBC(cfg)
    model.history.normalizer.fit(torch.as_tensor(tr.feats, dtype=torch.float32))
    model.future_norm.fit(tr.target[tr.mask])
    metrics = _fit(model, tr, va, job.train, dc.min_history, DBC_KIND, job.progress)
    return model, metrics, {"diffusion_bc": cfg}, {"model": model}


def train_autoregressive(job: BaselineJob, source: LoadedModel, train: Windows, val: Windows):
    """A trained ``TokenTransformer`` on the codec's closed-loop tokens, its metrics and configs."""
    dc, codec = source.data_cfg, source.codec
    cfg = dataclasses.replace(job.autoregressive, obs_steps=dc.obs_steps, context_dim=dc.context_dim,
                              codebook_size=codec.cfg.codebook_size,
                              max_tokens=dc.future_steps // codec.cfg.chunk_steps)
    geo, table = geometry(dc, codec.cfg), codec.code_table().double().numpy()
    beam = job.encode_beam or int(source.manifest["train_config"]["encode_beam"])

    def split(w: Windows) -> Split:
        tokens, mask = window_tokens(w, table, geo, cfg.max_tokens, beam)
        return Split(window_features(w, dc), torch.as_tensor(tokens), torch.as_tensor(mask))

    model = TokenTransformer(cfg)
    tr = split(train)
    model.history.normalizer.fit(torch.as_tensor(tr.feats, dtype=torch.float32))
    metrics = _fit(model, tr, split(val), job.train, dc.min_history, AR_KIND, job.progress)
    return model, dict(metrics, encode_beam=beam), {"autoregressive": cfg, "codec": codec.cfg}, \
        {"model": model, "codec": codec}


def set_generator_config(cfg: SetGeneratorConfig, dc: DataConfig, chunk_steps: int) -> SetGeneratorConfig:
    """The set generator's config as trained on a bundle: its history, context and horizon follow the bundle's."""
    max_steps = (dc.future_steps // chunk_steps) * chunk_steps
    return dataclasses.replace(cfg, obs_steps=dc.obs_steps, context_dim=dc.context_dim, chunk_steps=chunk_steps,
                               max_steps=max_steps, horizons=tuple(h for h in cfg.horizons if h <= max_steps))


def train_set_generator(job: BaselineJob, source: LoadedModel, train: Windows, val: Windows):
    """A trained ``SetGenerator`` (the epoch of lowest best-of-K validation loss), its metrics and configs."""
    dc, codec = source.data_cfg, source.codec
    cfg = set_generator_config(job.set_generator, dc, codec.cfg.chunk_steps)

    def split(w: Windows) -> Split:
        future, mask = future_local(w, cfg.max_steps, dc.stationary_speed * dc.dt)
        return Split(window_features(w, dc), torch.as_tensor(future, dtype=torch.float32), torch.as_tensor(mask))

    model = SetGenerator(cfg)
    tr = split(train)
    model.history.normalizer.fit(torch.as_tensor(tr.feats, dtype=torch.float32))
    metrics = _fit(model, tr, split(val), job.train, dc.min_history, SET_KIND, job.progress)
    return model, metrics, {"set_generator": cfg, "codec": codec.cfg}, {"model": model, "codec": codec}


TRAINERS = {DBC_KIND: train_diffusion_bc, AR_KIND: train_autoregressive, SET_KIND: train_set_generator}


def run_baseline_training(job: BaselineJob) -> Path:
    """Train the baseline ``job.kind`` and write its checkpoint to ``job.out``; returns its path."""
    if job.kind not in KINDS:
        raise ValueError(f"unknown baseline kind {job.kind!r}; expected one of {KINDS}")
    if job.train.epochs < 1 or job.train.batch_size < 1:
        raise ValueError("epochs and batch_size must be >= 1")
    windows_config = job.train.windows_config(job.val_stride)  # a bad option fails here, before any loading
    source = load_model(job.codec_from)
    t0 = time.time()
    _, _, train, val, provenance = job_windows(TrainJob(  # the policy windows, with the job's context
        out=job.out, data_dir=job.data_dir, scene=job.scene, data=source.data_cfg, train=windows_config,
        synthetic_recordings=job.synthetic_recordings, progress=job.progress))
    if not len(train) or not len(val):
        raise ValueError(f"no training or validation windows (train {len(train)}, val {len(val)})")
    trainer = TRAINERS[job.kind]
    torch.manual_seed(job.train.seed)  # before the model is built: the seed fixes its initial weights too
    _, metrics, configs, modules = trainer(job, source, train, val)
    metrics["train_seconds"] = round(time.time() - t0, 1)
    metrics["train_windows"] = len(train)  # augmented copies included
    info = {
        "name": f"{job.kind}-{provenance.get('scene', provenance['source'])}", "version": software_version(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "provenance": dict(provenance, codec_from=str(job.codec_from),
                           codec_from_sha256=source.identity),
        "train_config": to_dict(job.train), "metrics": metrics, "train_seconds": metrics["train_seconds"],
        "build": build_history(None, job.build),
    }
    # The source's serving settings (context source, default tokens, guidance scale...) with Diffusion-BC's own
    # guidance plan (the source's is tuned for our policy); AR and the set generator have no guidance.
    if job.kind == DBC_KIND:
        inference = dataclasses.replace(source.inference, **DBC_GUIDANCE_PLAN)
    else:
        inference = dataclasses.replace(source.inference, default_guidance_scale=0.0)
    reach = None if source.reach_tensors is None else (source.reach_cfg, source.reach_tensors)
    return save_baseline(job.out, job.kind, source.data_cfg, configs, modules, info, inference, reach)
