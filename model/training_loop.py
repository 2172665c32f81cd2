"""The training loop of our policy and the baselines: ``fit`` around ``train_epoch`` and ``validation_loss``.

Every model trained here takes ``loss(feats, target, mask)`` batches of a ``Split``. ``fit`` runs AdamW
over the epochs with an optional weight EMA, a per-epoch learning-rate schedule (cosine or constant after
a linear warm-up), keeps the epoch of the lowest selection metric (by default the validation loss; our
policy can select by sampled minADE, ``model.diffusion.train``) and stops early after ``patience`` epochs
without a better one. The codec trains with its own loop (``model.codec.train``): it has no ``loss`` of
this shape, and selects by round-trip error.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm import tqdm

from model.data.truncation import random_truncation


@dataclass(frozen=True)
class Split:
    """One split's training tensors, as every model's ``loss(feats, target, mask)`` takes them."""

    feats: np.ndarray  # (N, obs, F) history features (numpy: truncated afresh each epoch)
    target: torch.Tensor  # (N, tau, n_bits) analog bits (ours), (N, T, 2) displacements, (N, tau) tokens
    mask: torch.Tensor  # (N, tau) or (N, T) True where real


@dataclass(frozen=True)
class FitPlan:
    """How ``fit`` trains. The defaults after ``seed`` are the plain recipe: cosine, no EMA, no early stop."""

    epochs: int
    lr: float  # AdamW's peak learning rate
    weight_decay: float
    batch_size: int
    max_batches: int  # per epoch at most (0: the whole split)
    seed: int  # shuffling, history truncation and the validation noise
    ema_decay: float = 0.0  # EMA of the weights, validated and kept instead of the last step's (0: off)
    lr_schedule: str = "cosine"  # per epoch, after the warm-up: "cosine" (to 0 at the last epoch) or "constant"
    lr_warmup_epochs: int = 0  # linear warm-up of the learning rate
    epoch_metric: str = "val_loss"  # the validation metric (lower is better) whose best epoch is kept
    patience: int = 0  # stop after this many epochs without a better ``epoch_metric`` (0: never)


@dataclass(frozen=True)
class FitResult:
    """What ``fit`` did: every epoch's record (epoch, loss, seconds, the validation metrics) and the kept one."""

    history: list[dict]
    best: dict  # the record of the epoch whose weights the model holds now

    def validation(self) -> dict:
        """The kept epoch's validation metrics (the ``val_*`` entries of its record)."""
        return {k: v for k, v in self.best.items() if k.startswith("val_")}

    def epoch_seconds(self) -> float:
        """Mean wall time of an epoch, validation included."""
        return round(float(np.mean([h["seconds"] for h in self.history])), 2)


