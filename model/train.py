"""Training orchestration: codec, then policy, then a checkpoint bundle. No argparse here."""

from __future__ import annotations

import dataclasses
import datetime
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model.bundle import BuildStep, LoadedModel, build_history, check_inference, config_of, load_model, save_model
from model.checkpoint import read_manifest, software_version
from model.codec.chunking import ChunkGeometry
from model.codec.haq import HAQCodec
from model.codec.train import roundtrip, train_codec
from model.config import (
    TRAIN_ADDED_KEYS,
    TRAIN_RENAMED_KEYS,
    CodecConfig,
    DataConfig,
    InferenceConfig,
    PolicyConfig,
    TrainConfig,
    from_dict,
    to_dict,
    with_old_keys,
)
from model.data.augment import augment_recordings, jitter_recordings
from model.data.reader import Recording
from model.data.splits import load_split, split_files
from model.data.synthetic import synthetic_recordings
from model.data.windows import Windows, make_windows
from model.diffusion.train import train_policy
from model.instants import request_windows


@dataclass(frozen=True)
class TrainJob:
    out: Path
    data_dir: Path | None  # None: synthetic walkers (tests, smoke runs)
    scene: str = "all"
    data: DataConfig = DataConfig()
    codec: CodecConfig = CodecConfig()
    policy: PolicyConfig = PolicyConfig()
    train: TrainConfig = TrainConfig()
    inference_changes: dict = field(default_factory=dict)  # on the bundle's (stage "policy") or InferenceConfig()
    stage: str = "all"  # "codec", "policy" (reuses the codec of ``out``) or "all"
    synthetic_recordings: int = 4  # recordings of synthetic walkers when data_dir is None
    progress: bool = True
    build: BuildStep | None = None  # the command running this job, recorded in the manifest
    extra_info: dict = field(default_factory=dict)


def geometry(dc: DataConfig, cc: CodecConfig) -> ChunkGeometry:
    return ChunkGeometry(cc.chunk_steps, cc.scale_floor, dc.stationary_speed * dc.dt)


def job_recordings(job: TrainJob) -> tuple[list[Recording], list[Recording], dict]:
    """Training recordings (with ``augment_copies`` transformed copies) and validation recordings."""
    tc = job.train
    if job.data_dir is None:
        train = synthetic_recordings(tc.seed, n_recordings=job.synthetic_recordings)
        val = synthetic_recordings(tc.seed + 1000, n_recordings=2)
        prov: dict = {"source": "synthetic", "seed": tc.seed, "recordings": job.synthetic_recordings}
    else:
        train, val = load_split(job.data_dir, job.scene, "train"), load_split(job.data_dir, job.scene, "val")
        prov = {"source": "eth_ucy", "scene": job.scene, "train_files": [p.name for p in
                split_files(job.data_dir, job.scene, "train")], "val_files": [p.name for p in
                split_files(job.data_dir, job.scene, "val")]}
    if tc.augment_copies:
        train = augment_recordings(train, tc.augment_copies, tc.augment_reflect, np.random.default_rng(tc.seed),
                                   tc.augment_scale)
    return train, val, prov


def job_windows(job: TrainJob, recordings: tuple[list[Recording], list[Recording], dict] | None = None
                ) -> tuple[Windows, Windows, Windows, Windows, dict]:
    """Codec and policy windows: training (variable futures) and 12-step validation, and the provenance.

    The policy's windows carry the context ``job.train.train_context`` names; the codec's the recording's.
    recordings: ``job_recordings(job)`` when the caller already holds them.
    """
    train_recs, val_recs, prov = job_recordings(job) if recordings is None else recordings
    val_cfg = dataclasses.replace(job.data, future_steps=12, min_future_steps=12)
    stride = 1 if job.data_dir is None else job.train.val_stride

    def thin(w: Windows) -> Windows:
        return w.select(np.arange(0, len(w), stride))

    train, val = make_windows(train_recs, job.data), thin(make_windows(val_recs, val_cfg))
    if job.train.train_context == "recording":
        return train, val, train, val, prov
    return (train, val, policy_windows(train_recs, job.data, job.train.train_context),
            thin(policy_windows(val_recs, val_cfg, job.train.train_context)), prov)


