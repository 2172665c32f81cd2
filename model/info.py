"""What a loaded forecaster tells its callers: one frozen ``ModelInfo``, written once.

Ours (``model.forecaster.Forecaster``) and the baselines fill it; the service's ``GET /v1/model`` response
model and its gRPC ``ModelInfoResponse`` are built from these fields (their names, types and ``doc``
metadata), so a field added here appears in both, and a test fails until the docs and the proto list it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from model.config import DataConfig, InferenceConfig
from model.representatives import method_named


def doc(text: str) -> dict[str, str]:
    """Field metadata: the description the API schema and docs/API.md show for the field."""
    return {"doc": text}


@dataclass(frozen=True)
class ReachableSet:
    """The limits of one precomputed backward reachable set."""

    v_max: float = field(metadata=doc("top speed of the set's dynamics, m/s"))
    a_max: float = field(metadata=doc("top acceleration, m/s^2"))
    omega_max: float = field(metadata=doc("top turn rate, rad/s"))


@dataclass(frozen=True)
class ModelInfo:
    """Identity, geometry and defaults of a loaded forecaster (see docs/API.md, ``GET /v1/model``)."""

    name: str = field(metadata=doc("the model's name, from its checkpoint"))
    kind: str = field(metadata=doc('"reachcast", or the baseline\'s kind ("diffusion-bc", "autoregressive")'))
    version: str = field(metadata=doc("the model's version, from its checkpoint"))
    checkpoint_sha256: str = field(metadata=doc(
        "identity hash of the checkpoint bundle: its manifest and every file (sha256)"))
    dt: float = field(metadata=doc("seconds between trajectory points"))
    obs_steps: int = field(metadata=doc("history points the model conditions on (the last obs_steps given)"))
    min_history: int = field(metadata=doc("fewest history points accepted (>= 2)"))
    chunk_steps: int = field(metadata=doc("trajectory steps per token"))
    max_tokens: int = field(metadata=doc("longest forecast, in tokens"))
    default_tokens: int = field(metadata=doc("num_tokens of a request that gives none"))
    codebook_size: int = field(metadata=doc("tokens are in [0, codebook_size); 0 for a model without a codec"))
    context_dim: int = field(metadata=doc("context features per point; 0 when the model takes no context"))
    context_source: str = field(metadata=doc(
        '"none" | "neighbors" (computed by the service from the other agents of the same request) | '
        '"caller" (the request\'s context arrays)'))
    denoiser: str = field(metadata=doc('"transformer" | "mlp" | ...; "none" for a model that does not diffuse'))
    diffusion_steps: int = field(metadata=doc("diffusion steps K of training; 0 for a model that does not diffuse"))
    default_guidance_scale: float = field(metadata=doc(
        "guidance_scale of a request that gives none; 0 on a model without reachable sets"))
    reachable_sets: tuple[ReachableSet, ...] = field(metadata=doc(
        "the reachable sets guidance and feasibility use; empty when the model has none"))
    selection: str = field(metadata=doc("how representatives are chosen when draw > num_samples"))
    default_draw: int = field(metadata=doc("samples drawn for a request without draw (0: its num_samples)"))
    precision: str = field(metadata=doc(
        '"fp32" | "bf16": the network\'s arithmetic in this process: the bundle\'s inference.precision, '
        'or "fp32" where the CPU has no bf16 matrix kernels'))
    metrics: Mapping[str, Any] = field(metadata=doc(
        "evaluation results recorded in the checkpoint at training time"))
    engines: tuple[str, ...] = field(metadata=doc(
        'what can draw the samples: "policy" (the token diffusion policy, guided when guidance_scale > 0), "set" '
        "(the best-of-K set generator) where the bundle has one, or a baseline's kind"))
    default_engine: str = field(metadata=doc("the engine of a request that names none"))
    guidable_engines: tuple[str, ...] = field(metadata=doc(
        "the engines that can be guided (guidance_scale > 0); empty on a model without reachable sets"))

    @property
    def has_reach(self) -> bool:
        """True when the model has reachable sets: guidance and feasibility exist."""
        return bool(self.reachable_sets)

    def resolve_engine(self, engine: str | None, guidance_scale: float) -> str:
        """The engine that answers a request naming ``engine`` (None: the default) with ``guidance_scale``.

        A request that names no engine but asks for guidance goes to a guidable engine when the default
        cannot be guided. ValueError for an engine the model lacks, or guidance the engine cannot give.
        """
        if engine is None:
            engine = self.default_engine
            if guidance_scale > 0 and engine not in self.guidable_engines and self.guidable_engines:
                return self.guidable_engines[0]
        elif engine not in self.engines:
            raise ValueError(f"engine must be one of {list(self.engines)}, got {engine!r}")
        if guidance_scale > 0 and engine not in self.guidable_engines:
            why = "it has no reachable sets" if not self.reachable_sets else f"engine {engine!r} cannot be guided"
            raise ValueError(f"guidance_scale must be 0 for this model: {why}; got {guidance_scale}")
        return engine

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values (reachable sets as dicts, metrics as a dict)."""
        out = asdict(self)  # nested ReachableSets become dicts
        out["reachable_sets"] = list(out["reachable_sets"])
        out["metrics"] = dict(self.metrics)
        return out


def reachable_sets(reach: Any) -> tuple[ReachableSet, ...]:
    """``ReachRuntime.describe()`` rows as ``ReachableSet``s; none for ``reach=None``."""
    return () if reach is None else tuple(ReachableSet(**row) for row in reach.describe())


def bundle_info(manifest: Mapping[str, Any], data_cfg: DataConfig, inference: InferenceConfig, *, kind: str,
                checkpoint_sha256: str, chunk_steps: int, max_tokens: int, reach: Any, codebook_size: int = 0,
                denoiser: str = "none", diffusion_steps: int = 0, precision: str = "fp32",
                engines: tuple[str, ...] = (), guidable_engines: tuple[str, ...] = ()) -> ModelInfo:
    """``ModelInfo`` of a loaded bundle: its manifest, data and inference configs, and what the loaded model knows.

    ``checkpoint_sha256`` is the bundle's identity hash; without reachable sets the default guidance scale is 0.
    ``precision``: what the network runs at here (the baselines' networks run in fp32). ``engines``: what can
    draw (default: the kind alone); ``guidable_engines`` those of them that guide, kept only with reachable sets.
    The default engine is the inference config's ``default_engine`` where the model has it, else the first engine.
    """
    engines = engines or (kind,)
    default_engine = inference.default_engine if inference.default_engine in engines else engines[0]
    # A default request is guided only where its engine can be, and only with reachable sets.
    guided_default = reach is not None and default_engine in guidable_engines
    return ModelInfo(
        name=manifest.get("name", kind), kind=kind, version=manifest.get("version", "0"),
        checkpoint_sha256=checkpoint_sha256, dt=data_cfg.dt, obs_steps=data_cfg.obs_steps,
        min_history=data_cfg.min_history, chunk_steps=chunk_steps, max_tokens=max_tokens,
        default_tokens=inference.default_tokens, codebook_size=codebook_size, context_dim=data_cfg.context_dim,
        context_source=inference.context_source, denoiser=denoiser, diffusion_steps=diffusion_steps,
        default_guidance_scale=inference.default_guidance_scale if guided_default else 0.0,
        reachable_sets=reachable_sets(reach), selection=method_named(inference.selection),
        default_draw=inference.default_draw, precision=precision, metrics=dict(manifest.get("metrics", {})),
        engines=tuple(engines),
        default_engine=default_engine, guidable_engines=tuple(guidable_engines) if reach is not None else ())
