"""Variety fine-tuning: train the policy's served sampler so that K draws cover the truth (minimum over K).

The denoising loss makes each draw a sample of p(A | S), but a caller scores the best of K. The top leak-free
methods train for that directly: the minimum-over-K loss of Social GAN and LED, or MoFlow's IMLE. This module
fine-tunes a trained policy in that way, on the sampler a bundle serves with (deterministic DDIM from the
scaled start noise, threshold tokens, the code table), unguided. Three objectives:

- ``"chain"``: draw K per window with gradients through every DDIM step; the loss is min_k ADE +
  fde_weight * min_k FDE of the decoded draws. The forward values are the served tokens' chunks; the
  gradient is that of the expected chunk under the last step's code distribution (straight-through).
- ``"winner_codes"`` (IMLE): run the K chains without gradients, pick the draw nearest the truth, and train
  the denoiser at the states that winning chain visited to predict the true future's codes (cross-entropy).
- ``"winner_points"`` (IMLE in trajectory space): the same winner, but the loss is the error of its last
  state's expected chunks, chained to world points, against the truth.

With ``trains="shaper"`` the policy stays frozen and the same objectives train a ``NoiseShaper`` in front of
it instead (the start noise it is given is moved before the chain; gradients reach it through the chain).
``trains="set_shaper"`` trains a ``SetNoiseShaper``, which moves each window's K start noises together.

Measured on ETH/UCY neither helps (``scripts/variety_finetune.py``, results in ``scripts/results/variety/``): no
bundle is trained with it. It stays as a tested tool for that experiment.
"""

from __future__ import annotations

import contextlib
import copy
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from model.codec.chunking import ChunkGeometry, decode_soft, decode_tokens, start_frame
from model.config import DataConfig
from model.data.windows import Windows
from model.diffusion.bits import bit2int, int2bit
from model.diffusion.history import random_truncation, window_features
from model.diffusion.noise_shaper import NoiseShaper, SetNoiseShaper
from model.diffusion.policy import ActionPolicy, require_code_logits
from model.diffusion.sampler import ddim_visits
from model.diffusion.selection import ValSet, val_min_ade
from model.diffusion.train import window_tokens

VARIETY_STREAM = 17  # the fine-tune's own random stream (window order, truncation), next to the seed
OBJECTIVES = ("chain", "winner_codes", "winner_points")
# What a fine-tune changes: the policy's weights, or a start-noise shaper before it (one draw at a time, or
# each window's K draws together).
TRAINS = ("policy", "shaper", "set_shaper")
SET_SHAPER_HEADS = 4  # attention heads of a set shaper


@dataclass(frozen=True)
class VarietyPlan:
    """How ``finetune_variety`` trains; ``ddim_steps`` and ``noise_scale`` are the sampler it trains for."""

    objective: str = "winner_points"  # one of OBJECTIVES
    trains: str = "policy"  # one of TRAINS
    shaper_hidden: int = 256  # width of the shaper's hidden layers (trains="shaper" or "set_shaper")
    epochs: int = 2
    lr: float = 1e-4  # AdamW, constant: a fine-tune of a trained policy
    samples: int = 20  # K draws per window
    batch_size: int = 32  # windows per step (each K draws)
    max_batches: int = 100  # steps per epoch
    ddim_steps: int = 5
    noise_scale: float = 1.0  # std of the start noise, as InferenceConfig.noise_scale
    fde_weight: float = 1.0  # how FDE counts beside ADE, in the loss and in picking the winner
    last_states: int = 0  # winner_codes: train at the winner's last n states only (0: all it visited)
    ddpm_weight: float = 0.0  # plus this times the policy's own denoising loss on the same windows
    short_tokens: int = 3  # the short forecast trained beside max_tokens (the service's default_tokens)
    val_windows: int = 500  # validation windows scored after each epoch (0: all)
    seed: int = 0

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.trains not in TRAINS:
            raise ValueError(f"trains must be one of {TRAINS}, got {self.trains!r}")
        if self.shaper_hidden < 1:
            raise ValueError("shaper_hidden must be >= 1")
        if self.trains == "set_shaper" and self.shaper_hidden % SET_SHAPER_HEADS:
            raise ValueError(f"a set shaper's shaper_hidden must be a multiple of {SET_SHAPER_HEADS} (its heads)")
        if self.epochs < 0 or self.samples < 1 or self.batch_size < 1 or self.max_batches < 1:
            raise ValueError("epochs must be >= 0 and samples, batch_size, max_batches >= 1")
        if not self.lr > 0 or self.fde_weight < 0 or self.ddpm_weight < 0 or self.last_states < 0:
            raise ValueError("lr must be > 0 and fde_weight, ddpm_weight, last_states >= 0")


