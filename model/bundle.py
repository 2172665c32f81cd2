"""Model bundles: the codec, the policy and (optionally) the reachable sets and a set generator, as one checkpoint.

``save_model`` writes the configs (the ``InferenceConfig`` among them) and statistics into the manifest and
the tensors into ``weights.safetensors`` (codec.*, policy.*); ``load_model`` rebuilds everything from the
manifest alone. ``manifest["build"]`` lists the commands that made the bundle, one ``BuildStep`` each, in
order; every writer appends its own.
"""

from __future__ import annotations

import dataclasses
import datetime
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from model.checkpoint import (
    IDENTITY,
    WEIGHTS,
    CheckpointError,
    load_tensors,
    prefixed,
    read_manifest,
    rewrite_bundle,
    save_bundle,
)
from model.codec.haq import HAQCodec
from model.config import (
    DATA_ADDED_KEYS,
    INFERENCE_ADDED_KEYS,
    INFERENCE_RENAMED_KEYS,
    CodecConfig,
    DataConfig,
    InferenceConfig,
    PolicyConfig,
    ReachConfig,
    from_dict,
    to_dict,
    with_old_keys,
)
from model.diffusion.policy import ActionPolicy
from model.set_generator import SET_GENERATOR_ADDED_KEYS, SetGenerator, SetGeneratorConfig

REACH_FILE = "reach.safetensors"
SET_GENERATOR_FILE = "set_generator.safetensors"  # the best-of-K set generator's weights, when one is attached
MEMBERS_KEY = "set_generator_members"  # configs key: how many set generators the file holds (absent: 1)
BUNDLE_TOKEN = "<bundle>"  # stands for the bundle's own directory in a recorded command line


@dataclass(frozen=True)
class BuildStep:
    """One command that wrote the bundle: its argv (``BUNDLE_TOKEN`` for the bundle's own path), when, how long."""

    argv: tuple[str, ...]
    started: float  # time.time() when the command began (written as an ISO date)

    def record(self) -> dict[str, Any]:
        at = datetime.datetime.fromtimestamp(self.started, datetime.UTC).isoformat(timespec="seconds")
        return {"argv": list(self.argv), "at": at, "seconds": round(time.time() - self.started, 1)}


def command_step(argv: list[str], bundle: str | Path) -> BuildStep:
    """``reachcast argv...`` starting now, with the bundle's own path (``bundle``) written as ``<bundle>``."""
    bundle = str(bundle)
    tokens = []
    for token in argv:
        if token == bundle:
            token = BUNDLE_TOKEN
        elif token.startswith("--") and token.endswith("=" + bundle):
            token = token[: -len(bundle)] + BUNDLE_TOKEN
        tokens.append(token)
    return BuildStep(("reachcast", *tokens), time.time())


def build_history(manifest: dict[str, Any] | None, step: BuildStep | None) -> list[dict[str, Any]]:
    """The build list of a bundle written from ``manifest`` (None: from scratch) by ``step``."""
    previous = list(manifest.get("build", [])) if manifest is not None else []
    return previous + ([step.record()] if step is not None else [])


@dataclass
class LoadedModel:
    path: Path
    manifest: dict[str, Any]
    data_cfg: DataConfig
    codec: HAQCodec
    policy: ActionPolicy | None
    reach_cfg: ReachConfig | None
    reach_tensors: dict[str, torch.Tensor] | None
    inference: InferenceConfig
    # The best-of-K set generators (members of one ensemble, trained alike from different seeds), when attached.
    set_generators: tuple[SetGenerator, ...] = ()

    @property
    def set_generator(self) -> SetGenerator | None:
        """The first set generator, or None when none was attached."""
        return self.set_generators[0] if self.set_generators else None

    @property
    def identity(self) -> str:
        """The bundle's identity hash (manifest and every file): what ``/v1/model`` calls checkpoint_sha256."""
        return self.manifest[IDENTITY]


