"""Action diffusion policy (paper §IV-B): a history encoder, a denoiser and the training loss.

The history encoder and its features are ``model.diffusion.history``'s, shared with the baselines.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.config import PolicyConfig
from model.diffusion.bits import bit2int, int2bit
from model.diffusion.denoiser import build_denoiser
from model.diffusion.history import HistoryEncoder
from model.diffusion.schedule import DDPMSchedule

# The history encoder's weights keep the names they had in checkpoints from before it was shared with
# the baselines (module name -> saved name), so that those checkpoints, the shipped one included, load.
_SAVED_NAMES = (("history.normalizer.", "normalizer."), ("history.mlp.", "history_encoder."))


def _rename_keys(state: dict, prefix: str, pairs) -> None:
    """Rename, in place, the keys of ``state`` under ``prefix`` that start with a pair's first name."""
    for key in list(state):
        for old, new in pairs:
            if key.startswith(prefix + old):
                state[prefix + new + key[len(prefix + old):]] = state.pop(key)
                break


def require_code_logits(cfg: PolicyConfig) -> None:
    """ValueError unless a policy of ``cfg`` outputs code logits (prediction "codes"); both policies ask it."""
    if cfg.prediction != "codes":
        raise ValueError(f"code logits need prediction 'codes', this policy predicts {cfg.prediction!r}")


class ActionPolicy(nn.Module):
    """p(A | S) as a conditional DDPM over analog bits."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.history = HistoryEncoder(cfg.obs_steps, cfg.context_dim, cfg.hidden, cfg.d_model)
        self.denoiser = build_denoiser(cfg)
        self.schedule = DDPMSchedule(cfg.diffusion_steps)
        # Bits of every code in {-1, 1}; derived, so not saved in the checkpoint.
        self.register_buffer("code_bits", int2bit(torch.arange(2 ** cfg.n_bits), cfg.n_bits), persistent=False)
        self.register_state_dict_post_hook(
            lambda module, state, prefix, meta: _rename_keys(state, prefix, _SAVED_NAMES))
        self.register_load_state_dict_pre_hook(
            lambda module, state, prefix, *rest: _rename_keys(state, prefix, [(n, o) for o, n in _SAVED_NAMES]))

    @property
    def normalizer(self) -> nn.Module:
        """The history features' fitted normaliser."""
        return self.history.normalizer

    def encode_history(self, feats: torch.Tensor) -> torch.Tensor:
        """History encoding ``(B, d_model)`` of features ``(B, obs_steps, feature_dim)``."""
        return self.history(feats)

    def denoise(self, cond: torch.Tensor, a_k: torch.Tensor, k: torch.Tensor,
                pad_mask: torch.Tensor | None = None) -> torch.Tensor:
        """The denoiser's prediction in bit space (B, tau, n_bits): noise for "epsilon", clean bits otherwise.

        With "codes" the network gives per-token code logits and the clean bits are their expectation,
        softmax(logits) @ bits(code): the posterior mean E[A_0 | A_k, S] has exactly that form.
        """
        out = self.denoiser(cond, a_k, k, pad_mask)
        if self.cfg.prediction != "codes":
            return out
        return torch.softmax(out, -1) @ self.code_bits

    def code_logits(self, cond: torch.Tensor, a_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """The per-token code logits (B, tau, n_codes) that ``denoise`` takes the expectation of ("codes" only)."""
        require_code_logits(self.cfg)
        return self.denoiser(cond, a_k, k)

    @property
    def output_kind(self) -> str:
        """How the sampler reads ``denoise``: "epsilon" or "sample" (clean bits)."""
        return "epsilon" if self.cfg.prediction == "epsilon" else "sample"

    @property
    def clip_sample(self) -> float:
        """Clamp of the sampler's clean estimate: analog bits live in [-1, 1]."""
        return 1.0

    def loss(self, feats: torch.Tensor, bits: torch.Tensor, token_mask: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """The DDPM loss of paper eq. (8) on valid tokens (cross-entropy on the true code for "codes").

        feats (B, obs, F); bits (B, tau, n_bits) in {-1, 1}; token_mask (B, tau) True where the token is real.
        """
        b = bits.shape[0]
        k = torch.randint(0, self.cfg.diffusion_steps, (b,), generator=generator)
        noise = torch.randn(bits.shape, generator=generator)
        a_k = self.schedule.add_noise(bits, noise, k) * token_mask[..., None]
        if self.cfg.prediction == "codes":
            logits = self.denoiser(self.encode_history(feats), a_k, k, ~token_mask)
            err = F.cross_entropy(logits.flatten(0, 1), bit2int(bits).flatten(), reduction="none")
            err = err.view(token_mask.shape) * token_mask
        else:
            out = self.denoise(self.encode_history(feats), a_k, k, ~token_mask)
            target = bits if self.cfg.prediction == "sample" else noise
            err = ((out - target) ** 2).mean(-1) * token_mask
        return err.sum() / token_mask.sum().clamp(min=1)