def fold_policy_windows(fold_dir: Path, data_dir: Path, scene: str) -> tuple[LoadedModel, Windows, Windows]:
    """A trained fold's bundle and its policy's own training and validation windows: ``(bundle, train, val)``.

    The windows are rebuilt from the bundle's manifest (its data config and recipe: context, augmented
    copies), as the fold's training saw them; never the test scene.
    """
    fold = load_model(fold_dir)
    job = TrainJob(out=fold_dir, data_dir=data_dir, scene=scene, data=fold.data_cfg,
                   train=read_train_config(fold.manifest["train_config"]))
    _, _, train, val, _ = job_windows(job)
    return fold, train, val


def read_train_config(data: dict) -> TrainConfig:
    """The ``TrainConfig`` of a manifest's ``train_config`` of any version: a renamed key reads as its new name, a
    key added since as what those bundles did (``TRAIN_RENAMED_KEYS``, ``TRAIN_ADDED_KEYS``); ValueError if bad."""
    if not isinstance(data, dict):
        raise ValueError(f"train_config must be a JSON object, got {type(data).__name__}")
    return from_dict(TrainConfig, with_old_keys(data, TRAIN_ADDED_KEYS, TRAIN_RENAMED_KEYS))


def policy_windows(recordings: list[Recording], dc: DataConfig, train_context: str) -> Windows:
    """The policy's windows of ``recordings``, with the recording's context or the service's (``train_context``)."""
    if train_context == "recording":
        return make_windows(recordings, dc)
    if train_context != "request":
        raise ValueError(f"train_context must be 'recording' or 'request', got {train_context!r}")
    return request_windows(recordings, dc)


def noisy_history_windows(recordings: list[Recording], clean: Windows, dc: DataConfig, train_context: str,
                          sigma: float, per_track: bool = False) -> Callable[[np.random.Generator], Windows]:
    """A draw of ``clean`` (the ``policy_windows`` of ``recordings``) as a noisy tracker would have seen it.

    Each call adds N(0, sigma^2) (metres; with ``per_track`` each track's own std, uniform in [0, sigma], so
    that clean and noisy histories both train and the network reads the noise from the history) to every
    point of every track, then rebuilds the windows: the
    histories and the history context (from the neighbours' noisy histories too, as the service computes it
    from what a caller sends) are the noisy ones, the futures (and the future context) stay ``clean``'s.
    """
    obs = dc.obs_steps

    def draw(rng: np.random.Generator) -> Windows:
        noisy = policy_windows(jitter_recordings(recordings, sigma, rng, per_track), dc, train_context)
        # windows depend on the tracks' steps only, never on their positions: the same windows in the same order
        if noisy.history.shape != clean.history.shape or not np.array_equal(noisy.future_len, clean.future_len):
            raise RuntimeError("noisy recordings gave other windows than the clean ones")
        context = np.concatenate([noisy.context[:, :obs], clean.context[:, obs:]], 1)
        return Windows(noisy.history, clean.future, clean.future_len, context)

    return draw


