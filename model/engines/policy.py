"""The token diffusion policy as an engine: analog-bit DDPM/DDIM over the codec's tokens, guided by the
reachable sets when a request's guidance_scale is above 0 (the paper's Algorithm 1)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from model.codec.table import CodeTable
from model.config import InferenceConfig
from model.diffusion.bits import bit2int
from model.diffusion.inference import InferencePolicy, runnable_precision
from model.diffusion.policy import ActionPolicy
from model.diffusion.sampler import GuidancePlan, SampleNoise, reverse_sample
from model.engines.base import DrawBatch, Draws

logger = logging.getLogger("reachcast.model")


@dataclass(frozen=True)
class PolicyOptions:
    """How the policy engine is built, beyond the bundle's inference config (benchmarks compare these)."""

    # Guidance's gradient by hand through the table decoding (the same derivatives as autograd, to float
    # rounding, in a fraction of the ops); False: autograd's.
    closed_form_guidance: bool = True
    network: InferencePolicy | None = None  # sample with this network instead of the one the config names


DEFAULT_OPTIONS = PolicyOptions()


class PolicyEngine:
    name = "policy"
    autograd = False  # its guidance gradient is by hand, or autograd inside the guidance itself

    def __init__(self, policy: ActionPolicy, code_table: CodeTable, inference: InferenceConfig, reach=None,
                 options: PolicyOptions = DEFAULT_OPTIONS):
        self.policy, self.code_table, self.inference, self.reach = policy, code_table, inference, reach
        self.options = options
        self.can_guide = reach is not None
        self.max_tokens = policy.cfg.max_tokens
        self.plan = GuidancePlan.of(inference)  # a bad plan is an error at load, not at the first forecast
        self.precision = runnable_precision(inference.precision)
        # Cast (and compile) at load, for every shape a request can need, so that a forecast never compiles.
        self.network = options.network or self._network()
        if inference.compile_guidance and reach is not None and inference.soft_decode == "table":
            reach.compiled_gradient()  # only the table decoding's by-hand gradient uses it

    def _network(self) -> InferencePolicy:
        wanted = self.inference.precision
        if self.precision != wanted:  # said by every engine built so, as the forecaster it serves is new
            logger.warning("this CPU has no bf16 matrix kernels (oneDNN: no AVX-512 bf16 or AMX): the bundle's "
                           "precision %s runs as %s, the network it was checked against; bf16 would be several "
                           "times slower here", wanted, self.precision)
        net = InferencePolicy(self.policy, self.precision, self.inference.compile)
        net.warm_up(self.policy.cfg.max_tokens)
        return net

    def describe(self) -> dict[str, object]:
        pc = self.policy.cfg
        return {"denoiser": pc.denoiser, "diffusion_steps": pc.diffusion_steps, "precision": self.precision}

    def draw(self, batch: DrawBatch) -> Draws:
        """Tokens of every drawn row: one network batch for the group, each request's noise its own."""
        pc, inf, tau = self.policy.cfg, self.inference, batch.num_tokens
        noises, scales, per_agent = [], [], []
        for req in batch.requests:
            rows = len(req.histories) * req.drawn
            noises.append(SampleNoise.draw(req.generator(), rows, tau, pc.n_bits, pc.diffusion_steps,
                                           final=inf.final_tokens == "sample"))
            scales.append(torch.full((rows,), float(req.guidance_scale)))
            per_agent.append(torch.full((len(req.histories),), req.drawn))
        scale = torch.cat(scales)
        # One history encoding per agent, shared by its samples.
        cond = self.network.encode_history(torch.cat(batch.features)).repeat_interleave(torch.cat(per_agent), 0)
        hook, guided = None, None
        if self.reach is not None and bool((scale > 0).any()):
            guided = torch.nonzero(scale > 0).flatten()
            g = guided.numpy()
            hook = self.reach.guidance_hook(self.code_table, batch.reach_rows.select(guided),
                                            tuple(f[g] for f in batch.frame), bit_temperature=inf.bit_temperature,
                                            soft_decode=inf.soft_decode,
                                            closed_form=self.options.closed_form_guidance,
                                            compiled=inf.compile_guidance)
        noise = SampleNoise.cat(noises).with_start_scale(inf.noise_scale)
        bits = reverse_sample(self.network, cond, noise, scale, hook, guided, inf.ddim_steps, self.plan)
        return Draws(tokens=bit2int(bits).numpy())