def save_model(path: str | Path, data_cfg: DataConfig, codec: HAQCodec, policy: ActionPolicy | None,
               info: dict[str, Any], inference: InferenceConfig,
               reach: tuple[ReachConfig, dict[str, torch.Tensor]] | None = None) -> Path:
    """Write a bundle; ``info`` holds name, version, provenance, metrics, build and the like."""
    weights = {f"codec.{k}": v for k, v in codec.state_dict().items()}
    configs = {"data": to_dict(data_cfg), "codec": to_dict(codec.cfg), "inference": to_dict(inference)}
    if policy is not None:
        check_inference(inference, policy.cfg, path)
        weights.update({f"policy.{k}": v for k, v in policy.state_dict().items()})
        configs["policy"] = to_dict(policy.cfg)
        info = dict(info, normalizer={"mean": policy.normalizer.mean.tolist(), "std": policy.normalizer.std.tolist()})
    files = {WEIGHTS: weights}
    if reach is not None:
        configs["reach"] = to_dict(reach[0])
        files[REACH_FILE] = reach[1]
    return save_bundle(path, dict(info, configs=configs), files)


def config_of(manifest: dict[str, Any], key: str, cls, path: str | Path):
    """The frozen config ``cls`` stored under ``configs[key]``; CheckpointError if absent or bad.

    An inference, data or set-generator config written before one of ``INFERENCE_ADDED_KEYS`` / ``DATA_ADDED_KEYS``
    / ``SET_GENERATOR_ADDED_KEYS`` existed reads that key as the value that is what the bundle did then, and an
    inference key of ``INFERENCE_RENAMED_KEYS`` as its new name; every other missing key is an error.
    """
    old_keys = {InferenceConfig: (INFERENCE_ADDED_KEYS, INFERENCE_RENAMED_KEYS), DataConfig: (DATA_ADDED_KEYS, None),
                SetGeneratorConfig: (SET_GENERATOR_ADDED_KEYS, None)}.get(cls)
    try:
        data = manifest["configs"][key]
        if old_keys and isinstance(data, dict):
            data = with_old_keys(data, *old_keys)
        return from_dict(cls, data)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path}: bad or missing config {key!r} ({err})") from None


def check_default_engine(inference: InferenceConfig, configs: dict[str, Any], path: str | Path) -> None:
    """CheckpointError when the inference config names the set generator and the bundle has none."""
    if inference.default_engine == "set" and "set_generator" not in configs:
        raise CheckpointError(f"checkpoint {path}: inference default_engine 'set' needs a set generator in the bundle "
                              f"(reachcast attach-set-generator); this one has none")


def check_inference(inference: InferenceConfig, pc: PolicyConfig, path: str | Path) -> None:
    """CheckpointError when the inference config asks for what this policy cannot do."""
    if inference.sampler == "ddim" and inference.steps > pc.diffusion_steps:
        raise CheckpointError(f"checkpoint {path}: inference steps must be in [1, {pc.diffusion_steps}] (the policy's "
                              f"diffusion_steps), got {inference.steps}")
    if inference.final_tokens == "sample" and pc.prediction != "codes":
        raise CheckpointError(f"checkpoint {path}: inference final_tokens 'sample' needs a policy that predicts codes, "
                              f"this one predicts {pc.prediction!r}")
    if inference.default_tokens > pc.max_tokens:
        raise CheckpointError(f"checkpoint {path}: inference default_tokens must be <= max_tokens={pc.max_tokens}, "
                              f"got {inference.default_tokens}")


def _load_state(module: torch.nn.Module, state: dict[str, torch.Tensor], what: str, path: Path) -> None:
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {path}: {what} weights do not match the manifest's config ({err})") from None


