"""The Forecaster: the one object the service and the scripts call.

It holds the codec, the policy, the decoded code table and the reachable sets in memory, and runs
batched ``forecast``, ``encode`` and ``decode``. Requests passed together are batched into one
network call; each request draws its noise from its own seeded generator, so its result does not
depend on the others. Trajectories are always ``decode(history, tokens)`` of the sampled tokens.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.bundle import load_model
from model.codec.chunking import ChunkGeometry, decode_from, encode_search, start_frames
from model.codec.haq import HAQCodec
from model.config import InferenceConfig
from model.diffusion.bits import bit2int
from model.diffusion.inference import InferencePolicy, runnable_precision
from model.diffusion.sampler import GuidancePlan, SampleNoise, reverse_sample
from model.info import ModelInfo, bundle_info
from model.representatives import SELECTION, choose, select, selection_method
from model.scene import scene_features
from model.set_generator import DrawPlan, SetGenerator, draw_world_plan, encode_draws

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "default"
logger = logging.getLogger("reachcast.model")


@dataclass(frozen=True)
class SceneRequest:
    histories: list[np.ndarray]  # per agent (T_i, 2) world frame, spaced dt, T_i >= min_history
    num_samples: int
    num_tokens: int
    guidance_scale: float
    seed: int
    contexts: list[np.ndarray] | None = None  # per agent (T_i, context_dim), context_source "caller" only
    draw: int = 0  # samples drawn per agent, of which num_samples representatives are kept; 0: num_samples
    engine: str | None = None  # what draws the samples (ModelInfo.engines); None: resolve_engine's choice

    @property
    def drawn(self) -> int:
        """Samples actually drawn per agent (M >= num_samples)."""
        return max(self.draw, self.num_samples)

    def generator(self) -> torch.Generator:
        """A fresh generator for this request's noise, seeded by its seed (torch takes seeds below 2**63)."""
        return torch.Generator().manual_seed(int(self.seed) % (2 ** 63))


@dataclass(frozen=True)
class SceneForecast:
    trajectories: np.ndarray  # (A, S, num_tokens * chunk_steps, 2) world frame, future only
    tokens: np.ndarray  # (A, S, num_tokens) int64
    feasibility: np.ndarray | None  # (A, S) in [0, 1]; None when the model has no reachable sets
    weights: np.ndarray  # (A, S) share of the drawn samples each stands for; rows sum to 1, decreasing


def scene_forecast(traj: np.ndarray, tokens: np.ndarray, feas: np.ndarray | None,
                   req: SceneRequest, selection: str = SELECTION, weights: np.ndarray | None = None) -> SceneForecast:
    """The forecast of one request from its A * M drawn rows, agent-major: (R, H, 2), (R, tau), (R,) or None.

    With M > num_samples the representatives of each agent's M samples are kept (model.representatives).
    ``weights`` (A, num_samples): the rows are representatives already chosen, with these weights
    (``kept_draws``).
    """
    drawn = req.drawn if weights is None else req.num_samples
    shape = (len(req.histories), drawn)
    traj, tokens = traj.reshape(*shape, *traj.shape[1:]), tokens.reshape(*shape, -1)
    feas = None if feas is None else feas.reshape(shape)
    if weights is not None:
        return SceneForecast(traj, tokens, feas, weights)
    if req.drawn == req.num_samples:
        return SceneForecast(traj, tokens, feas, np.full(shape, 1.0 / req.num_samples))
    return SceneForecast(*select(traj, tokens, feas, req.num_samples, selection))


def kept_draws(draws: np.ndarray, histories: list[np.ndarray], num_samples: int, feasibility,
               selection: str = SELECTION) -> tuple[np.ndarray, np.ndarray]:
    """The draws ``(A, K, H, 2)`` a request returns of its ``(A, M, H, 2)`` world draws, and their weights (A, K).

    The set generator's draws are continuous, so its representatives are chosen among them before they are
    encoded: only the K kept pay for the closed-loop search, and a returned trajectory is still ``decode``
    of its tokens. ``feasibility(histories, futures (B, H, 2))`` -> (B,) or None scores the draws for the
    "-feasible" selections. With M == K every draw is kept, with weight 1/K.
    """
    a, m = draws.shape[:2]
    if m == num_samples:
        return draws, np.full((a, m), 1.0 / m)
    feas = feasibility([h for h in histories for _ in range(m)], draws.reshape(a * m, *draws.shape[2:]))
    idx, weights = choose(draws, None if feas is None else feas.reshape(a, m), num_samples, selection)
    return draws[np.arange(a)[:, None], idx], weights


