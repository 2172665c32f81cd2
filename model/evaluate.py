"""Evaluation on ETH/UCY test windows: minADE/minFDE@K, multimodality, feasibility, and the CV and
CV-S baselines on the same windows in the same run (DESIGN §5)."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from model.data.splits import load_split
from model.data.windows import Windows, make_windows
from model.forecaster import Forecaster, SceneRequest
from model.metrics import constant_velocity, constant_velocity_sampled, min_ade_fde, multimodality


@dataclass(frozen=True)
class EvalSpec:
    future_steps: int = 12
    num_samples: int = 20
    seed: int = 0
    guidance_scale: float | None = None  # None: the checkpoint's default
    batch_windows: int = 64  # windows per forecast call
    max_windows: int = 0  # 0: all; else an evenly spaced subset (stated in the results)


def test_windows(fc: Forecaster, data_dir: str, scene: str, spec: EvalSpec) -> Windows:
    cfg = dataclasses.replace(fc.data_cfg, future_steps=spec.future_steps, min_future_steps=spec.future_steps)
    w = make_windows(load_split(data_dir, scene, "test"), cfg)
    if spec.max_windows and len(w) > spec.max_windows:
        w = w.select(np.linspace(0, len(w) - 1, spec.max_windows).round().astype(int))
    return w


def forecast_windows(fc: Forecaster, w: Windows, spec: EvalSpec, progress: bool = False):
    """Samples (N, K, T, 2) and feasibility (N, K) for every window, batched, seeded per batch."""
    obs = fc.data_cfg.obs_steps
    tau = spec.future_steps // fc.geo.chunk_steps
    scale = fc.info["default_guidance_scale"] if spec.guidance_scale is None else spec.guidance_scale
    samples, feas = [], []
    starts = range(0, len(w), spec.batch_windows)
    for b, i in enumerate(tqdm(starts, desc="forecast", disable=not progress)):
        sl = slice(i, i + spec.batch_windows)
        req = SceneRequest(list(w.history[sl]), spec.num_samples, tau, scale, spec.seed * 100003 + b,
                           contexts=list(w.context[sl, :obs]))
        out = fc.forecast([req])[0]
        samples.append(out.trajectories)
        feas.append(out.feasibility)
    return np.concatenate(samples), np.concatenate(feas)


def evaluate_scene(fc: Forecaster, data_dir: str, scene: str, spec: EvalSpec, progress: bool = False) -> dict:
    """Metrics of the model and the CV / CV-S baselines on one scene's test windows."""
    w = test_windows(fc, data_dir, scene, spec)
    t0 = time.time()
    samples, feas = forecast_windows(fc, w, spec, progress)
    return score_windows(fc, w, samples, feas, spec, scene, time.time() - t0)


def score_windows(fc: Forecaster, w: Windows, samples: np.ndarray, feas: np.ndarray, spec: EvalSpec,
                  scene: str, seconds: float) -> dict:
    """evaluate_scene's metrics from samples already drawn by forecast_windows (for callers that keep them)."""
    truth = w.future[:, :spec.future_steps]
    rng = np.random.default_rng(spec.seed)
    ade, fde = min_ade_fde(samples, truth)
    cv = constant_velocity(w.history, spec.future_steps)
    cvs = constant_velocity_sampled(w.history, spec.future_steps, spec.num_samples, rng)
    cv_ade, cv_fde = min_ade_fde(cv[:, None], truth)
    cvs_ade, cvs_fde = min_ade_fde(cvs, truth)
    gt_feas = float(fc.feasibility(list(w.history), truth).mean())
    return {
        "scene": scene, "windows": len(w), "ade": ade, "fde": fde,
        "multimodality": multimodality(samples, rng), "sample_feasibility": float(feas.mean()),
        "gt_feasibility": gt_feas, "cv_ade": cv_ade, "cv_fde": cv_fde, "cvs_ade": cvs_ade, "cvs_fde": cvs_fde,
        "forecast_seconds": round(seconds, 1),
    }


def average(rows: list[dict]) -> dict:
    keys = [k for k in rows[0] if isinstance(rows[0][k], float)]
    return {"scene": "average", "windows": int(sum(r["windows"] for r in rows)),
            **{k: float(np.mean([r[k] for r in rows])) for k in keys}}
