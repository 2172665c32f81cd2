"""The reverse loop of the paper's Algorithm 1, with an optional reachability guidance hook.

Every diffusion model here samples with ``reverse_sample``: our policy over the analog bits of its
tokens (B, tau, n_bits), Diffusion-BC over normalised displacements (B, T, 2); ``Denoising`` is what
the loop asks of a model.

All randomness is drawn up front, per request, from that request's own ``torch.Generator``
(``SampleNoise.draw``); the loop itself is deterministic given the noise. So a request's samples do not
depend on which other requests share its batch.

Guidance: ``grad_log_p(A, k) -> (B_g, ...)`` is called on the guided rows, and the mean becomes
mu + gain * s * Sigma_k * grad before the real draw, s being the requested scale. Where the gradient is
taken and the gain are the model's ``GuidancePlan``: at a provisional A'_k ~ N(mu, Sigma) as in
Algorithm 1 ("provisional"), or at the denoiser's clean estimate A_0-hat ("pred_x0"); on every step or
only the last few. The gain makes scale 1 each model's tuned strength, so a scale means the same for all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import torch

from model.config import GUIDE_POINTS, InferenceConfig
from model.diffusion.schedule import DDPMSchedule

GuidanceHook = Callable[[torch.Tensor, int], torch.Tensor]


class Denoising(Protocol):
    """What ``reverse_sample`` needs of a model (``ActionPolicy``, ``DiffusionBC``)."""

    schedule: DDPMSchedule

    @property
    def output_kind(self) -> str:  # "epsilon" or "sample": how the schedule reads ``denoise``
        ...

    @property
    def clip_sample(self) -> float | None:  # clamp of the clean estimate (None: none)
        ...

    def denoise(self, cond: torch.Tensor, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        ...


class CodeDenoising(Denoising, Protocol):
    """A model whose clean estimate is the expectation of a distribution over codes (``prediction="codes"``):
    the last reverse step can draw each token's code from that distribution (``SampleNoise.final``)."""

    code_bits: torch.Tensor  # (n_codes, n_bits): each code's analog bits in {-1, 1}

    def code_logits(self, cond: torch.Tensor, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        ...  # (B, tau, n_codes); denoise is softmax(code_logits) @ code_bits


@dataclass(frozen=True)
class SampleNoise:
    init: torch.Tensor  # (B, tau, n_bits): A_K
    steps: torch.Tensor  # (K, B, tau, n_bits): the noise of each reverse step
    guide: torch.Tensor  # (K, B, tau, n_bits): the noise of the provisional draw A'_k
    final: torch.Tensor | None = None  # (B, tau) uniform in [0, 1): the last step draws each code (None: rounds)

    @staticmethod
    def draw(generator: torch.Generator, rows: int, tau: int, n_bits: int, steps: int,
             final: bool = False) -> SampleNoise:
        """The noise of ``rows`` samples; ``final``: also the uniforms the last step draws codes with (drawn
        after the rest, so the other tensors are the same either way)."""
        shape = (rows, tau, n_bits)
        init = torch.randn(shape, generator=generator)
        step_noise = torch.randn((steps, *shape), generator=generator)
        guide = torch.randn((steps, *shape), generator=generator)
        return SampleNoise(init, step_noise, guide, torch.rand((rows, tau), generator=generator) if final else None)

    def with_start_scale(self, scale: float) -> SampleNoise:
        """The same noise with the start A_K multiplied by ``scale`` (the sampler's temperature; 1: unchanged)."""
        return self if scale == 1.0 else replace(self, init=self.init * scale)

    @staticmethod
    def cat(parts: list[SampleNoise]) -> SampleNoise:
        finals = [p.final for p in parts]
        if any(f is None for f in finals) and not all(f is None for f in finals):
            raise ValueError("cannot batch noise with and without final-step uniforms")
        return SampleNoise(torch.cat([p.init for p in parts]), torch.cat([p.steps for p in parts], 1),
                           torch.cat([p.guide for p in parts], 1), None if finals[0] is None else torch.cat(finals))


def sample_codes(logits: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
    """Codes (B, tau) long drawn from softmax(logits (B, tau, n_codes)) by inverting its CDF at ``uniform`` (B, tau).

    One uniform per token (not a Gumbel per code) keeps the noise of a large draw small.
    """
    cdf = torch.softmax(logits.float(), -1).cumsum(-1)
    codes = (cdf < uniform.unsqueeze(-1)).sum(-1)  # the first code whose CDF reaches the uniform
    return codes.clamp_max(logits.shape[-1] - 1)  # rounding can leave the CDF's top a hair below 1


@dataclass(frozen=True)
class GuidancePlan:
    """Where and on which reverse steps the guidance gradient is taken, and a gain on the scale.

    point: "provisional" (Algorithm 1: at A'_k ~ N(mu, Sigma)) or "pred_x0" (at the denoiser's clean
    estimate). last_steps: guide only steps k < last_steps (0: every step). The default is the paper's.
    """

    point: str = "provisional"
    last_steps: int = 0
    gain: float = 1.0

    def __post_init__(self):
        if self.point not in GUIDE_POINTS:
            raise ValueError(f"guidance point must be one of {GUIDE_POINTS}, got {self.point!r}")
        if self.last_steps < 0 or not self.gain > 0:
            raise ValueError("guidance last_steps must be >= 0 and gain > 0")

    @classmethod
    def of(cls, inference: InferenceConfig) -> GuidancePlan:
        """The plan a bundle's inference config names."""
        return cls(inference.guide_point, inference.guide_last_steps, inference.guide_gain)

    def guides(self, k: int) -> bool:
        return self.last_steps == 0 or k < self.last_steps


def ddim_visits(schedule_steps: int, ddim_steps: int) -> list[int]:
    """The reverse steps k, noisiest first, that DDIM with ``ddim_steps`` steps visits of a K-step schedule."""
    return torch.linspace(schedule_steps - 1, 0, ddim_steps).round().long().unique_consecutive().tolist()


@torch.no_grad()
def reverse_sample(model: Denoising, cond: torch.Tensor, noise: SampleNoise, scale: torch.Tensor | None = None,
                   guidance: GuidanceHook | None = None, guided_rows: torch.Tensor | None = None,
                   ddim_steps: int | None = None, plan: GuidancePlan = GuidancePlan()) -> torch.Tensor:
    """Samples ``(B, *noise.init.shape[1:])`` given history encodings ``cond (B, d)``.

    scale: (B,) guidance scale per row; guided_rows: indices of the rows the hook sees (its batch).
    ddim_steps: None for DDPM ancestral sampling over all K steps, else deterministic DDIM over that many.
    plan: where and on which steps the guidance gradient is taken, and its gain.
    With ``noise.final`` the model must be a ``CodeDenoising``: the last step (k = 0, which is never guided:
    its variance is 0) returns the bits of codes drawn from the denoiser's distribution instead of its
    expected bits, whose signs need not spell a likely code.
    """
    sched, pred, clip = model.schedule, model.output_kind, model.clip_sample
    k_seq = list(range(sched.steps - 1, -1, -1))
    if ddim_steps is not None:
        if not 1 <= ddim_steps <= sched.steps:
            raise ValueError(f"ddim_steps must be in [1, {sched.steps}], got {ddim_steps}")
        k_seq = ddim_visits(sched.steps, ddim_steps)
    a = noise.init.clone()
    for i, k in enumerate(k_seq):
        k_b = torch.full((a.shape[0],), k, dtype=torch.long)
        if noise.final is not None and i == len(k_seq) - 1:
            return model.code_bits[sample_codes(model.code_logits(cond, a, k_b), noise.final)]
        out = model.denoise(cond, a, k_b)
        if ddim_steps is None:
            st = sched.step(out, k, a, pred, clip=clip)
        else:
            st = sched.ddim_step(out, k, k_seq[i + 1] if i + 1 < len(k_seq) else -1, a, pred, clip=clip)
        mean, std = st.mean, st.variance.sqrt()
        if guidance is not None and guided_rows is not None and len(guided_rows) and st.variance > 0 \
                and plan.guides(k):
            if plan.point == "pred_x0":
                at = st.pred_x0[guided_rows]
            else:
                at = mean[guided_rows] + std * noise.guide[k, guided_rows]
            with torch.enable_grad():
                grad = guidance(at, k)
            mean = mean.clone()
            mean[guided_rows] += plan.gain * scale[guided_rows, None, None] * st.variance * grad
        a = mean + std * noise.steps[k] if ddim_steps is None else mean
    return a