def load_model(path: str | Path) -> LoadedModel:
    """Rebuild a bundle from its manifest; raises CheckpointError for anything wrong."""
    path = Path(path)
    manifest = read_manifest(path)
    if "configs" not in manifest or not isinstance(manifest["configs"], dict):
        raise CheckpointError(f"checkpoint {path}: the manifest has no configs")
    inference = config_of(manifest, "inference", InferenceConfig, path)
    tensors = load_tensors(path, manifest, WEIGHTS)
    data_cfg = config_of(manifest, "data", DataConfig, path)
    codec = HAQCodec(config_of(manifest, "codec", CodecConfig, path))
    _load_state(codec, prefixed(tensors, "codec"), "codec", path)
    codec.eval()
    policy = None
    if "policy" in manifest["configs"]:
        policy = ActionPolicy(config_of(manifest, "policy", PolicyConfig, path))
        check_inference(inference, policy.cfg, path)
        _load_state(policy, prefixed(tensors, "policy"), "policy", path)
        policy.eval()
    reach_cfg = reach_tensors = None
    if REACH_FILE in manifest["files"]:
        reach_cfg = config_of(manifest, "reach", ReachConfig, path)
        reach_tensors = load_tensors(path, manifest, REACH_FILE)
    check_default_engine(inference, manifest["configs"], path)
    set_generators = ()
    if "set_generator" in manifest["configs"]:
        cfg = config_of(manifest, "set_generator", SetGeneratorConfig, path)
        count = manifest["configs"].get(MEMBERS_KEY, 1)  # absent: the bundles of one generator written before
        if not isinstance(count, int) or isinstance(count, bool) or count < 1:
            raise CheckpointError(f"checkpoint {path}: {MEMBERS_KEY} must be an integer >= 1, got {count!r}")
        state = load_tensors(path, manifest, SET_GENERATOR_FILE)
        set_generators = tuple(SetGenerator(cfg) for _ in range(count))
        for i, member in enumerate(set_generators):
            _load_state(member, member_state(state, i), f"set generator {i}", path)
            member.eval()
    return LoadedModel(path, manifest, data_cfg, codec, policy, reach_cfg, reach_tensors, inference, set_generators)


def member_state(state: dict[str, torch.Tensor], index: int) -> dict[str, torch.Tensor]:
    """Member ``index``'s tensors of a set-generator file: the first member's keys are unprefixed (as a file of
    one generator has them), member i's start with ``member<i>.``."""
    if index == 0:
        return {k: v for k, v in state.items() if not k.startswith("member")}
    return prefixed(state, f"member{index}")


