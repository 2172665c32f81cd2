"""The paper's two baselines as engines: continuous Diffusion-BC (guidable with reachable sets) and the
autoregressive Transformer over the codec's tokens (no guided sampler)."""

from __future__ import annotations

import numpy as np
import torch

from model.baselines.autoregressive import TokenTransformer, draw_gumbel
from model.baselines.diffusion_bc import DiffusionBC, agent_frames, denoiser_config
from model.config import InferenceConfig
from model.diffusion.sampler import GuidancePlan, SampleNoise, reverse_sample
from model.engines.base import DrawBatch, Draws


def _agent_rows(req) -> list[np.ndarray]:
    """One history per drawn sample of the request, agent-major."""
    return [h for h in req.histories for _ in range(req.drawn)]


class DiffusionBCEngine:
    """Diffusion-BC's futures in the world frame; guidance_scale > 0 guides it with the reachable sets."""

    name = "diffusion-bc"
    autograd = True  # its guidance differentiates through the network's decoding

    def __init__(self, model: DiffusionBC, inference: InferenceConfig, min_step: float, reach=None):
        self.model, self.inference, self.min_step, self.reach = model, inference, min_step, reach
        self.can_guide = reach is not None
        self.max_tokens = model.cfg.max_steps // model.cfg.chunk_steps
        self.plan = GuidancePlan.of(inference)  # its own plan, as the policy's: checked at load

    def describe(self) -> dict[str, object]:
        pc = denoiser_config(self.model.cfg)
        return {"denoiser": pc.denoiser, "diffusion_steps": pc.diffusion_steps}

    def draw(self, batch: DrawBatch) -> Draws:
        out = []
        for req, feats in zip(batch.requests, batch.features):
            hists = _agent_rows(req)
            rows, steps = len(hists), batch.num_tokens * self.model.cfg.chunk_steps
            noise = SampleNoise.draw(req.generator(), rows, steps, 2, self.model.cfg.diffusion_steps)
            origin, heading = agent_frames(req.histories, self.min_step)
            origin, heading = origin.repeat_interleave(req.drawn, 0), heading.repeat_interleave(req.drawn, 0)
            hook, guided = None, None
            if self.reach is not None and req.guidance_scale > 0:
                hook = self.reach.hook(lambda x, o=origin, h=heading: self.model.to_world(x, o, h),
                                       self.reach.history_rows(hists))
                guided = torch.arange(rows)
            scale = torch.full((rows,), float(req.guidance_scale))
            cond = self.model.encode_history(feats.repeat_interleave(req.drawn, 0))
            x = reverse_sample(self.model, cond, noise, scale, hook, guided, plan=self.plan)
            traj = self.model.to_world(x, origin, heading).double().numpy()
            out.append(traj.reshape(len(req.histories), req.drawn, *traj.shape[1:]))
        return Draws(futures=out)


class AutoregressiveEngine:
    """Tokens drawn one by one by the Transformer (Gumbel-max from each request's generator); no guidance."""

    name = "autoregressive"
    can_guide = False
    autograd = False

    def __init__(self, model: TokenTransformer):
        self.model = model
        self.max_tokens = model.cfg.max_tokens

    def describe(self) -> dict[str, object]:
        return {}

    def draw(self, batch: DrawBatch) -> Draws:
        out = []
        for req, feats in zip(batch.requests, batch.features):
            rows = len(req.histories) * req.drawn
            gumbel = draw_gumbel(req.generator(), rows, batch.num_tokens, self.model.cfg.codebook_size)
            out.append(self.model.sample(self.model.encode_history(feats.repeat_interleave(req.drawn, 0)),
                                         gumbel).numpy())
        return Draws(tokens=np.concatenate(out))