def set_generator_tokens(members: tuple[SetGenerator, ...], features, req: SceneRequest, num_tokens: int,
                         table: np.ndarray, geo: ChunkGeometry, inference: InferenceConfig,
                         feasibility) -> tuple[np.ndarray, np.ndarray]:
    """Tokens ``(A * num_samples, num_tokens)``, agent-major, and weights (A, num_samples) of one request the set
    generator answers: its ``drawn`` draws per agent from the request's seed (``DrawPlan``: each by one of the
    ``members``, mirrored where ``inference.set_mirror`` says), the kept ones (``kept_draws``) encoded.
    ``features`` maps a request to its agents' history features (A, obs, F) (the caller's own, so that a
    mirrored world is featurised as the request is); ``feasibility`` as ``kept_draws``.
    Our Forecaster and the set-generator checkpoints (``model.baselines``) both answer through this."""
    gen = req.generator()
    # A caller's own contexts cannot be mirrored: such a request is drawn in its own world only.
    mirror = inference.set_mirror and req.contexts is None
    plan = DrawPlan.draw(gen, len(req.histories), req.drawn, members[0].cfg.noise_dim, inference.set_noise_scale,
                         len(members), mirror)
    draws = draw_world_plan(members, lambda hists: features(dataclasses.replace(req, histories=hists)), plan,
                            req.histories, num_tokens * geo.chunk_steps, geo.min_step)
    kept, weights = kept_draws(draws, req.histories, req.num_samples, feasibility,
                               selection_method(inference.selection))
    return encode_draws(kept, req.histories, num_tokens, table, geo, inference.set_beam), weights


@dataclass(frozen=True)
class EncodeItem:
    history: np.ndarray  # (T, 2)
    future: np.ndarray  # (k * chunk_steps, 2)
    context: np.ndarray | None = None
    neighbors: list[tuple[np.ndarray, np.ndarray]] | None = None


@dataclass(frozen=True)
class EncodeResult:
    tokens: np.ndarray  # (k,) int64
    reconstruction: np.ndarray  # (k * chunk_steps, 2)
    ade: float
    fde: float


def with_default_draw(req: SceneRequest, default_draw: int) -> SceneRequest:
    """The request with the bundle's ``default_draw`` when it names no draw of its own."""
    return req if req.draw or not default_draw else dataclasses.replace(req, draw=default_draw)


def check_request(req: SceneRequest, max_tokens: int, min_history: int, can_guide: bool) -> None:
    """ValueError for a request a forecaster cannot answer (ours and the baselines share this).

    can_guide: False for a model without reachable sets (or one that never guides): guidance_scale must be 0.
    """
    if not 1 <= req.num_tokens <= max_tokens:
        raise ValueError(f"num_tokens must be in [1, {max_tokens}]")
    if req.num_samples < 1 or req.guidance_scale < 0 or not req.histories:
        raise ValueError("num_samples must be >= 1, guidance_scale >= 0, and there must be agents")
    if req.guidance_scale > 0 and not can_guide:
        raise ValueError(f"guidance_scale must be 0 for this model, which cannot guide (it has no reachable sets, "
                         f"or its sampler has no guidance); got {req.guidance_scale}")
    if req.draw and req.draw < req.num_samples:
        raise ValueError(f"draw must be 0 or >= num_samples={req.num_samples}, got {req.draw}")
    for h in req.histories:
        if h.ndim != 2 or h.shape[1] != 2 or len(h) < min_history or not np.isfinite(h).all():
            raise ValueError(f"each history must be (T >= {min_history}, 2) finite points")