def _updated_inference(manifest: dict[str, Any], changes: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """The manifest's inference config with ``changes``, checked against its policy, as a dict."""
    current = config_of(manifest, "inference", InferenceConfig, path)
    unknown = set(changes) - {f.name for f in dataclasses.fields(InferenceConfig)}
    if unknown:
        raise ValueError(f"unknown inference settings {sorted(unknown)}")
    inference = dataclasses.replace(current, **changes)
    if "policy" in manifest["configs"]:
        check_inference(inference, config_of(manifest, "policy", PolicyConfig, path), path)
    check_default_engine(inference, manifest["configs"], path)
    return to_dict(inference)


def set_inference(path: str | Path, changes: dict[str, Any], step: BuildStep | None,
                  out: str | Path | None = None) -> Path:
    """Rewrite bundle ``path`` (to ``out``, default in place) with its inference config updated by ``changes``.

    Tensor files are copied byte for byte; ValueError/CheckpointError for a setting the bundle cannot take.
    """
    manifest = read_manifest(path)
    configs = dict(manifest["configs"], inference=_updated_inference(manifest, changes, path))
    return rewrite_bundle(path, dict(manifest, configs=configs, build=build_history(manifest, step)), out)


def add_reach(path: str | Path, reach_cfg: ReachConfig, cache: dict[str, Any], changes: dict[str, Any] | None = None,
              step: BuildStep | None = None, solve_seconds: float | None = None) -> Path:
    """Rewrite a bundle with reachable sets ``cache`` (the dict of ``reach.solver.build_cache``).

    ``changes`` updates the inference config at the same time (for example the default guidance scale);
    ``solve_seconds`` (None: copied, not solved) goes into ``metrics.train_seconds.reach``.
    """
    manifest = read_manifest(path)
    configs = dict(manifest["configs"], inference=_updated_inference(manifest, changes or {}, path),
                   reach=to_dict(reach_cfg))
    tensors = {k: torch.as_tensor(v) for k, v in cache.items()}
    body = dict(manifest, configs=configs, build=build_history(manifest, step))
    if solve_seconds is not None:
        metrics = dict(manifest.get("metrics", {}))
        metrics["train_seconds"] = dict(metrics.get("train_seconds", {}), reach=solve_seconds)
        body["metrics"] = metrics
    return rewrite_bundle(path, body, files={REACH_FILE: tensors})


def attach_set_generator(path: str | Path, members: list[SetGenerator], codec_states: list[dict[str, torch.Tensor]],
                         metrics: list[dict[str, Any]], changes: dict[str, Any] | None = None,
                         step: BuildStep | None = None, out: str | Path | None = None) -> Path:
    """Rewrite bundle ``path`` (to ``out``, default in place) with the set generators ``members``
    (``set_generator.safetensors``), replacing any it had. Several are members of one ensemble: each draw is
    made by one of them (``model.set_generator.DrawPlan``), so they must share one config (seeds may differ).

    ``codec_states`` (one per member) are the codecs they were trained over: each must be this bundle's, tensor
    for tensor, since the draws are served as this codec's tokens. ``metrics`` (one per member) go into
    ``metrics.set_generator`` (the first's, with all of them under ``members`` when there are several);
    ``changes`` updates the inference config at the same time (for example ``default_engine="set"``).
    """
    if not members or len(metrics) != len(members) or len(codec_states) != len(members):
        raise ValueError("attach at least one set generator, with one codec state and one metrics record each")
    cfg = members[0].cfg
    if any(m.cfg != cfg for m in members):
        raise ValueError("the set generators of one ensemble must share one config (only their seeds may differ)")
    loaded = load_model(path)
    if cfg.context_dim != loaded.data_cfg.context_dim or cfg.obs_steps != loaded.data_cfg.obs_steps:
        raise ValueError(f"the set generator reads {cfg.obs_steps} steps of {cfg.context_dim} context "
                         f"values; bundle {path} has {loaded.data_cfg.obs_steps} of {loaded.data_cfg.context_dim}")
    if loaded.policy is not None and cfg.max_steps < loaded.policy.cfg.max_tokens * loaded.codec.cfg.chunk_steps:
        raise ValueError(f"the set generator draws {cfg.max_steps} steps, fewer than the policy's "
                         f"{loaded.policy.cfg.max_tokens} tokens of {loaded.codec.cfg.chunk_steps} steps")
    own = loaded.codec.state_dict()
    for i, codec_state in enumerate(codec_states):
        if own.keys() != codec_state.keys() or any(not torch.equal(own[k], codec_state[k]) for k in own):
            raise ValueError(f"set generator {i} was trained over another codec than the one of bundle {path}")
    manifest = loaded.manifest
    configs = {k: v for k, v in manifest["configs"].items() if k != MEMBERS_KEY}
    configs["set_generator"] = to_dict(cfg)
    if len(members) > 1:
        configs[MEMBERS_KEY] = len(members)
    inference = _updated_inference(dict(manifest, configs=configs), changes or {}, path)
    record = dict(metrics[0], members=metrics) if len(members) > 1 else metrics[0]
    body = dict(manifest, configs=dict(configs, inference=inference), build=build_history(manifest, step),
                metrics=dict(manifest.get("metrics", {}), set_generator=record))
    tensors = {(f"member{i}.{k}" if i else k): v for i, m in enumerate(members) for k, v in m.state_dict().items()}
    return rewrite_bundle(path, body, out, files={SET_GENERATOR_FILE: tensors})
