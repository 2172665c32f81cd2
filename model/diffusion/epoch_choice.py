"""The metric that chooses the policy's epoch on the validation split (``model.training_loop.fit`` keeps the best).

``TrainConfig.epoch_metric``: the denoising loss on fixed noise is cheap but only loosely tied to what a caller
gets; minADE@K of sampled forecasts on the validation windows is the benchmark's own metric (never the test split).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.codec.chunking import ChunkGeometry, decode_tokens
from model.diffusion.bits import bit2int
from model.diffusion.policy import ActionPolicy
from model.diffusion.sampler import SampleNoise, reverse_sample
from model.metrics import min_ade_fde


@dataclass(frozen=True)
class ValSet:
    """Validation windows with a full future of ``future.shape[1]`` steps, featurised for the policy."""

    feats: np.ndarray  # (N, obs, F)
    history: np.ndarray  # (N, T_obs, 2) world frame
    future: np.ndarray  # (N, T, 2) world frame, T a multiple of chunk_steps

    @staticmethod
    def build(feats: np.ndarray, history: np.ndarray, future: np.ndarray, future_len: np.ndarray, steps: int,
              max_windows: int) -> ValSet:
        """The windows with >= ``steps`` real future points, ``max_windows`` evenly spaced ones at most."""
        idx = np.nonzero(future_len >= steps)[0]
        if max_windows and len(idx) > max_windows:
            idx = idx[np.linspace(0, len(idx) - 1, max_windows).round().astype(int)]
        return ValSet(feats[idx], history[idx], future[idx, :steps])


@torch.no_grad()
def val_draws(policy: ActionPolicy, val: ValSet, table: np.ndarray, geo: ChunkGeometry, num_samples: int,
              seed: int) -> np.ndarray:
    """Unguided DDPM draws ``(N, num_samples, T, 2)`` (world frame) for ``val``'s windows, on fixed noise."""
    policy.eval()
    n, steps = len(val.future), val.future.shape[1]
    tau = steps // geo.chunk_steps
    gen = torch.Generator().manual_seed(seed)
    cond = policy.encode_history(torch.as_tensor(val.feats, dtype=torch.float32))
    noise = SampleNoise.draw(gen, n * num_samples, tau, policy.cfg.n_bits, policy.cfg.diffusion_steps)
    bits = reverse_sample(policy, cond.repeat_interleave(num_samples, 0), noise)
    tokens = bit2int(bits).numpy()
    traj = decode_tokens(np.repeat(val.history, num_samples, 0), tokens, table, geo)
    return traj.reshape(n, num_samples, steps, 2)


def val_min_ade(policy: ActionPolicy, val: ValSet, table: np.ndarray, geo: ChunkGeometry, num_samples: int,
                seed: int) -> tuple[float, float]:
    """minADE@K and minFDE@K (m) of ``val_draws`` on ``val`` (comparable across epochs: fixed noise)."""
    return min_ade_fde(val_draws(policy, val, table, geo, num_samples, seed), val.future)