class CodecCalls:
    """``decode`` and ``encode`` over a codec's decoded code table: what /v1/decode and /v1/encode call.

    Every forecaster that answers in the codec's tokens (ours, the set generator) has them; it holds
    ``codec``, ``table`` ((codebook_size, chunk_steps, 2) decoded chunks), ``geo`` and ``inference``.
    """

    codec: HAQCodec
    table: np.ndarray
    geo: ChunkGeometry
    inference: InferenceConfig

    @property
    def encode_beam(self) -> int:
        """The beam of /v1/encode's closed-loop search (the inference config's)."""
        return self.inference.encode_beam

    def decode(self, histories: list[np.ndarray], tokens: list[np.ndarray]) -> list[np.ndarray]:
        """World-frame futures (k_i * chunk_steps, 2) of token sequences (k_i,) after each history."""
        out = []
        for h, t in zip(histories, tokens):
            t = np.asarray(t, dtype=np.int64)
            if t.ndim != 1 or (t.size and (t.min() < 0 or t.max() >= self.codec.cfg.codebook_size)):
                raise ValueError(f"tokens must be integers in [0, {self.codec.cfg.codebook_size})")
            out.append(decode_from(start_frames([h], self.geo), t[None], self.table, self.geo)[0])
        return out

    def encode(self, items: list[EncodeItem]) -> list[EncodeResult]:
        """Tokens of true futures (closed-loop search encoding), their reconstruction and its error."""
        out = []
        c = self.geo.chunk_steps
        for it in items:
            if len(it.future) % c:
                raise ValueError(f"future length must be a multiple of chunk_steps={c}")
            tok = encode_search(it.history[None], it.future[None], self.table, self.geo, beam=self.encode_beam)[0]
            rec = self.decode([it.history], [tok])[0]
            dist = np.linalg.norm(rec - it.future, axis=-1)
            out.append(EncodeResult(tok, rec, float(dist.mean()) if dist.size else 0.0,
                                    float(dist[-1]) if dist.size else 0.0))
        return out


