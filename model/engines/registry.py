"""Checkpoints by kind: each kind's loader reads its files once (``Loaded``) and builds its engines for an
inference config (``Parts``), so that ``Forecaster.with_inference`` rebuilds them without reading again.

A manifest without ``"kind"`` is our bundle (``model.bundle``): the token policy, and the set generator
where one is attached. The baselines' checkpoints (``model.baselines.store``) say their kind.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from model.baselines.autoregressive import KIND as AR_KIND
from model.baselines.autoregressive import ARConfig, TokenTransformer
from model.baselines.diffusion_bc import KIND as DBC_KIND
from model.baselines.diffusion_bc import DiffusionBC, DiffusionBCConfig
from model.baselines.store import load_baseline
from model.bundle import load_model
from model.checkpoint import CheckpointError, read_manifest
from model.codec.chunking import ChunkGeometry
from model.codec.haq import HAQCodec
from model.codec.table import CodeTable
from model.config import CodecConfig, DataConfig, InferenceConfig, ReachConfig
from model.engines.base import Engine
from model.engines.baselines import AutoregressiveEngine, DiffusionBCEngine
from model.engines.policy import DEFAULT_OPTIONS, PolicyEngine, PolicyOptions
from model.engines.setgen import SetGeneratorEngine
from model.reach.runtime import ReachRuntime
from model.set_generator import KIND as SET_KIND
from model.set_generator import SetGenerator, SetGeneratorConfig

OURS = "reachcast"  # the kind of a bundle whose manifest names none


@dataclass(frozen=True)
class Loaded:
    """A checkpoint read from disk: its configs, its networks (in eval mode) and its reachable sets."""

    kind: str
    path: Path
    manifest: Mapping[str, Any]
    identity: str  # the bundle's identity hash: its manifest and every file
    data_cfg: DataConfig
    inference: InferenceConfig
    networks: Mapping[str, Any]  # by role: "policy", "set_generators" (a tuple), "model"
    codec: HAQCodec | None
    reach_cfg: ReachConfig | None
    reach_tensors: Mapping[str, Any] | None = field(repr=False)


@dataclass(frozen=True)
class Parts:
    """What a Forecaster serves with: the engines by name (the first is the kind's own), the code table (None
    for a model without a codec), the reachable sets (None without), and the chunk geometry."""

    engines: dict[str, Engine]
    code_table: CodeTable | None
    reach: ReachRuntime | None
    geo: ChunkGeometry


def _min_step(data_cfg: DataConfig) -> float:
    return data_cfg.stationary_speed * data_cfg.dt


def _reach(loaded: Loaded, chunk_steps: int) -> ReachRuntime | None:
    if loaded.reach_tensors is None:
        return None
    return ReachRuntime.from_tensors(loaded.reach_cfg, dict(loaded.reach_tensors), loaded.data_cfg, chunk_steps)


def _load_ours(path: Path) -> Loaded:
    m = load_model(path)
    if m.policy is None:
        raise CheckpointError(f"checkpoint {path} holds no policy (codec-only bundles cannot forecast)")
    return Loaded(OURS, Path(path), m.manifest, m.identity, m.data_cfg, m.inference,
                  {"policy": m.policy, "set_generators": m.set_generators}, m.codec, m.reach_cfg, m.reach_tensors)


def _build_ours(loaded: Loaded, inference: InferenceConfig, options: PolicyOptions) -> Parts:
    table = CodeTable.of(loaded.codec, _min_step(loaded.data_cfg))
    reach = _reach(loaded, table.geo.chunk_steps)
    engines: dict[str, Engine] = {"policy": PolicyEngine(loaded.networks["policy"], table, inference, reach,
                                                         options)}
    if loaded.networks["set_generators"]:
        engines["set"] = SetGeneratorEngine(loaded.networks["set_generators"], inference, table.geo.chunk_steps,
                                            table.geo.min_step)
    return Parts(engines, table, reach, table.geo)


def _baseline_loader(kind: str, key: str, network: Callable[[Any], Any], config: type, codec: bool):
    """A loader of a baseline checkpoint of ``kind``: its network from ``configs[key]``, and its codec."""

    def load(path: Path) -> Loaded:
        lb = load_baseline(path, kind)
        net = lb.load_into(network(lb.config(key, config)), "model")
        cod = lb.load_into(HAQCodec(lb.config("codec", CodecConfig)), "codec") if codec else None
        return Loaded(kind, Path(path), lb.manifest, lb.identity, lb.data_cfg, lb.inference, {"model": net}, cod,
                      lb.reach_cfg, lb.reach_tensors)

    return load


def _build_dbc(loaded: Loaded, inference: InferenceConfig, options: PolicyOptions) -> Parts:
    model = loaded.networks["model"]
    # Chunk geometry only for chunk_steps (tokens -> steps, reachability transitions) and min_step.
    geo = ChunkGeometry(model.cfg.chunk_steps, 0.0, _min_step(loaded.data_cfg))
    reach = _reach(loaded, geo.chunk_steps)
    return Parts({DBC_KIND: DiffusionBCEngine(model, inference, geo.min_step, reach)}, None, reach, geo)


def _build_ar(loaded: Loaded, inference: InferenceConfig, options: PolicyOptions) -> Parts:
    table = CodeTable.of(loaded.codec, _min_step(loaded.data_cfg))
    return Parts({AR_KIND: AutoregressiveEngine(loaded.networks["model"])}, table,
                 _reach(loaded, table.geo.chunk_steps), table.geo)


def _build_set(loaded: Loaded, inference: InferenceConfig, options: PolicyOptions) -> Parts:
    table = CodeTable.of(loaded.codec, _min_step(loaded.data_cfg))
    engine = SetGeneratorEngine((loaded.networks["model"],), inference, table.geo.chunk_steps, table.geo.min_step,
                                SET_KIND)
    return Parts({SET_KIND: engine}, table, _reach(loaded, table.geo.chunk_steps), table.geo)


@dataclass(frozen=True)
class Kind:
    load: Callable[[Path], Loaded]
    build: Callable[[Loaded, InferenceConfig, PolicyOptions], Parts]


KINDS: dict[str, Kind] = {
    OURS: Kind(_load_ours, _build_ours),
    DBC_KIND: Kind(_baseline_loader(DBC_KIND, "diffusion_bc", DiffusionBC, DiffusionBCConfig, False), _build_dbc),
    AR_KIND: Kind(_baseline_loader(AR_KIND, "autoregressive", TokenTransformer, ARConfig, True), _build_ar),
    SET_KIND: Kind(_baseline_loader(SET_KIND, "set_generator", SetGenerator, SetGeneratorConfig, True), _build_set),
}
BASELINE_KINDS = tuple(k for k in KINDS if k != OURS)  # what train-baseline and its checkpoints may say


def load_checkpoint(path: str | Path) -> Loaded:
    """Read any checkpoint directory; CheckpointError when it is bad or of an unknown kind."""
    path = Path(path)
    kind = read_manifest(path).get("kind") or OURS
    if kind not in KINDS:
        raise CheckpointError(f"checkpoint {path}: unknown kind {kind!r}; expected none (reachcast) or one of "
                              f"{list(BASELINE_KINDS)}")
    return KINDS[kind].load(path)


def build_parts(loaded: Loaded, inference: InferenceConfig, options: PolicyOptions = DEFAULT_OPTIONS) -> Parts:
    """The engines of a loaded checkpoint for ``inference``."""
    return KINDS[loaded.kind].build(loaded, inference, options)
