"""A start-noise shaper: a small network that moves the sampler's start noise A_K before the reverse loop.

Why: the served sampler (deterministic DDIM) is a fixed map from start noise to tokens, so a learned map
g(S, z) in front of it changes which futures the K draws land on without touching the policy. Trained for
the best of K (``model.diffusion.variety`` with ``trains="shaper"``), it is LED's and MoFlow's idea of a
generator trained for sets, on top of a likelihood-trained policy. Each draw still gets its own noise z, so
draws stay independent given the history. Its last layer starts at zero, so an untrained shaper is the
identity and the sampler is unchanged. Measured on ETH/UCY it does not help (``scripts/results/variety/``):
no bundle carries one.
"""

from __future__ import annotations

import torch
from torch import nn

from model.config import PolicyConfig


class NoiseShaper(nn.Module):
    """g(S, z) = z + MLP([S, z padded to max_tokens, one-hot of tau]); S (B, d_model), z (B, tau, n_bits)."""

    def __init__(self, cfg: PolicyConfig, hidden: int = 256):
        super().__init__()
        self.max_tokens, self.n_bits = cfg.max_tokens, cfg.n_bits
        width = cfg.max_tokens * cfg.n_bits
        self.net = nn.Sequential(nn.Linear(cfg.d_model + width + cfg.max_tokens, hidden), nn.GELU(),
                                 nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, width))
        nn.init.zeros_(self.net[-1].weight)  # the identity until trained
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, cond: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
        """Shaped start noise ``(B, tau, n_bits)`` of ``init (B, tau, n_bits)`` given encodings ``cond (B, d)``."""
        b, tau, n_bits = init.shape
        full = init.new_zeros(b, self.max_tokens, n_bits)
        full[:, :tau] = init
        horizon = init.new_zeros(b, self.max_tokens)
        horizon[:, tau - 1] = 1.0  # the same z means another future at another horizon
        delta = self.net(torch.cat([cond, full.flatten(1), horizon], 1)).view(b, self.max_tokens, n_bits)
        return init + delta[:, :tau]
