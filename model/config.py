"""Frozen configuration dataclasses; every checkpoint stores them in its manifest.

Each dataclass round-trips through a plain dict (``to_dict`` / ``from_dict``) so that a
checkpoint can be rebuilt from its JSON manifest alone, without pickle.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, TypeVar

from model.representatives import ALL_METHODS as REPRESENTATIVE_METHODS

T = TypeVar("T")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    return dataclasses.asdict(cfg)


def with_old_keys(data: dict[str, Any], added: dict[str, Any],
                  renamed: dict[str, str] | None = None) -> dict[str, Any]:
    """A stored config of any version as today's keys: a ``renamed`` key under its new name, and a key ``added``
    since it was written as the value that is what it did then (for ``from_dict``)."""
    renamed = renamed or {}
    return {**added, **{renamed.get(k, k): v for k, v in data.items()}}


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Rebuild ``cls`` from a dict holding every field; unknown and missing keys are both errors.

    A missing key never takes today's default: a bundle written before a default changed must not change
    behaviour silently (``reachcast upgrade-checkpoint`` fills older bundles explicitly).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown, missing = set(data) - names, names - set(data)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    if missing:
        raise ValueError(f"{cls.__name__}: missing config keys {sorted(missing)}")
    kwargs = {}
    for key, value in data.items():
        # JSON has no tuples: restore the tuple-typed fields.
        kwargs[key] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)


@dataclass(frozen=True)
class DataConfig:
    dt: float = 0.4  # seconds between points (ETH/UCY is 2.5 Hz)
    obs_steps: int = 8  # history points the policy conditions on
    future_steps: int = 24  # longest future a training window holds
    min_future_steps: int = 12  # shortest future a training window holds
    min_history: int = 2  # fewest history points accepted (two give a velocity)
    context_sectors: int = 8  # angular sectors of the social context, in the agent frame
    context_radius: float = 4.0  # meters; neighbours farther away are not seen
    stationary_speed: float = 0.1  # m/s below which an agent has no heading of its own
    history_keep: int = 8  # history points the reachability checks read (raised to chunk_steps + 1)
    context_kind: str = "sectors"  # "sectors": nearness per sector; "tracks": the nearest neighbours' motion
    context_neighbors: int = 4  # neighbours a "tracks" context describes, nearest first

    def __post_init__(self):
        problems = [_choice("context_kind", self.context_kind, CONTEXT_KINDS)]
        for name, low in (("context_sectors", 0), ("context_neighbors", 0)):
            value = getattr(self, name)
            if not _is_int(value) or value < low:
                problems.append(f"{name} must be an integer >= {low}, got {value!r}")
        problems = [p for p in problems if p]
        if problems:
            raise ValueError("DataConfig: " + "; ".join(problems))

    @property
    def context_dim(self) -> int:
        if self.context_kind == "tracks":
            return TRACK_FEATURES * self.context_neighbors
        return self.context_sectors


@dataclass(frozen=True)
class CodecConfig:
    chunk_steps: int = 4  # trajectory steps per token
    codebook_size: int = 256  # number of bottom codes (tokens)
    code_dim: int = 128  # width of a code vector
    top_codebook_size: int = 64  # number of top (context) codes
    hidden: int = 256  # width of the encoder/decoder MLPs
    beta: float = 1.0  # commitment weight of paper eq. (3)
    hierarchical: bool = True  # False gives the plain VQ-VAE of the ablation
    scale_floor: float = 0.12  # meters per step; chunks are normalised by max(entry step, floor)
    context_dim: int = 8  # social context features per step (0: none)
    ema_decay: float = 0.99  # codebook EMA decay
    dead_code_threshold: float = 0.03  # EMA hits per batch under which a code is restarted


@dataclass(frozen=True)
class PolicyConfig:
    denoiser: str = "transformer"  # "transformer" or "mlp"
    d_model: int = 128  # width of the history encoding and of the transformer
    hidden: int = 256  # width of the MLP denoiser's hidden layers
    n_heads: int = 4  # attention heads of the transformer denoiser
    n_layers: int = 2  # transformer encoder blocks (paper: 2)
    diffusion_steps: int = 10  # K in the paper
    max_tokens: int = 6  # longest token sequence the policy samples
    n_bits: int = 8  # log2(codebook_size)
    prediction: str = "codes"  # denoiser output: "codes" (code logits -> clean bits), "sample" or "epsilon"
    obs_steps: int = 8  # history points the policy sees
    context_dim: int = 8  # social context features per step
    history_dropout: float = 0.5  # share of training windows whose history is truncated


@dataclass(frozen=True)
class ReachConfig:
    v_max: tuple[float, ...] = (1.0, 2.0, 3.0)  # m/s, one set of grids per value (ascending)
    a_max: float = 1.5  # m/s^2, bound on |dv/dt|
    omega_max: float = 2.0  # rad/s, bound on |dtheta/dt|
    extent_margin: float = 0.2  # slice k's (x, y) half width is (v_max*k*dt + target_radius)*(1 + margin)
    nx: int = 31  # odd; grid points along x and y (only y >= 0 is stored: mirror symmetry)
    nv: int = 9  # grid points along speed, over [0, v_max]
    ntheta: int = 20  # even; grid points along heading (periodic)
    n_v0: int = 5  # target-speed bins per set, evenly spaced over [0, v_max]; interpolated between
    target_radius: float = 0.3  # meters around the target position
    speed_tol: float = 0.3  # m/s, velocity error along the target heading (raised to min_tol_cells v cells)
    velocity_tol: float = 0.3  # m/s, smallest velocity error across the target heading
    heading_tol: float = 0.5  # rad; across tolerance >= v0 * heading_tol (raised to min_tol_cells cells)
    min_tol_cells: float = 2.0  # no tolerance is thinner than this many grid cells
    substeps: int = 2  # solver steps per dt; controls switch at most this often
    tube: bool = False  # False: reach exactly k*dt later (per slice); True: within <= k*dt
    speed_margin: float = 0.3  # m/s added to the fastest history step before picking a v_max set
    softness: float = 0.1  # epsilon of the soft indicator sigmoid(-V / eps), V in meters


@dataclass(frozen=True)
class TrainConfig:
    """How a bundle was trained; the defaults are the values that built the shipped checkpoint."""

    seed: int = 0
    batch_size: int = 128
    codec_epochs: int = 40
    codec_lr: float = 1e-3
    policy_epochs: int = 12
    policy_lr: float = 1e-3
    weight_decay: float = 1e-4
    max_batches_per_epoch: int = 400  # 0: the whole split each epoch
    encode_beam: int = 1  # beam of the closed-loop encoding that makes the policy's target tokens
    val_stride: int = 2  # model selection on every n-th validation window (speed)
    # Recipe options (the accuracy benchmark compares them); the defaults train as bundles did before they existed.
    augment_copies: int = 0  # extra copies of every training recording, each rotated by a random angle
    augment_reflect: float = 0.5  # share of those copies that are also mirrored (y -> -y)
    augment_scale: float = 1.0  # those copies' positions (so speeds) scaled log-uniformly in [1/s, s] (1: off)
    history_noise_m: float = 0.0  # std (m) of i.i.d. noise on the observed points the policy sees, fresh each epoch
    history_noise_per_track: bool = False  # each track's std uniform in [0, history_noise_m] instead
    train_context: str = "recording"  # policy context: "recording" (every track) or "request" (as the service)
    # The policy's epoch kept: lowest "val_loss" or "val_min_ade" (minADE@K of samples on val windows).
    epoch_metric: str = "val_loss"
    epoch_metric_samples: int = 20  # K of that minADE@K
    epoch_metric_windows: int = 500  # val windows it samples, evenly spaced (0: all)
    patience: int = 0  # stop after this many epochs without a better epoch metric (0: never)
    ema_decay: float = 0.0  # EMA of the policy weights, validated and saved instead of the last step (0: off)
    lr_schedule: str = "cosine"  # "cosine" or "constant", per epoch, after the warm-up
    lr_warmup_epochs: int = 0  # linear warm-up of the policy's learning rate
    extra: dict[str, Any] = field(default_factory=dict)  # free-form notes carried into the manifest

    def __post_init__(self):
        # Checked here, before any work: a bad value found by the policy stage would cost the codec's training.
        problems = list(_train_problems(self))
        if problems:
            raise ValueError("train config: " + "; ".join(problems))


CONTEXT_KINDS = ("sectors", "tracks")
TRACK_FEATURES = 5  # per neighbour of a "tracks" context: offset (2), relative velocity (2), presence (1)
# Data keys added to format 2 after bundles were written with it, and the value that is what those bundles
# did (frozen here, not today's default): a manifest without such a key reads as that value.
DATA_ADDED_KEYS: dict[str, Any] = {"context_kind": "sectors", "context_neighbors": 4}
TRAIN_CONTEXTS = ("recording", "request")
EPOCH_METRICS = ("val_loss", "val_min_ade")
# TrainConfig keys renamed after bundles were written with the old names: a manifest's train config with an old
# name reads as the new one (model.train.read_train_config).
TRAIN_RENAMED_KEYS = {"select_by": "epoch_metric", "select_samples": "epoch_metric_samples",
                      "select_windows": "epoch_metric_windows"}
# TrainConfig keys added after bundles were written without them, and the value that is what those bundles did.
TRAIN_ADDED_KEYS: dict[str, Any] = {"augment_scale": 1.0, "history_noise_m": 0.0, "history_noise_per_track": False}
LR_SCHEDULES = ("cosine", "constant")


GUIDE_POINTS = ("provisional", "pred_x0")  # Algorithm 1's provisional draw A'_k, or the clean estimate
SAMPLERS = ("ddpm", "ddim")
SOFT_DECODES = ("table", "code_vector")
CONTEXT_SOURCES = ("none", "neighbors", "caller")
PRECISIONS = ("fp32", "bf16")  # the network's arithmetic at serving time (model.diffusion.inference)
# How the last reverse step turns the denoiser's code distribution into each token (model.diffusion.sampler):
# "threshold" rounds its expected bits, "sample" draws the code from it.
FINAL_TOKENS = ("threshold", "sample")
# Inference keys added to format 2 after bundles were written with it, and the value that is what those
# bundles did (frozen here, not today's default): a manifest without such a key reads as that value.
INFERENCE_ADDED_KEYS: dict[str, Any] = {"final_tokens": "threshold", "noise_scale": 1.0, "compile_guidance": False,
                                        "default_engine": "policy", "set_beam": 4, "set_noise_scale": 1.0,
                                        "set_mirror": False}
# Inference keys renamed after bundles were written with the old names: a manifest's old key reads as the new one.
INFERENCE_RENAMED_KEYS = {"generator": "default_engine"}
# The engines of a bundle of ours that can be its default (what draws a request that names no engine): the token
# diffusion policy (the paper; guided by the reachable sets), or the best-of-K set generator (model.set_generator;
# one network pass per draw, no guidance).
DEFAULT_ENGINES = ("policy", "set")
# How representatives are chosen when a request draws more than it returns (model.representatives); "none",
# the value of bundles written before there was a choice, means the first method, k-medoids.
SELECTIONS = ("none", *REPRESENTATIVE_METHODS)


@dataclass(frozen=True)
class InferenceConfig:
    """What a bundle does at serving time; stored in its manifest and covered by its identity hash.

    Change it with ``reachcast set-inference`` (or ``reachcast brs`` / ``train``), never by editing the
    manifest. Limits that need the model (steps <= diffusion_steps, default_tokens <= max_tokens) are
    checked when a bundle loads (``model.bundle.check_inference``).
    """

    sampler: str = "ddpm"  # "ddpm": ancestral over all K steps (the paper); "ddim": deterministic, `steps` of them
    steps: int = 0  # DDIM steps, 1 .. K; must be 0 with "ddpm" (it always runs all K)
    default_guidance_scale: float = 1.0  # scale a request without one gets (0: guidance off; no sets: 0)
    # The guidance plan (model.diffusion.sampler.GuidancePlan). The paper's Algorithm 1 is ("provisional", 0,
    # 1.0, 0.5, "code_vector"); these defaults raise feasibility where that plan did not, at half its cost.
    guide_point: str = "pred_x0"  # gradient at the clean estimate, or Algorithm 1's "provisional" A'_k
    guide_last_steps: int = 5  # guide only the last n reverse steps (0: every step)
    guide_gain: float = 90.0  # multiplies the requested guidance scale (scale 1 = this strength)
    bit_temperature: float = 0.25  # soft relaxation bits -> code probabilities inside the guidance
    soft_decode: str = "table"  # "table": E[decoded chunk]; "code_vector": decoder(E[code vector]) (paper)
    encode_beam: int = 16  # beam of /v1/encode's closed-loop search (1: greedy)
    context_source: str = "neighbors"  # "none" | "neighbors" (from the other agents) | "caller" (given)
    default_tokens: int = 3  # forecast length, in tokens, of a request without num_tokens
    precision: str = "fp32"  # network arithmetic: "fp32", or "bf16" (weights cast once; AMX matmuls on x86)
    compile: bool = False  # torch.compile the denoiser (inductor; compiled at load, so every start is slower)
    # torch.compile the BRS lookup of guidance's by-hand gradient (table decoding; model.reach.compiled_gradient):
    # one graph for every token count and batch, compiled at load (so every start is slower).
    compile_guidance: bool = False
    default_draw: int = 0  # samples drawn for a request without `draw` (0: its num_samples)
    selection: str = "none"  # how representatives of the draw are chosen (SELECTIONS; "none": k-medoids)
    final_tokens: str = "threshold"  # last step: round the expected bits, or "sample" each code (FINAL_TOKENS)
    # Std of the start noise A_K (1: the model's prior N(0, I)): a sampler temperature. Choose it on a val
    # split, never on a test scene.
    noise_scale: float = 1.0
    # The engine of a request that names none (DEFAULT_ENGINES): "set" needs a bundle with a set generator
    # (reachcast attach-set-generator), which then draws every unguided request's samples; it cannot guide, so a
    # request with guidance_scale > 0 and no engine still gets the guided policy (at noise_scale).
    default_engine: str = "policy"
    # Beam of the closed-loop search that turns the set generator's draws into tokens (encode_beam is
    # /v1/encode's): a narrow beam suffices, since a draw is already a plausible future and the search only
    # has to find its nearest tokens, and every draw pays for the beam.
    set_beam: int = 4
    set_noise_scale: float = 1.0  # std of the set generator's noise z (1: as it was trained)
    # Each set-generator draw is made, with probability 1/2, in the mirrored world (y -> -y) and mirrored back:
    # the draws then come from the generator made mirror-symmetric. A generator trained on a few recordings
    # (half of their rotated copies mirrored) keeps a left/right bias that a mirror-image scene does not share.
    # Off for requests that send their own contexts (context_source "caller"): those cannot be mirrored.
    set_mirror: bool = False

    def __post_init__(self):
        problems = list(_inference_problems(self))
        if problems:
            raise ValueError("inference config: " + "; ".join(problems))

    @property
    def ddim_steps(self) -> int | None:
        """The sampler as ``reverse_sample`` takes it: None for DDPM, else the number of DDIM steps."""
        return self.steps if self.sampler == "ddim" else None


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> str | None:
    return None if value in choices else f"{name} must be one of {list(choices)}, got {value!r}"


def noise_law_problem(sigma: Any, per_track: Any) -> str | None:
    """The problem of a history-noise law (shared by ``TrainConfig`` and ``model.fitting.FitConfig``), or None."""
    if not isinstance(per_track, bool):
        return f"history_noise_per_track must be true or false, got {per_track!r}"
    if per_track and not (_is_number(sigma) and sigma > 0):
        return f"history_noise_per_track needs history_noise_m > 0 (the largest std), got {sigma!r}"
    return None


def _train_problems(c: TrainConfig):
    """Every field's problem, as one message each."""
    checks = [noise_law_problem(c.history_noise_m, c.history_noise_per_track),
              _choice("train_context", c.train_context, TRAIN_CONTEXTS),
              _choice("epoch_metric", c.epoch_metric, EPOCH_METRICS),
              _choice("lr_schedule", c.lr_schedule, LR_SCHEDULES)]
    for name, low in (("seed", 0), ("batch_size", 1), ("codec_epochs", 0), ("policy_epochs", 1),
                      ("max_batches_per_epoch", 0), ("encode_beam", 1), ("val_stride", 1), ("augment_copies", 0),
                      ("epoch_metric_samples", 1), ("epoch_metric_windows", 0), ("patience", 0),
                      ("lr_warmup_epochs", 0)):
        value = getattr(c, name)
        if not _is_int(value) or value < low:
            checks.append(f"{name} must be an integer >= {low}, got {value!r}")
    for name, ok, rule in (("codec_lr", lambda v: v > 0, "> 0"), ("policy_lr", lambda v: v > 0, "> 0"),
                           ("weight_decay", lambda v: v >= 0, ">= 0"), ("history_noise_m", lambda v: v >= 0, ">= 0"),
                           ("augment_reflect", lambda v: 0 <= v <= 1, "in [0, 1]"),
                           ("augment_scale", lambda v: v >= 1, ">= 1 (1: off)"),
                           ("ema_decay", lambda v: 0 <= v < 1, "in [0, 1) (0: off)")):
        value = getattr(c, name)
        if not _is_number(value) or not ok(value):
            checks.append(f"{name} must be a finite number {rule}, got {value!r}")
    if not isinstance(c.extra, dict):
        checks.append(f"extra must be a dict, got {type(c.extra).__name__}")
    return [p for p in checks if p]