def train_epoch(model: nn.Module, data: Split, opt: torch.optim.Optimizer, rng: np.random.Generator,
                batch_size: int, max_batches: int, min_history: int,
                after_step: Callable[[], None] | None = None) -> torch.Tensor:
    """One epoch of ``model.loss(feats, target, mask)`` over shuffled batches; returns the last batch's loss.

    A share ``model.cfg.history_dropout`` of the histories is truncated afresh each epoch (see
    ``random_truncation``). max_batches: 0 for the whole split. ``after_step`` runs after every optimiser
    step (the EMA update).
    """
    model.train()
    f = torch.as_tensor(random_truncation(data.feats, rng, model.cfg.history_dropout, min_history),
                        dtype=torch.float32)
    order = torch.as_tensor(rng.permutation(len(f)))
    n_batches = max(len(order) // batch_size, 1)
    if max_batches:
        n_batches = min(n_batches, max_batches)
    for b in range(n_batches):
        idx = order[b * batch_size:(b + 1) * batch_size]
        loss = model.loss(f[idx], data.target[idx], data.mask[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if after_step is not None:
            after_step()
    return loss


@torch.no_grad()
def validation_loss(model: nn.Module, data: Split, seed: int) -> float:
    """Mean loss on fixed noise, a stable number for picking the best epoch."""
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    f = torch.as_tensor(data.feats, dtype=torch.float32)
    losses = [float(model.loss(f[i:i + 1024], data.target[i:i + 1024], data.mask[i:i + 1024], gen))
              for i in range(0, len(f), 1024)]
    return float(np.mean(losses))


def ema_model(model: nn.Module, decay: float) -> AveragedModel | None:
    """An EMA copy of ``model`` (call ``update_parameters(model)`` after each step), or None when decay is 0.

    Buffers (fitted normalisers) are averaged too; they are constant during training, so they stay equal.
    """
    if decay <= 0:
        return None
    if not decay < 1:
        raise ValueError(f"ema_decay must be in [0, 1), got {decay}")
    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def lr_factor(epoch: int, epochs: int, schedule: str, warmup: int) -> float:
    """Learning-rate multiplier of an epoch: linear warm-up over ``warmup`` epochs, then cosine or constant."""
    if epoch < warmup:
        return (epoch + 1) / (warmup + 1)
    if schedule == "constant":
        return 1.0
    if schedule == "cosine":
        span = max(epochs - warmup, 1)
        return 0.5 * (1.0 + float(np.cos(np.pi * (epoch - warmup) / span)))
    raise ValueError(f"lr_schedule must be 'cosine' or 'constant', got {schedule!r}")


def lr_scheduler(opt: torch.optim.Optimizer, plan: FitPlan) -> torch.optim.lr_scheduler.LRScheduler:
    """The per-epoch learning-rate schedule of ``plan`` (stepped after each epoch)."""
    if plan.lr_schedule == "cosine" and not plan.lr_warmup_epochs:
        # torch's own cosine: the recipe every checkpoint so far was trained with, to the last bit
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(plan.epochs, 1))
    lr_factor(0, plan.epochs, plan.lr_schedule, plan.lr_warmup_epochs)  # a bad name fails here, not mid-run
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lambda e: lr_factor(e, plan.epochs, plan.lr_schedule, plan.lr_warmup_epochs))


def fit(model: nn.Module, train: Split, val: Split, plan: FitPlan, min_history: int, desc: str,
        progress: bool = True, validate: Callable[[nn.Module], dict] | None = None,
        refresh: Callable[[int], Split] | None = None) -> FitResult:
    """Train ``model`` in place and leave it holding the kept epoch's weights, in eval mode.

    ``refresh(epoch)`` gives that epoch's training split instead of ``train`` (a fresh draw of augmented
    data, e.g. noisy histories); it must not use the loop's generator, so that None changes nothing.

    ``validate(m)`` gives an epoch's validation metrics of ``m`` (the EMA copy when ``plan.ema_decay``),
    a dict that names ``plan.epoch_metric``; by default ``{"val_loss": validation_loss(m, val, plan.seed)}``.
    The caller seeds torch (``model.loss`` draws from its global generator) before building the model, so
    that the seed fixes the initial weights too.
    """
    if plan.epochs < 1:
        raise ValueError(f"fit needs at least one epoch, got {plan.epochs}")
    if validate is None:
        def validate(m: nn.Module) -> dict:
            return {"val_loss": validation_loss(m, val, plan.seed)}
    rng = np.random.default_rng(plan.seed)
    ema = ema_model(model, plan.ema_decay)
    opt = torch.optim.AdamW(model.parameters(), lr=plan.lr, weight_decay=plan.weight_decay)
    sched = lr_scheduler(opt, plan)
    kept = model if ema is None else ema.module  # the weights validated and kept
    best, best_state, history, stale = None, None, [], 0
    bar = tqdm(range(plan.epochs), desc=desc, disable=not progress)
    for epoch in bar:
        t0 = time.time()
        data = train if refresh is None else refresh(epoch)
        loss = train_epoch(model, data, opt, rng, plan.batch_size, plan.max_batches, min_history,
                           None if ema is None else lambda: ema.update_parameters(model))
        sched.step()
        metrics = validate(kept)
        if plan.epoch_metric not in metrics:
            raise ValueError(f"epoch_metric {plan.epoch_metric!r} is none of the validation metrics {sorted(metrics)}")
        record = {"epoch": epoch, "loss": float(loss.detach()), **metrics, "seconds": round(time.time() - t0, 2)}
        history.append(record)
        bar.set_postfix(loss=f"{record['loss']:.4f}", val=f"{record[plan.epoch_metric]:.4f}")
        if best is None or record[plan.epoch_metric] < best[plan.epoch_metric]:
            best, best_state, stale = record, copy.deepcopy(kept.state_dict()), 0
        else:
            stale += 1
            if plan.patience and stale >= plan.patience:
                break
    model.load_state_dict(best_state)
    model.eval()
    return FitResult(history, best)
