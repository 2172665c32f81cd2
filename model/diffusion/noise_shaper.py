"""A start-noise shaper: a small network that moves the sampler's start noise A_K before the reverse loop.

Why: the served sampler (deterministic DDIM) is a fixed map from start noise to tokens, so a learned map
g(S, z) in front of it changes which futures the K draws land on without touching the policy. Trained for
the best of K (``model.diffusion.variety`` with ``trains="shaper"``), it is LED's and MoFlow's idea of a
generator trained for sets, on top of a likelihood-trained policy. Each draw still gets its own noise z, so
draws stay independent given the history. Its last layer starts at zero, so an untrained shaper is the
identity and the sampler is unchanged. Measured on ETH/UCY it does not help (``scripts/results/variety/``):
no bundle carries one.

``SetNoiseShaper`` sees the K start noises of one window together (self-attention over the set), as LED's
initialiser does, so it can spread them apart deliberately; its draws are then no longer independent.
"""

from __future__ import annotations

import torch
from torch import nn

from model.config import PolicyConfig


def _shaper_input(cond: torch.Tensor, init: torch.Tensor, max_tokens: int) -> torch.Tensor:
    """Rows ``(B, d + max_tokens*n_bits + max_tokens)``: encodings, noise padded to max_tokens, one-hot tau."""
    b, tau, n_bits = init.shape
    full = init.new_zeros(b, max_tokens, n_bits)
    full[:, :tau] = init
    horizon = init.new_zeros(b, max_tokens)
    horizon[:, tau - 1] = 1.0  # the same z means another future at another horizon
    return torch.cat([cond, full.flatten(1), horizon], 1)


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
        delta = self.net(_shaper_input(cond, init, self.max_tokens)).view(b, self.max_tokens, n_bits)
        return init + delta[:, :tau]


class SetNoiseShaper(nn.Module):
    """g(S, z_1..z_K)_k = z_k + MLP([h_k, attention of h_k over h_1..h_K]), h_k = MLP([S, z_k, tau]).

    The rows come in consecutive groups of ``samples``, one window's K draws each (as the sampler repeats
    encodings), and each group is shaped together; the last layer starts at zero (the identity).
    """

    def __init__(self, cfg: PolicyConfig, hidden: int = 256, samples: int = 20, heads: int = 4):
        super().__init__()
        if hidden % heads:
            raise ValueError(f"hidden ({hidden}) must be a multiple of heads ({heads})")
        self.max_tokens, self.n_bits, self.samples = cfg.max_tokens, cfg.n_bits, samples
        width = cfg.max_tokens * cfg.n_bits
        self.embed = nn.Sequential(nn.Linear(cfg.d_model + width + cfg.max_tokens, hidden), nn.GELU(),
                                   nn.Linear(hidden, hidden))
        self.mix = nn.MultiheadAttention(hidden, heads, batch_first=True)
        self.out = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.GELU(), nn.Linear(hidden, width))
        nn.init.zeros_(self.out[-1].weight)  # the identity until trained
        nn.init.zeros_(self.out[-1].bias)

    def forward(self, cond: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
        """Shaped start noise ``(B*K, tau, n_bits)`` of ``init (B*K, tau, n_bits)``, ``cond (B*K, d)``, K = samples."""
        rows, tau, n_bits = init.shape
        if rows % self.samples:
            raise ValueError(f"{rows} rows are not groups of {self.samples} draws")
        h = self.embed(_shaper_input(cond, init, self.max_tokens)).view(rows // self.samples, self.samples, -1)
        mixed, _ = self.mix(h, h, h, need_weights=False)
        delta = self.out(torch.cat([h, mixed], -1)).view(rows, self.max_tokens, n_bits)
        return init + delta[:, :tau]
