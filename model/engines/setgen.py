"""The best-of-K set generator as an engine: every draw is one network pass from noise, in the world frame
(``model.set_generator``); the Forecaster chooses representatives among the continuous draws and encodes
only the kept ones. A draw has no reverse steps, so this engine cannot be guided."""

from __future__ import annotations

import dataclasses

from model.config import InferenceConfig
from model.engines.base import DrawBatch, Draws
from model.set_generator import DrawPlan, SetGenerator, draw_world_plan


class SetGeneratorEngine:
    can_guide = False
    autograd = False

    def __init__(self, members: tuple[SetGenerator, ...], inference: InferenceConfig, chunk_steps: int,
                 min_step: float, name: str = "set"):
        self.name = name  # "set" in our bundle; a set-generator checkpoint's one engine is named by its kind
        if not members:
            raise ValueError("a set-generator engine needs at least one set generator")
        self.members, self.inference, self.min_step = members, inference, min_step
        self.max_tokens = members[0].cfg.max_steps // chunk_steps
        self.chunk_steps = chunk_steps

    def describe(self) -> dict[str, object]:
        return {}

    def draw(self, batch: DrawBatch) -> Draws:
        """Each request's ``drawn`` draws per agent from its seed (``DrawPlan``: each by one of the members,
        mirrored where ``inference.set_mirror`` says)."""
        out = []
        for req, feats in zip(batch.requests, batch.features):
            # A caller's own contexts cannot be mirrored: such a request is drawn in its own world only.
            mirror = self.inference.set_mirror and req.contexts is None
            plan = DrawPlan.draw(req.generator(), len(req.histories), req.drawn, self.members[0].cfg.noise_dim,
                                 self.inference.set_noise_scale, len(self.members), mirror)

            def features(hists, req=req, feats=feats):
                # The request's own features for its own world; a mirrored world is featurised as it is.
                return feats if hists is req.histories else batch.featurize(dataclasses.replace(req, histories=hists))

            out.append(draw_world_plan(self.members, features, plan, req.histories,
                                       batch.num_tokens * self.chunk_steps, self.min_step))
        return Draws(futures=out)
