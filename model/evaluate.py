"""Evaluation on ETH/UCY data: minADE/minFDE@K, multimodality, feasibility, and the CV and CV-S baselines on
the same windows in the same run, the way ``reachcast eval`` and the accuracy benchmark score a model.

One request per test instant, built as a tracker would send it (``model.instants``): every pedestrian
visible then, short tracks included, the context computed by the Forecaster from those agents, exactly
as the service does. Each request has its own seed, derived from the base seed. So a score is what a
caller of the service gets, not what a model does with context no caller can send.

Feasibility needs reachable sets: a model without them scores None in both feasibility columns.
``trained_on`` names the recordings a checkpoint was trained on that a test scene also holds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from model.data.splits import load_split, split_files
from model.data.windows import Windows
from model.forecaster import Forecaster, SceneRequest
from model.instants import Instant, instants
from model.metrics import constant_velocity, constant_velocity_sampled, min_ade_fde, multimodality


@dataclass(frozen=True)
class EvalSpec:
    future_steps: int = 12
    num_samples: int = 20
    seed: int = 0
    guidance_scale: float | None = None  # None: the checkpoint's default
    draw: int = 0  # samples drawn per agent before choosing num_samples representatives; 0: num_samples
    max_instants: int = 0  # 0 all; else that many evenly spaced instants per scene
    batch_agents: int = 256  # agents per Forecaster call, as the service's max_batch_agents
    split: str = "test"  # the scene's split scored: "test" (benchmarks), or "val" (choosing settings)


def _concat(parts: list[np.ndarray | None]) -> np.ndarray | None:
    """The parts concatenated; None when they are None (a model without reachable sets)."""
    return None if not parts or parts[0] is None else np.concatenate(parts)


def scene_instants(fc: Forecaster, data_dir: str, scene: str, spec: EvalSpec) -> list[Instant]:
    """The instants of the scene's ``spec.split`` (``spec.max_instants`` evenly spaced ones when > 0)."""
    dc = fc.data_cfg
    return instants(load_split(data_dir, scene, spec.split), dc.obs_steps, dc.min_history, spec.future_steps,
                    spec.max_instants)


def instant_request(fc: Forecaster, inst: Instant, spec: EvalSpec) -> SceneRequest:
    """The request a tracker sends at this instant: every visible agent, no context (the service makes it)."""
    scale = fc.info.default_guidance_scale if spec.guidance_scale is None else spec.guidance_scale
    return SceneRequest(inst.histories, spec.num_samples, spec.future_steps // fc.geo.chunk_steps, scale,
                        inst.seed(spec.seed), draw=spec.draw)


def forecast_instants(fc: Forecaster, insts: list[Instant], spec: EvalSpec,
                      progress: bool = False) -> tuple[Windows, np.ndarray, np.ndarray | None]:
    """Forecast every instant; returns the scored agents as windows (history, truth) and their samples.

    Requests are sent together up to ``spec.batch_agents`` agents per Forecaster call, as the service's
    micro-batcher does; each request draws from its own seed, so batching does not change the answer.
    Returns (windows (N scored agents, no context), samples (N, K, T, 2), feasibility (N, K) or None).
    """
    groups, current, size = [], [], 0
    for inst in insts:
        if current and size + len(inst.histories) > spec.batch_agents:
            groups.append(current)
            current, size = [], 0
        current.append(inst)
        size += len(inst.histories)
    groups += [current] if current else []
    hist, truth, samples, feas = [], [], [], []
    for group in tqdm(groups, desc="forecast", disable=not progress):
        for inst, out in zip(group, fc.forecast([instant_request(fc, i, spec) for i in group])):
            hist += [inst.histories[i] for i in inst.scored]
            truth.append(inst.futures)
            samples.append(out.trajectories[inst.scored])
            feas.append(None if out.feasibility is None else out.feasibility[inst.scored])
    truth_all = np.concatenate(truth)
    w = Windows(np.stack(hist), truth_all, np.full(len(truth_all), truth_all.shape[1]),
                np.zeros((len(truth_all), 0, 0)))
    return w, np.concatenate(samples), _concat(feas)


def evaluate_scene(fc: Forecaster, data_dir: str, scene: str, spec: EvalSpec, progress: bool = False) -> dict:
    """Metrics of the model and the CV / CV-S baselines on one scene's test instants, as the service answers."""
    insts = scene_instants(fc, data_dir, scene, spec)
    t0 = time.time()
    w, samples, feas = forecast_instants(fc, insts, spec, progress)
    out = score_windows(fc, w, samples, feas, spec, scene, time.time() - t0)
    out["instants"] = len(insts)
    return out


def score_windows(fc: Forecaster, w: Windows, samples: np.ndarray, feas: np.ndarray | None, spec: EvalSpec,
                  scene: str, seconds: float) -> dict:
    """evaluate_scene's metrics from samples already drawn by forecast_instants (for callers that keep them).

    Distances in meters; both feasibility values are None for a model without reachable sets.
    """
    truth = w.future[:, :spec.future_steps]
    rng = np.random.default_rng(spec.seed)
    ade, fde = min_ade_fde(samples, truth)
    cv = constant_velocity(w.history, spec.future_steps)
    cvs = constant_velocity_sampled(w.history, spec.future_steps, spec.num_samples, rng)
    cv_ade, cv_fde = min_ade_fde(cv[:, None], truth)
    cvs_ade, cvs_fde = min_ade_fde(cvs, truth)
    gt_feas = fc.feasibility(list(w.history), truth)
    return {
        "scene": scene, "windows": len(w), "ade": ade, "fde": fde,
        "multimodality": multimodality(samples, rng),
        "sample_feasibility": None if feas is None else float(feas.mean()),
        "gt_feasibility": None if gt_feas is None else float(gt_feas.mean()),
        "cv_ade": cv_ade, "cv_fde": cv_fde, "cvs_ade": cvs_ade, "cvs_fde": cvs_fde,
        "forecast_seconds": round(seconds, 1),
    }


def average(rows: list[dict]) -> dict:
    """The mean row over scenes (each scene counts once); a metric that is None in any row is None."""
    keys = [k for k in rows[0] if k not in ("scene", "windows", "instants")
            and isinstance(rows[0][k], (float, type(None)))]
    mean = {k: None if any(r[k] is None for r in rows) else float(np.mean([r[k] for r in rows])) for k in keys}
    return {"scene": "average", "windows": int(sum(r["windows"] for r in rows)), **mean}


def recording(file_name: str) -> str:
    """The recording a split file was cut from: ``biwi_hotel_train.txt`` and ``biwi_hotel.txt`` -> biwi_hotel."""
    stem = file_name.removesuffix(".txt")
    for part in ("_train", "_val", "_test"):
        stem = stem.removesuffix(part)
    return stem


def trained_on(manifest: dict, data_dir: str, scene: str) -> list[str]:
    """Recordings of ``scene``'s test split that the checkpoint's training files also come from (sorted).

    ``manifest["provenance"]["train_files"]`` names them; a checkpoint without it (synthetic data) has none.
    """
    train = {recording(Path(name).name) for name in manifest.get("provenance", {}).get("train_files", [])}
    return sorted({recording(p.name) for p in split_files(data_dir, scene, "test")} & train)
