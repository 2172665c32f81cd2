"""The cross-dataset check: the model on the unseen sets (``model.data.unseen``), served as a caller is served.

For every set and horizon (8 -> 12, and 8 -> 24 where the tracks are long enough), every request kind
(``request_kinds``: each engine of the model, with guidance where it can guide, with i.i.d. samples and with a
draw of M) is sent as one request per group of agents through ``Forecaster.forecast``, once for each seed of
``CheckSpec.seeds``. Scored: minADE/minFDE over the samples, each minimum taken separately, beside CV-S
(constant velocity with N(0, 25°) heading noise, numpy seeded alike) on the same windows; their ratio; the same by
the last observed speed and, where the set has them (VRU), by behaviour. Each agent's errors are averaged over
the seeds before the ratios are taken; the spread is the standard deviation over the seeds of each seed's own
ratio. It is wide: with 60-300 agents a set, one seed's mean over the three sets moves by about 0.02 from the
next seed's, as much as most changes of a recipe, so a comparison on one seed says little.
The mean over the scored sets counts each set once.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from model.data.unseen import AgentGroup, last_speeds, speed_bin_names, speed_bins
from model.forecaster import Forecaster
from model.metrics import ade_fde, constant_velocity_sampled
from model.requests import SceneRequest

HORIZONS = (12, 24)  # future steps; 3 and 6 tokens of 4 steps
MIN_AGENTS = 20  # fewer scored agents than this at a horizon are reported as too few, not as a ratio
BATCH_AGENTS = 256  # agents per Forecaster call, as the service's micro-batcher takes them


@dataclass(frozen=True)
class RequestKind:
    engine: str
    guidance_scale: float
    draw: int  # 0: num_samples i.i.d. samples

    @property
    def label(self) -> str:
        guided = f" (guidance {self.guidance_scale:g})" if self.guidance_scale else ""
        return f"{self.engine}{guided}" + (f", draw {self.draw}" if self.draw else "")


@dataclass(frozen=True)
class CheckSpec:
    num_samples: int = 20
    seeds: tuple[int, ...] = (0, 1, 2)  # the requests' seeds (each request of a run has the same), and CV-S's
    draw: int = 200  # M of the draw rows
    max_agents: int = 300  # per set and horizon (VRU: all its windows)


def request_kinds(fc: Forecaster, draw: int) -> list[RequestKind]:
    """Each engine of the model, guided (scale 1) where it can be, with i.i.d. samples and with ``draw``."""
    info = fc.info
    kinds = []
    for engine in info.engines:
        scale = 1.0 if engine in info.guidable_engines else 0.0
        kinds += [RequestKind(engine, scale, 0), RequestKind(engine, scale, draw)]
    return kinds


def forecast_groups(fc: Forecaster, groups: list[AgentGroup], kind: RequestKind, spec: CheckSpec,
                    seed: int) -> np.ndarray:
    """Samples (N, K, T, 2) of every agent of ``groups`` (one request each, with ``seed``), in order."""
    tau = groups[0].future.shape[1] // fc.info.chunk_steps
    requests = [SceneRequest(list(g.history), spec.num_samples, tau, kind.guidance_scale, seed, draw=kind.draw,
                             engine=kind.engine) for g in groups]
    out, batch, agents = [], [], 0
    for req in requests + [None]:
        if batch and (req is None or agents + len(req.histories) > BATCH_AGENTS):
            out += [f.trajectories for f in fc.forecast(batch)]
            batch, agents = [], 0
        if req is not None:
            batch.append(req)
            agents += len(req.histories)
    return np.concatenate(out)


def per_agent_errors(samples: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) minADE and (N,) minFDE of samples (N, K, T, 2) against truth (N, T, 2), each minimum separately."""
    ade, fde = ade_fde(samples, truth[:, None])
    return ade.min(1), fde.min(1)


def cell(ade: np.ndarray, fde: np.ndarray, cvs_ade: np.ndarray, cvs_fde: np.ndarray) -> dict:
    """Means over the agents given and the ratios to CV-S on the same agents; None ratios for no agents."""
    if not ade.size:
        return {"agents": 0}
    out = {"agents": int(ade.size), "ade": float(ade.mean()), "fde": float(fde.mean()),
           "cvs_ade": float(cvs_ade.mean()), "cvs_fde": float(cvs_fde.mean())}
    out["ade_ratio"] = out["ade"] / out["cvs_ade"] if out["cvs_ade"] > 0 else None
    out["fde_ratio"] = out["fde"] / out["cvs_fde"] if out["cvs_fde"] > 0 else None
    return out


