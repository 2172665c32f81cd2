"""Training the paper's baselines, Diffusion-BC and Transformer-discrete, on the same windows as our policy, and
writing their checkpoints (``reachcast train-baseline``). No argparse here.

Each is fitted over a codec bundle (``model.fitting``): its data config, its codec (Transformer-discrete's tokens
and their closed-loop encoding beam) and its reachable sets, which are copied into the checkpoint.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch

from model.baselines.autoregressive import KIND as AR_KIND
from model.baselines.autoregressive import ARConfig, TokenTransformer
from model.baselines.diffusion_bc import GUIDANCE_PLAN as DBC_GUIDANCE_PLAN
from model.baselines.diffusion_bc import KIND as DBC_KIND
from model.baselines.diffusion_bc import DiffusionBC, DiffusionBCConfig, future_displacements
from model.baselines.store import save_baseline
from model.bundle import BuildStep, LoadedModel
from model.config import DataConfig
from model.data.windows import Windows
from model.diffusion.history import window_features
from model.diffusion.train import window_tokens
from model.fitting import FitConfig, fit_metrics, fit_over_codec
from model.train import geometry
from model.training_loop import Split

KINDS = (DBC_KIND, AR_KIND)
BaselineTrainConfig = FitConfig  # the baselines' train config: the set generator's too, hence the shared name


@dataclass(frozen=True)
class BaselineJob:
    kind: str  # one of KINDS
    out: Path
    codec_from: Path  # bundle giving the data config, the codec, the encode beam and the reachable sets
    data_dir: Path | None = None  # None: synthetic walkers (tests, smoke runs)
    scene: str = "all"
    diffusion: DiffusionBCConfig = DiffusionBCConfig()
    autoregressive: ARConfig = ARConfig()
    train: FitConfig = FitConfig()
    encode_beam: int = 0  # closed-loop encoding beam of the AR targets (0: the bundle's, as its policy used)
    val_stride: int = 1  # use every n-th validation window (speed)
    synthetic_recordings: int = 4  # recordings of synthetic walkers when data_dir is None
    progress: bool = True
    build: BuildStep | None = None  # the command running this job, recorded in the manifest


def diffusion_split(w: Windows, dc: DataConfig, max_steps: int) -> Split:
    """Diffusion-BC's tensors: features (N, obs, F), displacements (N, max_steps, 2) and their mask (N, max_steps)."""
    disp, mask = future_displacements(w.history, w.future[:, :max_steps], w.future_len, dc.stationary_speed * dc.dt)
    return Split(window_features(w, dc), torch.as_tensor(disp, dtype=torch.float32), torch.as_tensor(mask))


def _clean_only(noisy_train) -> None:
    if noisy_train is not None:
        raise ValueError("history noise trains the set generator only; the baselines train on the histories as given")


def train_diffusion_bc(job: BaselineJob, source: LoadedModel, train: Windows, val: Windows, noisy_train=None):
    """A trained ``DiffusionBC``'s metrics, config and module (``model.fitting.Trainer``)."""
    _clean_only(noisy_train)
    dc, chunk = source.data_cfg, source.codec.cfg.chunk_steps
    cfg = dataclasses.replace(job.diffusion, obs_steps=dc.obs_steps, context_dim=dc.context_dim, chunk_steps=chunk,
                              max_steps=(dc.future_steps // chunk) * chunk)
    tr, va = diffusion_split(train, dc, cfg.max_steps), diffusion_split(val, dc, cfg.max_steps)
    model = DiffusionBC(cfg)
    model.history.normalizer.fit(torch.as_tensor(tr.feats, dtype=torch.float32))
    model.future_norm.fit(tr.target[tr.mask])
    metrics = fit_metrics(model, tr, va, job.train, dc.min_history, DBC_KIND, job.progress)
    return metrics, {"diffusion_bc": cfg}, {"model": model}


def train_autoregressive(job: BaselineJob, source: LoadedModel, train: Windows, val: Windows, noisy_train=None):
    """A ``TokenTransformer`` trained on the codec's closed-loop tokens: metrics, configs, modules."""
    _clean_only(noisy_train)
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
    metrics = fit_metrics(model, tr, split(val), job.train, dc.min_history, AR_KIND, job.progress)
    configs, modules = {"autoregressive": cfg, "codec": codec.cfg}, {"model": model, "codec": codec}
    return dict(metrics, encode_beam=beam), configs, modules


TRAINERS = {DBC_KIND: train_diffusion_bc, AR_KIND: train_autoregressive}


def run_baseline_training(job: BaselineJob) -> Path:
    """Train the baseline ``job.kind`` and write its checkpoint to ``job.out``; returns its path."""
    if job.kind not in KINDS:
        hint = "; the set generator is trained by `reachcast train --stage set-generator`" \
            if job.kind == "set-generator" else ""
        raise ValueError(f"unknown baseline kind {job.kind!r}; expected one of {KINDS}{hint}")
    # The source's serving settings (context source, default tokens, guidance scale...) with Diffusion-BC's own
    # guidance plan (the source's is tuned for our policy); AR has no guidance.
    changes = DBC_GUIDANCE_PLAN if job.kind == DBC_KIND else {"default_guidance_scale": 0.0}
    return save_baseline(job.out, *fit_over_codec(job, job.kind, TRAINERS[job.kind], changes))