def job_configs(job: TrainJob) -> tuple[DataConfig, CodecConfig, PolicyConfig]:
    """The data, codec and policy configs a job trains: the codec and policy follow the data config."""
    dc = job.data
    cc = dataclasses.replace(job.codec, context_dim=dc.context_dim)
    pc = dataclasses.replace(job.policy, obs_steps=dc.obs_steps, context_dim=dc.context_dim,
                             max_tokens=dc.future_steps // cc.chunk_steps)
    return dc, cc, pc


def check_kept_data_config(job: TrainJob) -> None:
    """ValueError unless ``job.data`` is the data config of the bundle whose codec a policy-only job keeps.

    The codec was trained on that config's windows and context; a policy on other ones would not match it.
    """
    kept = config_of(read_manifest(job.out), "data", DataConfig, job.out)
    changed = [f"{f.name} {getattr(kept, f.name)!r} -> {getattr(job.data, f.name)!r}"
               for f in dataclasses.fields(DataConfig) if getattr(kept, f.name) != getattr(job.data, f.name)]
    if changed:
        raise ValueError(f"--stage policy keeps the codec of {job.out}, so its data settings must stay as they are; "
                         f"this command changes {', '.join(changed)} (give the options the bundle was trained with)")


def run_training(job: TrainJob) -> Path:
    """Train what ``job.stage`` asks for and write the bundle to ``job.out``; returns its path."""
    torch.manual_seed(job.train.seed)
    t0 = time.time()
    if job.stage == "policy":
        check_kept_data_config(job)
    recordings = job_recordings(job)
    train, val, policy_train, policy_val, provenance = job_windows(job, recordings)
    dc, cc, pc = job_configs(job)
    noisy_train = None
    if job.train.history_noise_m > 0:  # 0: the policy trains exactly as before the option existed
        noisy_train = noisy_history_windows(recordings[0], policy_train, dc, job.train.train_context,
                                            job.train.history_noise_m, job.train.history_noise_per_track)
    geo = geometry(dc, cc)
    previous, inference = None, InferenceConfig(**job.inference_changes)
    if job.stage == "policy":
        loaded = load_model(job.out)
        previous, codec = loaded.manifest, loaded.codec
        codec_metrics = previous.get("metrics", {}).get("codec", {})
        t_codec = previous.get("metrics", {}).get("train_seconds", {}).get("codec", 0.0)
        inference = dataclasses.replace(loaded.inference, **job.inference_changes)
    check_inference(inference, pc, job.out)  # a setting the policy cannot take fails now, not after training
    if job.stage != "policy":
        codec, codec_metrics = train_codec(cc, train, val, geo, job.train, progress=job.progress)
        codec_metrics.update(_roundtrips(codec, val, geo, job.train.encode_beam))
        t_codec = round(time.time() - t0, 1)
    policy, policy_metrics = None, {}
    if job.stage in ("policy", "all"):
        table = codec.code_table().double().numpy()
        policy, policy_metrics = train_policy(pc, dc, policy_train, policy_val, table, geo, job.train,
                                              job.train.encode_beam, job.progress, noisy_train)
    seconds = {"codec": t_codec}
    if policy is not None:
        seconds["policy"] = round(time.time() - t0 - (0.0 if job.stage == "policy" else t_codec), 1)
    info = {
        "name": bundle_name(provenance), "version": software_version(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "provenance": provenance, "train_config": to_dict(job.train),
        "metrics": {"codec": _summary(codec_metrics), "policy": _summary(policy_metrics), "train_seconds": seconds},
        "build": build_history(previous, job.build),
        **job.extra_info,
    }
    return save_model(job.out, dc, codec, policy, info, inference)


def bundle_name(provenance: dict) -> str:
    """``reachcast-eth-ucy-<scene>`` for ETH/UCY, ``reachcast-synthetic`` for the synthetic walkers."""
    if provenance["source"] == "eth_ucy":
        return f"reachcast-eth-ucy-{provenance['scene']}"
    return f"reachcast-{provenance['source']}"


def _roundtrips(codec: HAQCodec, val: Windows, geo: ChunkGeometry, beam: int) -> dict:
    rt = roundtrip(codec, val, geo, "beam" if beam > 1 else "search", 12)
    return {"val_roundtrip_ade_12": rt.ade, "val_roundtrip_fde_12": rt.fde, "val_used_share_12": rt.used_share}


def _summary(metrics: dict) -> dict:
    """Metrics without the per-epoch history (kept short for the manifest)."""
    return {k: v for k, v in metrics.items() if k != "epochs"}


def build_tiny_checkpoint(out: str | Path, seed: int = 0, denoiser: str = "transformer") -> Path:
    """A tiny, fast model on synthetic walkers, for tests and smoke runs."""
    job = TrainJob(
        out=Path(out), data_dir=None,
        codec=CodecConfig(codebook_size=64, code_dim=32, top_codebook_size=16, hidden=64),
        policy=PolicyConfig(denoiser=denoiser, d_model=32, hidden=64, n_heads=2, n_bits=6),
        train=TrainConfig(seed=seed, codec_epochs=25, policy_epochs=20, batch_size=64, codec_lr=3e-3,
                          policy_lr=3e-3, max_batches_per_epoch=60, encode_beam=1, val_stride=1),
        inference_changes={"encode_beam": 1}, progress=False, synthetic_recordings=12)
    return run_training(job)