def breakdown(errors: tuple[np.ndarray, np.ndarray], cvs: tuple[np.ndarray, np.ndarray], speed_bin: np.ndarray,
              labels: np.ndarray) -> dict:
    """The cell of every agent, of each speed bin and of each behaviour label."""
    def sel(mask: np.ndarray) -> dict:
        return cell(errors[0][mask], errors[1][mask], cvs[0][mask], cvs[1][mask])

    out = {"all": sel(np.ones(len(speed_bin), bool)),
           "speed": {name: sel(speed_bin == b) for b, name in enumerate(speed_bin_names())}}
    if any(labels):
        out["behaviour"] = {b: sel(labels == b) for b in sorted(set(labels))}
    return out


def score_set(fc: Forecaster, groups: list[AgentGroup], kinds: list[RequestKind], spec: CheckSpec) -> dict:
    """Every request kind on one set's groups at one horizon (the groups' future length), over the seeds."""
    history = np.concatenate([g.history for g in groups])
    truth = np.concatenate([g.future for g in groups])
    labels = np.asarray([label for g in groups for label in g.labels])
    bins = speed_bins(last_speeds(history, fc.info.dt))
    cvs = [per_agent_errors(constant_velocity_sampled(history, truth.shape[1], spec.num_samples,
                                                      np.random.default_rng(seed)), truth) for seed in spec.seeds]
    rows = {}
    for kind in kinds:
        runs = [per_agent_errors(forecast_groups(fc, groups, kind, spec, seed), truth) for seed in spec.seeds]
        each = [cell(*run, *c) for run, c in zip(runs, cvs)]  # each seed's own ratios, for the spread
        rows[kind.label] = {"kind": asdict(kind), **breakdown(_seed_mean(runs), _seed_mean(cvs), bins, labels),
                            "seed_ratios": [[c["ade_ratio"], c["fde_ratio"]] for c in each]}
        rows[kind.label]["all"].update(_spread(rows[kind.label]["seed_ratios"]))
    return {"agents": len(history), "requests": len(groups), "rows": rows}


def _seed_mean(runs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Each agent's minADE (N,) and minFDE (N,) averaged over the seeds' runs."""
    return np.mean([r[0] for r in runs], 0), np.mean([r[1] for r in runs], 0)


def _spread(ratios: list[list[float]]) -> dict:
    """The standard deviation over the seeds of their minADE and minFDE ratios (0 for one seed)."""
    sd = np.std(np.asarray(ratios, dtype=float), axis=0)
    return {"ade_ratio_sd": float(sd[0]), "fde_ratio_sd": float(sd[1])}


def mean_over_sets(results: dict) -> dict:
    """Per horizon and request kind: the mean over the scored sets of their minADE and minFDE ratios to CV-S, and
    its spread (the standard deviation over the seeds of each seed's mean over the sets)."""
    out: dict[str, dict] = {}
    for horizon in map(str, HORIZONS):
        scored = [s["horizons"][horizon] for s in results.values() if horizon in s.get("horizons", {})
                  and "rows" in s["horizons"][horizon]]
        if not scored:
            continue
        out[horizon] = {}
        for label in scored[0]["rows"]:
            cells = [s["rows"][label]["all"] for s in scored]
            per_seed = np.mean([s["rows"][label]["seed_ratios"] for s in scored], 0)  # (seeds, 2)
            out[horizon][label] = {"sets": len(cells),
                                   "ade_ratio": float(np.mean([c["ade_ratio"] for c in cells])),
                                   "fde_ratio": float(np.mean([c["fde_ratio"] for c in cells])),
                                   **_spread(per_seed.tolist())}
    return out


def run_check(fc: Forecaster, unseen_dir, sets: tuple[str, ...], spec: CheckSpec, log=print) -> dict:
    """Every set found (``find_set``; a missing one is skipped, saying why) at every horizon; see the module doc."""
    from model.data.unseen import find_set, load_set

    kinds = request_kinds(fc, spec.draw)
    obs = fc.info.obs_steps
    results: dict[str, dict] = {}
    for name in sets:
        folder, why = find_set(name, unseen_dir)
        if folder is None:
            log(f"skipping {why}")
            results[name] = {"skipped": why}
            continue
        results[name] = {"folder": str(folder), "horizons": {}}
        for future in HORIZONS:
            if future // fc.info.chunk_steps > fc.info.max_tokens:
                continue
            groups = load_set(name, folder, obs, future, fc.info.dt, spec.max_agents)
            agents = sum(len(g.history) for g in groups)
            if agents < MIN_AGENTS:
                log(f"{name} {obs}->{future}: {agents} windows of {obs + future} points, fewer than {MIN_AGENTS}: "
                    "not scored")
                results[name]["horizons"][str(future)] = {"agents": agents, "too_few": True}
                continue
            log(f"{name} {obs}->{future}: {agents} agents in {len(groups)} requests")
            results[name]["horizons"][str(future)] = score_set(fc, groups, kinds, spec)
    return {"spec": asdict(spec), "kinds": [k.label for k in kinds], "sets": results,
            "mean": mean_over_sets(results)}
