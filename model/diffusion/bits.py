"""Analog bits (Chen et al. 2022): tokens <-> bits in {-1, +1}, and the soft relaxation bits -> codes."""

from __future__ import annotations

import math

import torch


def n_bits_for(codebook_size: int) -> int:
    """Bits per token: log2(codebook_size), which must be a power of two."""
    n = int(round(math.log2(codebook_size)))
    if 2 ** n != codebook_size:
        raise ValueError(f"codebook_size {codebook_size} is not a power of two")
    return n


def int2bit(tokens: torch.Tensor, n_bits: int) -> torch.Tensor:
    """Tokens ``(...)`` (int) to analog bits ``(..., n_bits)`` in {-1, +1}, most significant bit first."""
    shifts = torch.arange(n_bits - 1, -1, -1, device=tokens.device)
    return ((tokens[..., None] >> shifts) & 1).float() * 2 - 1


def bit2int(bits: torch.Tensor) -> torch.Tensor:
    """Analog bits ``(..., n_bits)`` to tokens ``(...)``: threshold at 0, most significant bit first."""
    n_bits = bits.shape[-1]
    weights = 2 ** torch.arange(n_bits - 1, -1, -1, device=bits.device)
    return ((bits > 0).long() * weights).sum(-1)


def code_patterns(n_bits: int) -> torch.Tensor:
    """Bits of every code ``(2**n_bits, n_bits)`` in {0, 1}."""
    return (int2bit(torch.arange(2 ** n_bits), n_bits) > 0).float()


def code_log_probs(bits: torch.Tensor, temperature: float = 0.5) -> torch.Tensor:
    """Soft relaxation: log-probabilities ``(..., 2**n_bits)`` of each code given analog bits ``(..., n_bits)``.

    Each bit is independently 1 with probability sigmoid(bit / temperature); a code's probability is the
    product over its bits. Differentiable in ``bits``.
    """
    patterns = code_patterns(bits.shape[-1]).to(bits)
    x = bits / temperature
    # sum_j [p_j log s(x_j) + (1 - p_j) log s(-x_j)] = x @ p + sum_j log s(-x_j), as log s(x) - log s(-x) = x:
    # one matmul instead of two (guidance calls this on every guided step).
    return x @ patterns.T + torch.nn.functional.logsigmoid(-x).sum(-1, keepdim=True)


def code_probs_vjp(bits: torch.Tensor, temperature: float, probs: torch.Tensor,
                   grad_probs: torch.Tensor) -> torch.Tensor:
    """The gradient of ``(grad_probs * probs).sum()`` w.r.t. bits (..., n_bits), by hand, where
    ``probs = code_log_probs(bits, temperature).exp()`` (..., 2**n_bits) and grad_probs has its shape.

    d log p_c / d x_j = pattern_cj - sigmoid(x_j) with x = bits / temperature.
    """
    u = grad_probs * probs
    patterns = code_patterns(bits.shape[-1]).to(bits)
    return (u @ patterns - torch.sigmoid(bits / temperature) * u.sum(-1, keepdim=True)) / temperature