def _inference_problems(c: InferenceConfig):
    """Every field's problem, as one message each (None-free)."""
    checks = [
        _choice("sampler", c.sampler, SAMPLERS), _choice("guide_point", c.guide_point, GUIDE_POINTS),
        _choice("soft_decode", c.soft_decode, SOFT_DECODES),
        _choice("context_source", c.context_source, CONTEXT_SOURCES),
        _choice("precision", c.precision, PRECISIONS), _choice("selection", c.selection, SELECTIONS),
        _choice("final_tokens", c.final_tokens, FINAL_TOKENS),
        _choice("default_engine", c.default_engine, DEFAULT_ENGINES),
    ]
    if c.default_engine == "set" and c.default_guidance_scale != 0:
        checks.append(f"default_guidance_scale must be 0 with default_engine 'set' (the set generator draws only "
                      f"unguided requests), got {c.default_guidance_scale!r}")
    if not _is_int(c.steps) or c.steps < 0:
        checks.append(f"steps must be an integer >= 0, got {c.steps!r}")
    elif c.sampler == "ddpm" and c.steps != 0:
        checks.append(f"steps must be 0 with sampler 'ddpm' (it runs all K steps), got {c.steps}")
    elif c.sampler == "ddim" and c.steps < 1:
        checks.append("steps must be >= 1 with sampler 'ddim'")
    if not _is_number(c.default_guidance_scale) or c.default_guidance_scale < 0:
        checks.append(f"default_guidance_scale must be a finite number >= 0, got {c.default_guidance_scale!r}")
    if not _is_int(c.guide_last_steps) or c.guide_last_steps < 0:
        checks.append(f"guide_last_steps must be an integer >= 0 (0: every step), got {c.guide_last_steps!r}")
    for name in ("guide_gain", "bit_temperature", "noise_scale", "set_noise_scale"):
        value = getattr(c, name)
        if not _is_number(value) or not value > 0:
            checks.append(f"{name} must be a finite number > 0, got {value!r}")
    for name, low in (("encode_beam", 1), ("default_tokens", 1), ("default_draw", 0), ("set_beam", 1)):
        value = getattr(c, name)
        if not _is_int(value) or value < low:
            checks.append(f"{name} must be an integer >= {low}, got {value!r}")
    for name in ("compile", "compile_guidance", "set_mirror"):
        if not isinstance(getattr(c, name), bool):
            checks.append(f"{name} must be true or false, got {getattr(c, name)!r}")
    return [p for p in checks if p]
