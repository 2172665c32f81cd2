"""The baseline forecasters and the set generator's, loaded from their checkpoints (``model.baselines.store``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.baselines.autoregressive import KIND as AR_KIND
from model.baselines.autoregressive import ARConfig, TokenTransformer, draw_gumbel
from model.baselines.base import BaselineForecaster, reach_runtime
from model.baselines.diffusion_bc import KIND as DBC_KIND
from model.baselines.diffusion_bc import DiffusionBC, DiffusionBCConfig, agent_frames, denoiser_config
from model.baselines.store import load_baseline, save_baseline
from model.codec.chunking import ChunkGeometry, decode_from, start_frames
from model.codec.haq import HAQCodec
from model.config import CodecConfig
from model.diffusion.sampler import GuidancePlan, SampleNoise, reverse_sample
from model.forecaster import CodecCalls, SceneForecast, SceneRequest, scene_forecast, set_generator_tokens
from model.info import ModelInfo
from model.set_generator import KIND as SET_KIND
from model.set_generator import SetGenerator, SetGeneratorConfig


class DiffusionBCForecaster(BaselineForecaster):
    """Continuous Diffusion-BC; ``guidance_scale > 0`` turns on reachability guidance (with reachable sets)."""

    kind = DBC_KIND

    def __init__(self, model: DiffusionBC, loaded):
        dc = loaded.data_cfg
        # Chunk geometry only for chunk_steps (tokens -> steps, reachability transitions) and min_step.
        geo = ChunkGeometry(model.cfg.chunk_steps, 0.0, dc.stationary_speed * dc.dt)
        super().__init__(dc, geo, model.cfg.max_steps // model.cfg.chunk_steps, loaded,
                         reach_runtime(loaded, model.cfg.chunk_steps))
        self.model = model
        GuidancePlan.of(self.inference)  # a bad plan in the checkpoint is an error at load, not at the first forecast

    @classmethod
    def load(cls, path: str | Path) -> DiffusionBCForecaster:
        loaded = load_baseline(path, DBC_KIND)
        model = DiffusionBC(loaded.config("diffusion_bc", DiffusionBCConfig))
        return cls(loaded.load_into(model, "model"), loaded)

    def save(self, path: str | Path) -> Path:
        """Write this model again as a checkpoint (same configs, weights, reachable sets and metadata)."""
        return save_baseline(path, self.kind, self.data_cfg, {"diffusion_bc": self.model.cfg}, {"model": self.model},
                             self.saved_info(), self.inference, self.saved_reach())

    def _model_info(self) -> dict[str, Any]:
        pc = denoiser_config(self.model.cfg)
        return {"denoiser": pc.denoiser, "diffusion_steps": pc.diffusion_steps}

    def _sample(self, req: SceneRequest, feats: torch.Tensor, hists: list[np.ndarray],
                gen: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
        rows, steps = len(hists), req.num_tokens * self.geo.chunk_steps
        noise = SampleNoise.draw(gen, rows, steps, 2, self.model.cfg.diffusion_steps)
        origin, heading = agent_frames(req.histories, self.geo.min_step)
        origin = origin.repeat_interleave(req.drawn, 0)
        heading = heading.repeat_interleave(req.drawn, 0)
        hook, guided = None, None
        if self.reach is not None and req.guidance_scale > 0:
            hook = self.reach.hook(lambda x: self.model.to_world(x, origin, heading), self.reach.history_rows(hists))
            guided = torch.arange(rows)
        scale = torch.full((rows,), float(req.guidance_scale))
        plan = GuidancePlan.of(self.inference)  # its own plan (diffusion_bc.GUIDANCE_PLAN when trained), as ours
        x = reverse_sample(self.model, self.model.encode_history(feats), noise, scale, hook, guided, plan=plan)
        traj = self.model.to_world(x, origin, heading).double().numpy()
        return traj, np.full((rows, req.num_tokens), -1, np.int64)  # no tokens: -1


class TokenBaselineForecaster(BaselineForecaster):
    """A checkpoint of a network and the codec whose tokens it samples (``config_key`` names the network's config).

    Neither network has a guided sampler: ``guidance_scale > 0`` is refused, never ignored.
    """

    can_guide = False
    config_key = ""
    network: type = nn.Module
    network_config: type = object

    def __init__(self, model: nn.Module, codec: HAQCodec, loaded):
        dc, cc = loaded.data_cfg, codec.cfg
        geo = ChunkGeometry(cc.chunk_steps, cc.scale_floor, dc.stationary_speed * dc.dt)
        super().__init__(dc, geo, self.max_tokens_of(model.cfg, cc.chunk_steps), loaded,
                         reach_runtime(loaded, cc.chunk_steps))
        self.model, self.codec = model, codec
        self.table = codec.code_table().double().numpy()

    @staticmethod
    def max_tokens_of(cfg: Any, chunk_steps: int) -> int:
        """The longest forecast, in tokens, the network of config ``cfg`` samples."""
        raise NotImplementedError

    @classmethod
    def load(cls, path: str | Path) -> TokenBaselineForecaster:
        loaded = load_baseline(path, cls.kind)
        model = cls.network(loaded.config(cls.config_key, cls.network_config))
        codec = HAQCodec(loaded.config("codec", CodecConfig))
        return cls(loaded.load_into(model, "model"), loaded.load_into(codec, "codec"), loaded)

    def save(self, path: str | Path) -> Path:
        """Write this model again as a checkpoint (same configs, weights, reachable sets and metadata)."""
        configs = {self.config_key: self.model.cfg, "codec": self.codec.cfg}
        return save_baseline(path, self.kind, self.data_cfg, configs, {"model": self.model, "codec": self.codec},
                             self.saved_info(), self.inference, self.saved_reach())

    @property
    def info(self) -> ModelInfo:
        return replace(super().info, default_guidance_scale=0.0)  # nothing to guide

    def _model_info(self) -> dict[str, Any]:
        return {"codebook_size": self.codec.cfg.codebook_size}


class AutoregressiveForecaster(TokenBaselineForecaster):
    """Transformer-discrete: tokens sampled one by one, decoded by the codec; no guidance."""

    kind = AR_KIND
    config_key, network, network_config = "autoregressive", TokenTransformer, ARConfig

    @staticmethod
    def max_tokens_of(cfg: ARConfig, chunk_steps: int) -> int:
        return cfg.max_tokens

    def _sample(self, req: SceneRequest, feats: torch.Tensor, hists: list[np.ndarray],
                gen: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
        gumbel = draw_gumbel(gen, len(hists), req.num_tokens, self.model.cfg.codebook_size)
        tokens = self.model.sample(self.model.encode_history(feats), gumbel).numpy()
        return decode_from(start_frames(hists, self.geo), tokens, self.table, self.geo), tokens


class SetGeneratorForecaster(TokenBaselineForecaster, CodecCalls):
    """The best-of-K set generator (``model.set_generator``); its draws are returned as codec tokens.

    Each draw is encoded by the codec's closed-loop search (``inference.set_beam``) and decoded, so a
    trajectory is exactly ``decode`` of its tokens. ``inference.set_noise_scale`` scales z (1: as trained).
    A draw has no reverse steps to guide. ``encode`` and ``decode`` are the codec's, as for our Forecaster.
    (The service serves a set generator attached to our bundle: ``reachcast attach-set-generator``.)
    """

    kind = SET_KIND
    config_key, network, network_config = "set_generator", SetGenerator, SetGeneratorConfig

    @staticmethod
    def max_tokens_of(cfg: SetGeneratorConfig, chunk_steps: int) -> int:
        return cfg.max_steps // chunk_steps

    def _forecast_one(self, req: SceneRequest) -> SceneForecast:
        # The representatives are chosen among the continuous draws before encoding, as our Forecaster does.
        tokens, weights = set_generator_tokens((self.model,), self.features, req, req.num_tokens, self.table,
                                               self.geo, self.inference, self.feasibility)
        hists = [h for h in req.histories for _ in range(req.num_samples)]
        traj = decode_from(start_frames(hists, self.geo), tokens, self.table, self.geo)
        return scene_forecast(traj, tokens, self.feasibility(hists, traj), req, weights=weights)