class Forecaster(CodecCalls):
    def __init__(self, loaded, reach=None):
        self.model = loaded
        self.data_cfg = loaded.data_cfg
        self.codec = loaded.codec
        self.policy = loaded.policy
        if self.policy is None:
            raise ValueError(f"checkpoint {loaded.path} holds no policy (codec-only bundles cannot forecast)")
        ccfg = self.codec.cfg
        self.geo = ChunkGeometry(ccfg.chunk_steps, ccfg.scale_floor, self.data_cfg.stationary_speed * self.data_cfg.dt)
        self.table = self.codec.code_table().double().numpy()
        # The same table as a torch tensor for guidance; made here, outside inference mode, so autograd may use it.
        self.table_tensor = torch.as_tensor(self.table, dtype=torch.float32)
        self.reach = reach
        self.inference = loaded.inference  # what this bundle does at serving time (model.config.InferenceConfig)
        self.checkpoint_sha256 = loaded.identity  # the bundle's identity: its manifest and every file
        # The network sampling runs on; None: the one the inference config names (network()). Benchmarks set
        # it to compare networks, e.g. the policy's own nn.Modules.
        self.net: InferencePolicy | None = None
        self._networks: dict[tuple[str, bool], InferencePolicy] = {}
        self._fallen_back: set[str] = set()  # precisions this CPU cannot run, already logged
        # Guidance's gradient by hand (the table decoding, model.reach.runtime); benchmarks set False for autograd's.
        self.closed_form_guidance = True
        # Its BRS lookup through torch.compile (the inference config's compile_guidance); benchmarks flip it.
        self.compile_guidance = self.inference.compile_guidance
        self.network()  # cast (and compile) at load, not on the first request
        if self.compile_guidance and self.reach is not None and self.inference.soft_decode == "table":
            self.reach.compiled_gradient()  # only the table decoding's by-hand gradient uses it

    @property
    def ddim_steps(self) -> int | None:
        """The sampler: None for DDPM over all K steps (the paper), else DDIM with this many steps."""
        return self.inference.ddim_steps

    @ddim_steps.setter
    def ddim_steps(self, steps: int | None) -> None:
        # Benchmarks switch samplers on a loaded model; the config checks the value.
        self.inference = dataclasses.replace(self.inference, sampler="ddim" if steps else "ddpm", steps=steps or 0)

    @property
    def context_source(self) -> str:
        return self.inference.context_source

    @property
    def precision(self) -> str:
        """The arithmetic the network runs at here: the inference config's ``precision``, or ``fp32`` for
        ``bf16`` on a CPU without bf16 matrix kernels (``runnable_precision``)."""
        return runnable_precision(self.inference.precision)

    def network(self) -> InferencePolicy:
        """The sampling network at ``precision`` and the inference config's ``compile``, built once per pair.

        Weights are cast once (bf16: AMX matmuls); compilation happens here, for every shape a request can
        need, so a forecast never compiles.
        """
        key = (self.precision, self.inference.compile)
        if key[0] != self.inference.precision and self.inference.precision not in self._fallen_back:
            self._fallen_back.add(self.inference.precision)  # said once per forecaster
            logger.warning("this CPU has no bf16 matrix kernels (oneDNN: no AVX-512 bf16 or AMX): the bundle's "
                           "precision %s runs as %s, the network it was checked against; bf16 would be several "
                           "times slower here", self.inference.precision, key[0])
        if key not in self._networks:
            net = InferencePolicy(self.policy, *key)
            net.warm_up(self.policy.cfg.max_tokens)
            self._networks[key] = net
        return self._networks[key]

    @classmethod
    def load(cls, path: str | Path | None = None) -> Forecaster:
        """Load a checkpoint bundle (default: the shipped one); raises CheckpointError when it is bad."""
        loaded = load_model(DEFAULT_CHECKPOINT if path is None else path)
        reach = None
        if loaded.reach_tensors is not None:
            from model.reach.runtime import ReachRuntime  # only bundles with reachable sets need it

            reach = ReachRuntime.from_tensors(loaded.reach_cfg, loaded.reach_tensors, loaded.data_cfg,
                                              loaded.codec.cfg.chunk_steps)
        return cls(loaded, reach)

    @property
    def info(self) -> ModelInfo:
        pc = self.policy.cfg
        return bundle_info(self.model.manifest, self.data_cfg, self.inference, kind="reachcast",
                           checkpoint_sha256=self.checkpoint_sha256, chunk_steps=self.geo.chunk_steps,
                           max_tokens=pc.max_tokens, reach=self.reach, codebook_size=self.codec.cfg.codebook_size,
                           denoiser=pc.denoiser, diffusion_steps=pc.diffusion_steps, precision=self.precision,
                           engines=("policy", "set") if self.model.set_generators else ("policy",),
                           guidable_engines=("policy",))

    # -- forecasting ------------------------------------------------------------------------------
    def _features(self, req: SceneRequest) -> torch.Tensor:
        """Policy features (A, obs_steps, F) of a request's agents."""
        feats = scene_features(req.histories, req.contexts, self.context_source, self.data_cfg, self.geo.min_step)
        return torch.as_tensor(feats, dtype=torch.float32)

    @torch.inference_mode()
    def forecast(self, requests: list[SceneRequest]) -> list[SceneForecast]:
        """Forecast several scenes at once; requests with the same num_tokens share one network batch.

        With ``inference.generator`` "set", the set generator draws the samples of unguided requests
        (guidance_scale 0, the default then); a request that asks for guidance gets the guided policy.
        """
        requests = [with_default_draw(r, self.inference.default_draw) for r in requests]
        results: list[SceneForecast | None] = [None] * len(requests)
        groups: dict[tuple[int, bool], list[int]] = {}
        for i, req in enumerate(requests):
            self._check(req)
            groups.setdefault((req.num_tokens, self._drawn_by_set(req)), []).append(i)
        for (tau, by_set), idx in groups.items():
            group = [requests[i] for i in idx]
            answers = self._set_forecast_group(group, tau) if by_set else self._forecast_group(group, tau)
            for i, res in zip(idx, answers):
                results[i] = res
        return results  # type: ignore[return-value]

    @property
    def set_generator(self) -> SetGenerator | None:
        """The (first) set generator that draws unguided requests' samples, or None when the policy draws them all."""
        return self.set_generators[0] if self.set_generators else None

    @property
    def set_generators(self) -> tuple[SetGenerator, ...]:
        """The set generators (members) that draw unguided requests' samples; () when the policy draws them all."""
        return self.model.set_generators

    def _drawn_by_set(self, req: SceneRequest) -> bool:
        return self.info.resolve_engine(req.engine, req.guidance_scale) == "set"

    def _check(self, req: SceneRequest) -> None:
        check_request(req, self.policy.cfg.max_tokens, self.data_cfg.min_history, self.reach is not None)
        self.info.resolve_engine(req.engine, req.guidance_scale)

    def _forecast_group(self, reqs: list[SceneRequest], tau: int) -> list[SceneForecast]:
        pc = self.policy.cfg
        hists, feats, noises, scales, counts = [], [], [], [], []
        for req in reqs:
            f = self._features(req)
            feats.append(f)
            rows = len(req.histories) * req.drawn
            gen = req.generator()
            noises.append(SampleNoise.draw(gen, rows, tau, pc.n_bits, pc.diffusion_steps,
                                           final=self.inference.final_tokens == "sample"))
            scales.append(torch.full((rows,), float(req.guidance_scale)))
            hists.extend(h for h in req.histories for _ in range(req.drawn))
            counts.append((len(req.histories), req.drawn))
        scale = torch.cat(scales)
        # One history encoding per agent, shared by its samples.
        per_agent = torch.cat([torch.full((a,), s) for a, s in counts])
        net = self.net or self.network()
        cond = net.encode_history(torch.cat(feats)).repeat_interleave(per_agent, 0)
        # Start frames and reachability rows once: guidance needs them, and so do decoding and feasibility.
        frame = start_frames(hists, self.geo)
        rows = self.reach.history_rows(hists) if self.reach is not None else None
        hook, guided = None, None
        if rows is not None and bool((scale > 0).any()):
            guided = torch.nonzero(scale > 0).flatten()
            g = guided.numpy()
            hook = self.reach.guidance_hook(self, rows.select(guided), tuple(f[g] for f in frame),
                                            self.closed_form_guidance)
        plan = GuidancePlan.of(self.inference)
        noise = SampleNoise.cat(noises).with_start_scale(self.inference.noise_scale)
        bits = reverse_sample(net, cond, noise, scale, hook, guided, self.ddim_steps, plan)
        return self._answer(reqs, counts, hists, frame, rows, bit2int(bits).numpy())

    def _set_forecast_group(self, reqs: list[SceneRequest], tau: int) -> list[SceneForecast]:
        """The forecasts of requests whose samples the set generator draws (each from its request's seed)."""
        hists, counts, tokens, weights = [], [], [], []
        for req in reqs:
            t, w = set_generator_tokens(self.set_generators, self._features, req, tau, self.table, self.geo,
                                        self.inference, self.feasibility)
            tokens.append(t)
            weights.append(w)
            hists.extend(h for h in req.histories for _ in range(req.num_samples))
            counts.append((len(req.histories), req.num_samples))
        rows = self.reach.history_rows(hists) if self.reach is not None else None
        return self._answer(reqs, counts, hists, start_frames(hists, self.geo), rows, np.concatenate(tokens), weights)

    def _answer(self, reqs: list[SceneRequest], counts: list[tuple[int, int]], hists: list[np.ndarray],
                frame: tuple[np.ndarray, np.ndarray, np.ndarray], rows, tokens: np.ndarray,
                weights: list[np.ndarray] | None = None) -> list[SceneForecast]:
        """Decode the sampled tokens (R, tau) of every request's rows, score their feasibility, split per request.

        weights: per request (A, num_samples) when its rows are representatives already chosen (``kept_draws``).
        """
        traj = decode_from(frame, tokens, self.table, self.geo)
        feas = self.reach.feasibility(rows, traj) if rows is not None else None
        out, start, selection = [], 0, selection_method(self.inference.selection)
        for i, (req, (agents, samples)) in enumerate(zip(reqs, counts)):
            n = agents * samples
            part = None if feas is None else feas[start:start + n]
            out.append(scene_forecast(traj[start:start + n], tokens[start:start + n], part, req, selection,
                                      None if weights is None else weights[i]))
            start += n
        return out

    def feasibility(self, histories: list[np.ndarray], futures: np.ndarray) -> np.ndarray | None:
        """Hard reachability feasibility (B,) of futures (B, H, 2); None when the bundle has no reachable sets."""
        return None if self.reach is None else self.reach.feasibility(histories, futures)