def chain_states(policy: ActionPolicy, cond: torch.Tensor, init: torch.Tensor,
                 ddim_steps: int) -> tuple[list[int], list[torch.Tensor], torch.Tensor]:
    """The served DDIM chain from start noise ``init (B, tau, n_bits)`` given encodings ``cond (B, d)``.

    Returns the steps k it visits, the state A_k ``(B, tau, n_bits)`` fed to the denoiser at each, and the
    final bits ``(B, tau, n_bits)``: ``reverse_sample``'s output for this noise (unguided, threshold tokens).
    Differentiable when called with gradients on.
    """
    sched, ks = policy.schedule, ddim_visits(policy.schedule.steps, ddim_steps)
    a, states = init, []
    for i, k in enumerate(ks):
        states.append(a)
        k_b = torch.full((a.shape[0],), k, dtype=torch.long)
        a = sched.ddim_step(policy.denoise(cond, a, k_b), k, ks[i + 1] if i + 1 < len(ks) else -1, a, "sample",
                            clip=1.0).mean
    return ks, states, a


def expected_points(policy: ActionPolicy, cond: torch.Tensor, state: torch.Tensor, k: int, table: torch.Tensor,
                    frame: tuple[np.ndarray, np.ndarray, np.ndarray], geo: ChunkGeometry,
                    straight_through: bool) -> torch.Tensor:
    """World points ``(B, tau*c, 2)`` of the last step's code distribution at ``state (B, tau, n_bits)``.

    The expected chunk under the code probabilities, chained from the start frames; with
    ``straight_through`` the forward values are the threshold tokens' chunks (what serving decodes).
    """
    probs = torch.softmax(policy.code_logits(cond, state, torch.full((state.shape[0],), k, dtype=torch.long)), -1)
    chunks = torch.einsum("btn,ncd->btcd", probs, table)
    if straight_through:
        hard = table[bit2int((probs @ policy.code_bits).detach())]  # the threshold rule of the last step
        chunks = chunks + (hard - chunks).detach()
    return decode_soft(frame, chunks, geo)


