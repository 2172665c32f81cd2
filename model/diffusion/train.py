"""Stage 2: train the action diffusion policy on tokens of the true futures (closed-loop encoding).

The loop is ``model.training_loop.fit``, shared with the baselines; here: the policy's targets, its plan
from ``TrainConfig`` and its validation metrics (minADE@K of samples when they choose the epoch).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from model.codec.chunking import ChunkGeometry, encode_search
from model.config import EPOCH_METRICS, DataConfig, PolicyConfig, TrainConfig
from model.data.windows import Windows
from model.diffusion.bits import int2bit
from model.diffusion.epoch_choice import ValSet, val_min_ade
from model.diffusion.history import window_features
from model.diffusion.policy import ActionPolicy
from model.training_loop import FitPlan, Split, fit, validation_loss

NOISE_STREAM = 13  # the history noise's own random stream, next to the seed


def window_tokens(windows: Windows, table: np.ndarray, geo: ChunkGeometry, max_tokens: int,
                  beam: int) -> tuple[np.ndarray, np.ndarray]:
    """Tokens (N, max_tokens) of every window's future and the mask (N, max_tokens) of real ones."""
    c = geo.chunk_steps
    n_tok = np.minimum(windows.future_len // c, max_tokens)
    tokens = np.zeros((len(windows), max_tokens), np.int64)
    for k in np.unique(n_tok):
        sel = np.nonzero(n_tok == k)[0]
        if k > 0:
            tokens[sel, :k] = encode_search(windows.history[sel], windows.future[sel, :k * c], table, geo, beam)
    return tokens, np.arange(max_tokens)[None] < n_tok[:, None]


def policy_split(windows: Windows, dc: DataConfig, table: np.ndarray, geo: ChunkGeometry, pc: PolicyConfig,
                 beam: int) -> Split:
    """Features (N, obs, F), analog bits (N, tau, n_bits) of the closed-loop tokens and their mask (N, tau)."""
    tokens, mask = window_tokens(windows, table, geo, pc.max_tokens, beam)
    return Split(window_features(windows, dc), int2bit(torch.as_tensor(tokens), pc.n_bits), torch.as_tensor(mask))


def policy_plan(tc: TrainConfig) -> FitPlan:
    """The policy's training plan from its ``TrainConfig``."""
    return FitPlan(tc.policy_epochs, tc.policy_lr, tc.weight_decay, tc.batch_size, tc.max_batches_per_epoch, tc.seed,
                   ema_decay=tc.ema_decay, lr_schedule=tc.lr_schedule, lr_warmup_epochs=tc.lr_warmup_epochs,
                   epoch_metric=tc.epoch_metric, patience=tc.patience)


def _validate(model: ActionPolicy, val: Split, val_set: ValSet | None, table: np.ndarray, geo: ChunkGeometry,
              tc: TrainConfig) -> dict:
    """This epoch's validation metrics: the denoising loss, and minADE/minFDE@K when they choose the epoch."""
    out = {"val_loss": validation_loss(model, val, tc.seed)}
    if val_set is not None:
        ade, fde = val_min_ade(model, val_set, table, geo, tc.epoch_metric_samples, tc.seed)
        out["val_min_ade"], out["val_min_fde"] = ade, fde
    return out


def train_policy(pc: PolicyConfig, dc: DataConfig, train: Windows, val: Windows, table: np.ndarray,
                 geo: ChunkGeometry, tc: TrainConfig, beam: int = 1, progress: bool = True,
                 noisy_train: Callable[[np.random.Generator], Windows] | None = None) -> tuple[ActionPolicy, dict]:
    """Train a policy; keep the epoch with the best ``tc.epoch_metric`` on val (of the EMA weights when on).

    Stops early after ``tc.patience`` epochs without improvement (0: never). ``noisy_train(rng)`` draws
    ``train`` with noisy histories (``model.train.noisy_history_windows``), a fresh draw each epoch; it is
    required when ``tc.history_noise_m`` > 0 and must be None otherwise. Validation stays clean.
    """
    if tc.epoch_metric not in EPOCH_METRICS:
        raise ValueError(f"epoch_metric must be one of {EPOCH_METRICS}, got {tc.epoch_metric!r}")
    if (tc.history_noise_m > 0) != (noisy_train is not None):
        raise ValueError(f"history_noise_m {tc.history_noise_m} needs noisy training windows, and only it does")
    torch.manual_seed(tc.seed)  # before the policy is built: the seed fixes its initial weights too
    tr, va = policy_split(train, dc, table, geo, pc, beam), policy_split(val, dc, table, geo, pc, beam)
    val_set = None
    if tc.epoch_metric == "val_min_ade":
        val_set = ValSet.build(va.feats, val.history, val.future, val.future_len, 12, tc.epoch_metric_windows)
    policy = ActionPolicy(pc)
    policy.normalizer.fit(torch.as_tensor(tr.feats, dtype=torch.float32))  # the clean features' statistics
    refresh = None
    if noisy_train is not None:
        noise_rng = np.random.default_rng([tc.seed, NOISE_STREAM])  # shuffling and truncation keep their stream

        def refresh(epoch: int) -> Split:
            # The target tokens are encoded again after the *noisy* history: decoded from its last point and
            # heading, they follow the true future. A caller's tracker sends a noisy last position and the
            # forecast is anchored there, so the policy learns to reach the true future from noisy inputs;
            # tokens of the clean anchor would carry the anchor's noise into every forecast.
            return policy_split(noisy_train(noise_rng), dc, table, geo, pc, beam)

    result = fit(policy, tr, va, policy_plan(tc), dc.min_history, "policy", progress,
                 lambda model: _validate(model, va, val_set, table, geo, tc), refresh)
    return policy, {**result.validation(), "best_epoch": result.best["epoch"], "epochs_run": len(result.history),
                    "epochs": result.history}
