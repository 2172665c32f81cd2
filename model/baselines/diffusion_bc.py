"""Continuous Diffusion-BC: a DDPM over the future trajectory itself, no codec.

1. Representation. The future p_1..p_T in the agent frame of its history (origin at the last point,
   x along its heading; ``model.frames.agent_frame``) as per-step displacements d_t = p_t - p_{t-1}
   (p_0 = 0), normalised per coordinate by a fitted ``Normalizer``. T = num_tokens * chunk_steps, so
   that a request asks for as many steps as our model returns.
2. Model. The policy's history encoder (``model.diffusion.history.HistoryEncoder``) and its Transformer denoiser
   (``model.diffusion.denoiser.TransformerDenoiser``, 2 blocks) over time steps instead of tokens: each step's
   2 normalised coordinates take the place of a token's analog bits.
3. Training. epsilon-prediction, the loss of DDPM eq. (14) (Ho et al. 2020) on the real steps.
4. Back to the world. ``to_world`` undoes 1 differentiably (cumulative sum, rotation, translation),
   which is what reachability guidance decodes through.
5. Sampling. Our sampler (``model.diffusion.sampler.reverse_sample``), DDPM ancestral steps with the
   clean estimate clamped to ``clip_sample`` normalised units, and reachability guidance by a
   ``GuidancePlan`` as for our policy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from model.config import PolicyConfig
from model.diffusion.denoiser import TransformerDenoiser
from model.diffusion.history import HistoryEncoder, Normalizer
from model.diffusion.schedule import DDPMSchedule
from model.frames import agent_frame, to_frame

KIND = "diffusion-bc"

# Diffusion-BC's guidance plan, written into the inference config of every checkpoint train-baseline makes:
# the gradient at the clean estimate on the last 5 steps (as ours), with the gain that makes scale 1 its tuned
# strength, as guide_gain does for ours (Algorithm 1's provisional plan did not help it at any scale; see
# scripts/NOTES.md). Older checkpoints keep the plan they had.
GUIDANCE_PLAN = {"guide_point": "pred_x0", "guide_last_steps": 5, "guide_gain": 10.0}


@dataclass(frozen=True)
class DiffusionBCConfig:
    d_model: int = 128  # width of the history encoding and of the transformer
    hidden: int = 256  # width of the history encoder's MLP
    n_heads: int = 4  # attention heads
    n_layers: int = 2  # transformer blocks over the time steps (as the policy's denoiser)
    diffusion_steps: int = 10  # K, squared-cosine schedule
    max_steps: int = 24  # longest future, in time steps, the model samples
    chunk_steps: int = 4  # steps per requested token (num_tokens * chunk_steps are sampled)
    obs_steps: int = 8  # history points seen
    context_dim: int = 8  # social context features per history step
    history_dropout: float = 0.5  # share of training windows whose history is truncated
    clip_sample: float = 5.0  # clamp of the predicted clean sample, normalised units (0: none)


def denoiser_config(cfg: DiffusionBCConfig) -> PolicyConfig:
    """The policy denoiser's config for time steps: 2 'bits' (x, y) per position, max_steps positions."""
    return PolicyConfig(denoiser="transformer", d_model=cfg.d_model, n_heads=cfg.n_heads, n_layers=cfg.n_layers,
                        diffusion_steps=cfg.diffusion_steps, max_tokens=cfg.max_steps, n_bits=2,
                        prediction="epsilon", obs_steps=cfg.obs_steps, context_dim=cfg.context_dim)


class DiffusionBC(nn.Module):
    """p(future | history) as a DDPM over normalised agent-frame displacements ``(B, T, 2)``."""

    def __init__(self, cfg: DiffusionBCConfig):
        super().__init__()
        self.cfg = cfg
        self.history = HistoryEncoder(cfg.obs_steps, cfg.context_dim, cfg.hidden, cfg.d_model)
        self.future_norm = Normalizer(2)
        self.denoiser = TransformerDenoiser(denoiser_config(cfg))
        self.schedule = DDPMSchedule(cfg.diffusion_steps)

    def encode_history(self, feats: torch.Tensor) -> torch.Tensor:
        """History encoding ``(B, d_model)`` of features ``(B, obs_steps, feature_dim(context_dim))``."""
        return self.history(feats)

    def denoise(self, cond: torch.Tensor, x_k: torch.Tensor, k: torch.Tensor,
                pad_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted noise ``(B, T, 2)``: cond (B, d), x_k (B, T, 2), k (B,) long, pad_mask (B, T) True = padded."""
        return self.denoiser(cond, x_k, k, pad_mask)

    @property
    def output_kind(self) -> str:
        """How the sampler (``model.diffusion.sampler.reverse_sample``) reads ``denoise``: predicted noise."""
        return "epsilon"

    @property
    def clip_sample(self) -> float | None:
        """Clamp of the sampler's clean estimate, in normalised units (None: none)."""
        return self.cfg.clip_sample or None

    def loss(self, feats: torch.Tensor, disp: torch.Tensor, mask: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """epsilon-prediction loss on real steps: feats (B, obs, F), disp (B, T, 2) meters, mask (B, T) bool."""
        x0 = self.future_norm(disp) * mask[..., None]
        k = torch.randint(0, self.cfg.diffusion_steps, (x0.shape[0],), generator=generator)
        noise = torch.randn(x0.shape, generator=generator)
        x_k = self.schedule.add_noise(x0, noise, k) * mask[..., None]
        eps = self.denoise(self.encode_history(feats), x_k, k, ~mask)
        err = ((eps - noise) ** 2).mean(-1) * mask
        return err.sum() / mask.sum().clamp(min=1)

    def to_world(self, x: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
        """World points ``(B, T, 2)`` of normalised displacements x (B, T, 2); origin (B, 2), heading (B,).

        Differentiable in x (the guidance decodes through it).
        """
        disp = x * self.future_norm.std + self.future_norm.mean
        local = torch.cumsum(disp, 1)
        c, s = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
        world = torch.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1)
        return world + origin[:, None]


def agent_frames(histories: list[np.ndarray], min_step: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Agent frames of histories of any lengths: origin (B, 2), heading (B,) as float32 tensors."""
    parts = [agent_frame(h[None], min_step) for h in histories]
    origin = np.concatenate([p[0] for p in parts])
    heading = np.concatenate([p[1] for p in parts])
    return torch.as_tensor(origin, dtype=torch.float32), torch.as_tensor(heading, dtype=torch.float32)


def future_displacements(history: np.ndarray, future: np.ndarray, future_len: np.ndarray,
                         min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Training targets: agent-frame displacements ``(N, F, 2)`` (0 where missing) and the mask ``(N, F)``.

    history (N, obs, 2), future (N, F, 2) NaN after future_len (N,), as ``model.data.windows.Windows``.
    """
    origin, heading = agent_frame(history, min_step)
    local = to_frame(future, origin, heading)
    prev = np.concatenate([np.zeros_like(local[:, :1]), local[:, :-1]], 1)
    mask = np.arange(future.shape[1])[None] < future_len[:, None]
    disp = np.where(mask[..., None], local - prev, 0.0)
    return disp, mask