def point_errors(points: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """Per-step errors ``(B, K, T)`` (m) of draws ``(B*K, T, 2)`` against futures ``(B, T, 2)``."""
    b, t = future.shape[:2]
    return (points.reshape(b, -1, t, 2) - future[:, None]).norm(dim=-1)


def winners(points: np.ndarray, future: np.ndarray, fde_weight: float) -> np.ndarray:
    """Per window, the draw nearest the truth (least ADE + fde_weight * FDE); (B*K, T, 2), (B, T, 2) -> (B,)."""
    err = point_errors(torch.as_tensor(points), torch.as_tensor(future)).numpy()
    return (err.mean(-1) + fde_weight * err[..., -1]).argmin(1)


@dataclass(frozen=True)
class _Batch:
    feats: torch.Tensor  # (B, obs, F)
    history: np.ndarray  # (B, T_obs, 2)
    future: torch.Tensor  # (B, tau*c, 2)
    tokens: torch.Tensor  # (B, tau) the true future's codes
    init: torch.Tensor  # (B*K, tau, n_bits) start noise


def _loss(policy: ActionPolicy, batch: _Batch, table: np.ndarray, table_t: torch.Tensor, geo: ChunkGeometry,
          plan: VarietyPlan, shaper: nn.Module | None = None) -> torch.Tensor:
    """One step's loss under ``plan.objective`` (see the module docstring); ``shaper``: moves the start noise."""
    k_draws = plan.samples
    cond = policy.encode_history(batch.feats)
    cond_k = cond.repeat_interleave(k_draws, 0)  # one row per draw
    frames = start_frame(np.repeat(batch.history, k_draws, 0), geo)
    init = batch.init if shaper is None else shaper(cond_k, batch.init)
    if plan.objective == "chain":
        ks, states, _ = chain_states(policy, cond_k, init, plan.ddim_steps)
        points = expected_points(policy, cond_k, states[-1], ks[-1], table_t, frames, geo, straight_through=True)
        err = point_errors(points, batch.future)
        loss = (err.mean(-1).min(1).values + plan.fde_weight * err[..., -1].min(1).values).mean()
    else:
        with torch.no_grad():
            ks, states, bits = chain_states(policy, cond_k, init, plan.ddim_steps)
        points = decode_tokens(np.repeat(batch.history, k_draws, 0), bit2int(bits).numpy(), table, geo)
        b = len(batch.history)
        win = torch.as_tensor(np.arange(b) * k_draws + winners(points, batch.future.numpy(), plan.fde_weight))
        if shaper is None:
            states = [a[win] for a in states]
        else:  # the winners' chains again, now with gradients back to the shaper
            ks, states, _ = chain_states(policy, cond, init[win], plan.ddim_steps)
        if plan.objective == "winner_points":
            points = expected_points(policy, cond, states[-1], ks[-1], table_t, start_frame(batch.history, geo),
                                     geo, straight_through=False)
            err = point_errors(points, batch.future)[:, 0]
            loss = (err.mean(-1) + plan.fde_weight * err[:, -1]).mean()
        else:
            pairs = list(zip(ks, states))[-plan.last_states:] if plan.last_states else list(zip(ks, states))
            loss = sum(F.cross_entropy(policy.code_logits(cond, a, torch.full((b,), k, dtype=torch.long))
                                       .flatten(0, 1), batch.tokens.flatten()) for k, a in pairs) / len(pairs)
    if plan.ddpm_weight:
        bits_true = int2bit(batch.tokens, policy.cfg.n_bits)
        loss = loss + plan.ddpm_weight * policy.loss(batch.feats, bits_true, torch.ones(batch.tokens.shape,
                                                                                          dtype=torch.bool))
    return loss


def _new_shaper(policy: ActionPolicy, plan: VarietyPlan) -> nn.Module | None:
    """The untrained shaper ``plan.trains`` names, sized for ``policy`` (None when the policy itself trains).

    Its initial weights come from ``plan.seed``, not from the global generator, so a fine-tune is repeatable.
    """
    if plan.trains == "policy":
        return None
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(plan.seed)
        if plan.trains == "shaper":
            return NoiseShaper(policy.cfg, plan.shaper_hidden)
        return SetNoiseShaper(policy.cfg, plan.shaper_hidden, plan.samples, SET_SHAPER_HEADS)


@contextlib.contextmanager
def _frozen(module: nn.Module | None):
    """No gradients for ``module``'s trainable parameters inside the block (None: nothing); restored after,
    also when the block raises, so a failed fine-tune leaves the policy trainable."""
    params = [] if module is None else [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def finetune_variety(policy: ActionPolicy, train: Windows, val: Windows, table: np.ndarray, geo: ChunkGeometry,
                     plan: VarietyPlan, dc: DataConfig, progress: bool = True) -> dict:
    """Fine-tune ``policy`` in place on ``train``; keep the epoch (0: the start) of the least val minADE + minFDE.

    train: the policy's training windows (world frame, variable futures); val: its validation windows, of which
    ``plan.val_windows`` with full 12-step futures are scored after every epoch. Each step trains 3 tokens, or,
    every other step, ``max_tokens`` on windows with futures that long. Returns the kept epoch, every epoch's
    record (``variety_history``) and, when ``plan.trains`` is a shaper, the kept ``NoiseShaper`` or
    ``SetNoiseShaper`` (``noise_shaper``; the policy is then left as it was).
    """
    require_code_logits(policy.cfg)
    rng = np.random.default_rng([plan.seed, VARIETY_STREAM])
    gen = torch.Generator().manual_seed(plan.seed)
    feats = window_features(train, dc)
    vs = ValSet.build(window_features(val, dc), val.history, val.future, val.future_len, 12, plan.val_windows)
    tokens, _ = window_tokens(train, table, geo, policy.cfg.max_tokens, 1)  # the policy's own targets
    table_t = torch.as_tensor(table, dtype=torch.float32)
    c, n_long = geo.chunk_steps, policy.cfg.max_tokens
    n_short = min(plan.short_tokens, n_long)
    short_idx = np.nonzero(train.future_len >= n_short * c)[0]
    long_idx = np.nonzero(train.future_len >= n_long * c)[0]
    shaper = _new_shaper(policy, plan)
    trained = policy if shaper is None else shaper
    opt = torch.optim.AdamW(trained.parameters(), lr=plan.lr, weight_decay=0.0)
    def validate() -> tuple[float, float]:  # the served sampler, unguided, on fixed noise
        return val_min_ade(policy, vs, table, geo, plan.samples, plan.seed, plan.ddim_steps, plan.noise_scale,
                           shaper)

    with _frozen(policy if shaper is not None else None):  # a shaper learns in front of the policy as it is
        ade, fde = validate()
        log = [{"epoch": 0, "val_min_ade": ade, "val_min_fde": fde}]
        best_state = copy.deepcopy(trained.state_dict())
        for epoch in range(1, plan.epochs + 1):
            t0 = time.time()
            trained.train()
            f_all = random_truncation(feats, rng, policy.cfg.history_dropout, dc.min_history)
            losses = []
            bar = tqdm(range(plan.max_batches), desc=f"variety {epoch}/{plan.epochs}", disable=not progress)
            for step in bar:
                long = n_long > n_short and len(long_idx) >= plan.batch_size and step % 2 == 1
                pool = long_idx if long else short_idx
                idx = rng.choice(pool, min(plan.batch_size, len(pool)), replace=False)
                tau = n_long if long else n_short
                init = torch.randn((len(idx) * plan.samples, tau, policy.cfg.n_bits), generator=gen) * plan.noise_scale
                batch = _Batch(torch.as_tensor(f_all[idx], dtype=torch.float32), train.history[idx],
                               torch.as_tensor(train.future[idx, :tau * c], dtype=torch.float32),
                               torch.as_tensor(tokens[idx, :tau]), init)
                loss = _loss(policy, batch, table, table_t, geo, plan, shaper)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(trained.parameters(), 1.0)
                opt.step()
                losses.append(float(loss.detach()))
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
            ade, fde = validate()
            log.append({"epoch": epoch, "loss": float(np.mean(losses)), "val_min_ade": ade, "val_min_fde": fde,
                        "seconds": round(time.time() - t0, 1)})
            if ade + fde < min(r["val_min_ade"] + r["val_min_fde"] for r in log[:-1]):
                best_state = copy.deepcopy(trained.state_dict())
        trained.load_state_dict(best_state)
        trained.eval()
        policy.eval()
    kept = min(log, key=lambda r: r["val_min_ade"] + r["val_min_fde"])
    return {"variety_best_epoch": kept["epoch"], "variety_val_min_ade": kept["val_min_ade"],
            "variety_val_min_fde": kept["val_min_fde"], "variety_history": log, "noise_shaper": shaper}
