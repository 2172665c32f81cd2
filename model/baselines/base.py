"""What the baselines share with ``model.forecaster.Forecaster``: the interface ``model.evaluate`` uses.

``data_cfg``, ``geo`` (``.chunk_steps``), ``info`` (with ``default_guidance_scale``), ``forecast`` and
``feasibility``. Requests are checked, featurised and split back into ``SceneForecast`` here; a
subclass only samples one request. Each request runs as its own network batch, seeded by its own
generator, so its result is bitwise the same whatever other requests it is sent with.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from model.baselines.store import LoadedBaseline
from model.codec.chunking import ChunkGeometry
from model.config import DataConfig
from model.forecaster import SceneForecast, SceneRequest, check_request, scene_forecast, with_default_draw
from model.info import ModelInfo, bundle_info
from model.representatives import selection_method
from model.scene import scene_features


def reach_runtime(loaded, chunk_steps: int):
    """``ReachRuntime`` of a loaded checkpoint's reachable sets, or None when it has none."""
    if loaded.reach_tensors is None:
        return None
    from model.reach.runtime import ReachRuntime  # only checkpoints with reachable sets need it

    return ReachRuntime.from_tensors(loaded.reach_cfg, loaded.reach_tensors, loaded.data_cfg, chunk_steps)


class BaselineForecaster:
    """Shared request handling; subclasses set ``kind`` and implement ``_sample``."""

    kind = "baseline"

    def __init__(self, data_cfg: DataConfig, geo: ChunkGeometry, max_tokens: int, loaded: LoadedBaseline,
                 reach=None):
        self.data_cfg, self.geo, self.max_tokens = data_cfg, geo, max_tokens
        self.loaded, self.manifest, self.reach = loaded, loaded.manifest, reach
        self.inference = loaded.inference
        self.context_source = loaded.inference.context_source
        self.checkpoint_sha256 = loaded.identity  # the bundle's identity: its manifest and every file

    @property
    def info(self) -> ModelInfo:
        return bundle_info(self.manifest, self.data_cfg, self.inference, kind=self.kind,
                           checkpoint_sha256=self.checkpoint_sha256, chunk_steps=self.geo.chunk_steps,
                           max_tokens=self.max_tokens, reach=self.reach, engines=(self.kind,),
                           guidable_engines=(self.kind,) if self.can_guide else (), **self._model_info())

    def _model_info(self) -> dict[str, Any]:
        """The ``ModelInfo`` fields a subclass knows (codebook_size, denoiser, diffusion_steps)."""
        return {}

    def saved_info(self) -> dict[str, Any]:
        """The manifest's metadata, without what ``save_baseline`` writes itself."""
        return {k: v for k, v in self.manifest.items()
                if k not in ("configs", "files", "format_version", "kind", "bundle_sha256")}

    def saved_reach(self):
        """(ReachConfig, tensors) of the loaded reachable sets, or None."""
        lb = self.loaded
        return None if lb.reach_tensors is None else (lb.reach_cfg, lb.reach_tensors)

    def features(self, req: SceneRequest) -> torch.Tensor:
        """History features ``(A, obs_steps, feature_dim(context_dim))`` of a request's agents."""
        feats = scene_features(req.histories, req.contexts, self.context_source, self.data_cfg, self.geo.min_step)
        return torch.as_tensor(feats, dtype=torch.float32)

    can_guide = True  # whether the model has a guided sampler (it guides only with reachable sets)

    def check(self, req: SceneRequest) -> None:
        """ValueError for a request this model cannot answer."""
        check_request(req, self.max_tokens, self.data_cfg.min_history, self.can_guide and self.reach is not None)

    @torch.no_grad()
    def forecast(self, requests: list[SceneRequest]) -> list[SceneForecast]:
        """One ``SceneForecast`` per request: trajectories (A, S, num_tokens * chunk_steps, 2), world frame."""
        requests = [with_default_draw(r, self.inference.default_draw) for r in requests]
        for req in requests:
            self.check(req)
        return [self._forecast_one(req) for req in requests]

    def _forecast_one(self, req: SceneRequest) -> SceneForecast:
        hists = [h for h in req.histories for _ in range(req.drawn)]  # agent-major rows
        gen = req.generator()
        traj, tokens = self._sample(req, self.features(req).repeat_interleave(req.drawn, 0), hists, gen)
        return scene_forecast(traj, tokens, self.feasibility(hists, traj), req,
                              selection_method(self.inference.selection))

    def _sample(self, req: SceneRequest, feats: torch.Tensor, hists: list[np.ndarray],
                gen: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
        """World futures (R, num_tokens * chunk_steps, 2) and tokens (R, num_tokens) of R = A * S rows."""
        raise NotImplementedError

    def feasibility(self, histories: list[np.ndarray], futures: np.ndarray) -> np.ndarray | None:
        """Hard reachability feasibility (B,) of futures (B, H, 2); None without reachable sets."""
        return None if self.reach is None else self.reach.feasibility(histories, futures)
