"""Best-of-K set generator: futures drawn in one network pass from noise, trained so that K draws cover the truth.

The token policy is trained for likelihood and only then sampled K times; the top leak-free methods instead
train the generator for the best of K from the start (MoFlow's IMLE student, LED's initialiser, the
"variety" loss of Social GAN). This is the plainest such model:

1. Representation. The future in the agent frame of its history (origin at the last point, x along its
   heading; ``model.frames.agent_frame``): the constant-velocity extrapolation of the last observed velocity
   plus a learned per-step displacement residual, summed over the steps, in units of the last step's length
   (as the codec normalises its chunks, so that slow and fast walkers share one spread).
2. Model. The policy's history encoder (``model.diffusion.history.HistoryEncoder``) and an MLP from the
   encoding and a noise vector z ~ N(0, I) to the residuals of ``max_steps`` steps. Each draw is one z, so
   draws are independent given the history, as the token policy's are.
3. Training. For each window, ``draws`` futures from fresh noise; the loss is the smallest over the draws
   of ADE + ``fde_weight`` * FDE, for each horizon of ``horizons`` the window reaches (one model serves
   8→12 and 8→24), averaged over windows and horizons. Only the nearest draw learns from a window, which is
   what spreads the draws over the futures a history allows.
4. Serving (``draw_world``; the "set" engine of ``model.engines.setgen``): the draws are put in
   the world frame and encoded into the codec's tokens by closed-loop search, and the forecast is the decoded
   tokens, so that every trajectory is ``decode`` of its tokens (API.md) and the reachable sets score it as
   they score the policy's. With ``draw`` M > K the representatives are chosen among the M continuous draws
   before encoding (``model.forecaster.kept_draws``), so only the K returned draws pay for the search.
5. Ensemble and mirror symmetry (``DrawPlan``, ``draw_world_plan``): a bundle may hold several generators
   trained alike from different seeds (members); each draw is made by one member drawn at random and, with
   ``inference.set_mirror``, with probability 1/2 in the mirrored world and mirrored back. Trained on a few
   recordings, one generator keeps a seed's quirks and a left/right bias; the mixture averages them out, and
   its draws are still independent given the history.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from model.codec.chunking import indices_by_length
from model.data.windows import Windows
from model.diffusion.history import HistoryEncoder
from model.frames import agent_frame, from_frame, to_frame

KIND = "set-generator"
RESIDUAL_SCALE = 0.1  # meters per step of one unit of the decoder's output: keeps its initial output small
STEP_RESIDUAL_SCALE = 0.25  # the same in step lengths (speed_scaled), about 0.1 m at a typical 0.4 m step
# Keys added to SetGeneratorConfig after set generators were written without them, read as what those did.
SET_GENERATOR_ADDED_KEYS = {"speed_scaled": False, "step_floor": 0.12}


@dataclass(frozen=True)
class SetGeneratorConfig:
    d_model: int = 128  # width of the history encoding
    hidden: int = 256  # width of the history encoder's and the decoder's hidden layers
    decoder_layers: int = 3  # hidden layers of the decoder MLP
    noise_dim: int = 16  # width of z, the noise of one draw
    draws: int = 20  # K of the training loss: draws per window, of which the nearest learns
    horizons: tuple[int, ...] = (12, 24)  # steps at which the best of K is scored (each window: those it reaches)
    fde_weight: float = 1.0  # weight of the final displacement next to the average one in a draw's score
    max_steps: int = 24  # longest future, in time steps, the model draws
    chunk_steps: int = 4  # steps per requested token (num_tokens * chunk_steps are drawn)
    obs_steps: int = 8  # history points seen
    context_dim: int = 8  # social context features per history step
    history_dropout: float = 0.5  # share of training windows whose history is truncated
    # Residuals in units of the walker's last step length (at least step_floor meters), as the codec normalises
    # its chunks: a slow walker's draws spread less than a fast one's. False: in meters.
    speed_scaled: bool = True
    step_floor: float = 0.12  # meters per step

    def __post_init__(self):
        problems = [f"{name} must be >= 1, got {getattr(self, name)}" for name in
                    ("d_model", "hidden", "decoder_layers", "noise_dim", "draws", "max_steps", "chunk_steps")
                    if getattr(self, name) < 1]
        if not self.step_floor > 0:
            problems.append(f"step_floor must be > 0, got {self.step_floor}")
        if not self.horizons or any(not 1 <= h <= self.max_steps for h in self.horizons):
            problems.append(f"horizons must be steps in [1, max_steps={self.max_steps}], got {self.horizons}")
        if problems:
            raise ValueError("SetGeneratorConfig: " + "; ".join(problems))


class SetGenerator(nn.Module):
    """Agent-frame futures ``(B, K, max_steps, 2)`` from history features and noise ``(B, K, noise_dim)``."""

    def __init__(self, cfg: SetGeneratorConfig):
        super().__init__()
        self.cfg = cfg
        self.history = HistoryEncoder(cfg.obs_steps, cfg.context_dim, cfg.hidden, cfg.d_model)
        layers, width = [], cfg.d_model + cfg.noise_dim
        for _ in range(cfg.decoder_layers):
            layers += [nn.Linear(width, cfg.hidden), nn.GELU()]
            width = cfg.hidden
        self.decoder = nn.Sequential(*layers, nn.Linear(width, cfg.max_steps * 2))

    def encode_history(self, feats: torch.Tensor) -> torch.Tensor:
        """History encoding ``(B, d_model)`` of features ``(B, obs_steps, feature_dim(context_dim))``."""
        return self.history(feats)

    def generate(self, feats: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Agent-frame futures ``(B, K, max_steps, 2)``: feats (B, obs, F), z (B, K, noise_dim)."""
        return self.futures(self.encode_history(feats), last_velocity(feats), z)

    def futures(self, cond: torch.Tensor, velocity: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Agent-frame futures ``(B, K, max_steps, 2)`` from history encodings cond (B, d_model), last observed
        velocities (B, 2) (``last_velocity``) and z (B, K, noise_dim)."""
        b, k = z.shape[:2]
        x = torch.cat([cond[:, None].expand(b, k, cond.shape[1]), z], -1)
        residual = self.decoder(x).reshape(b, k, self.cfg.max_steps, 2)
        # The last observed velocity carried forward: the draws start from constant velocity and the network
        # learns only how a walker departs from it.
        steps = torch.arange(1, self.cfg.max_steps + 1, dtype=velocity.dtype)
        constant = velocity[:, None, None, :] * steps[None, None, :, None]
        if not self.cfg.speed_scaled:
            return constant + RESIDUAL_SCALE * residual.cumsum(2)
        unit = velocity.norm(dim=-1).clamp(min=self.cfg.step_floor)[:, None, None, None]
        return constant + STEP_RESIDUAL_SCALE * unit * residual.cumsum(2)

    def loss(self, feats: torch.Tensor, future: torch.Tensor, mask: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """Best-of-K loss: feats (B, obs, F), future (B, max_steps, 2) agent frame, mask (B, max_steps) bool.

        The mean over windows and reached horizons of min over K draws of ADE + fde_weight * FDE (meters).
        """
        cfg = self.cfg
        z = torch.randn((feats.shape[0], cfg.draws, cfg.noise_dim), generator=generator)
        dist = (self.generate(feats, z) - future[:, None]).norm(dim=-1)  # (B, K, T)
        total, count = feats.new_zeros(()), feats.new_zeros(())
        for h in cfg.horizons:
            reached = mask[:, h - 1].to(feats.dtype)  # futures are real up to their length
            score = dist[..., :h].mean(-1) + cfg.fde_weight * dist[..., h - 1]
            total = total + (score.min(1).values * reached).sum()
            count = count + reached.sum()
        return total / count.clamp(min=1)


def future_local(windows: Windows, max_steps: int, min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Training targets: agent-frame futures ``(N, max_steps, 2)`` (0 where missing), their mask ``(N, max_steps)``."""
    origin, heading = agent_frame(windows.history, min_step)
    local = np.zeros((len(windows), max_steps, 2))
    steps = min(max_steps, windows.future.shape[1])  # validation windows hold 12 steps only
    local[:, :steps] = to_frame(windows.future[:, :steps], origin, heading)
    mask = np.arange(max_steps)[None] < np.minimum(windows.future_len, steps)[:, None]
    return np.where(mask[..., None], local, 0.0), mask


def last_velocity(feats: torch.Tensor) -> torch.Tensor:
    """The last observed velocities (B, 2), in the agent frame, of history features (B, obs, F) (columns 2:4)."""
    return feats[:, -1, 2:4]


def set_noise(gen: torch.Generator, agents: int, draws: int, noise_dim: int, scale: float) -> torch.Tensor:
    """The noise ``(agents, draws, noise_dim)`` of one request's draws, from its own generator, times ``scale``."""
    return torch.randn((agents, draws, noise_dim), generator=gen) * scale


def draw_world(model: SetGenerator, feats: torch.Tensor, z: torch.Tensor, histories: list[np.ndarray],
               steps: int, min_step: float) -> np.ndarray:
    """World-frame draws ``(A, K, steps, 2)``: K for each of A agents, feats (A, obs, F), z (A, K, noise_dim);
    histories (A of (T_i, 2)) give each agent's frame."""
    with torch.no_grad():
        local = model.generate(feats, z)[:, :, :steps].double().numpy()  # (A, K, steps, 2)
    origin, heading = agent_frames(histories, min_step)
    return from_frame(local, origin[:, None], heading[:, None])


def agent_frames(histories: list[np.ndarray], min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Each agent's frame (``model.frames.agent_frame``): origins (A, 2) and headings (A,) of histories
    (A of (T_i, 2)); histories of one length are turned together."""
    origin, heading = np.empty((len(histories), 2)), np.empty(len(histories))
    for idx in indices_by_length(histories):
        origin[idx], heading[idx] = agent_frame(np.stack([histories[i] for i in idx]), min_step)
    return origin, heading


MIRROR = np.array([1.0, -1.0])  # the mirror y -> -y; any axis would do, the agent frame removes rotations


@dataclass(frozen=True)
class DrawPlan:
    """How each of one request's draws is made: its noise, the member that makes it, and in which world."""

    z: torch.Tensor  # (A, K, noise_dim)
    member: np.ndarray  # (A, K) int: the ensemble member that makes the draw
    mirrored: np.ndarray  # (A, K) bool: made in the mirrored world and mirrored back

    @classmethod
    def draw(cls, gen: torch.Generator, agents: int, draws: int, noise_dim: int, scale: float, members: int,
             mirror: bool) -> DrawPlan:
        """Noise times ``scale``; each draw's member uniform over ``members``, and mirrored with probability 1/2
        when ``mirror``. Drawn in that order from ``gen``: one unmirrored member uses the stream as before."""
        z = set_noise(gen, agents, draws, noise_dim, scale)
        mirrored = (torch.rand((agents, draws), generator=gen) < 0.5).numpy() if mirror else \
            np.zeros((agents, draws), bool)
        member = torch.randint(members, (agents, draws), generator=gen).numpy() if members > 1 else \
            np.zeros((agents, draws), np.int64)
        return cls(z, member, mirrored)


def draw_world_plan(members: tuple[SetGenerator, ...], features, plan: DrawPlan, histories: list[np.ndarray],
                    steps: int, min_step: float) -> np.ndarray:
    """World-frame draws ``(A, K, steps, 2)`` made as ``plan`` says.

    ``features`` maps histories (A of (T_i, 2)) to their features (A, obs, F); the mirrored world is the
    histories times MIRROR, featurised the same way, and its draws are mirrored back. Each draw is one
    member's, in one world, from its own z: the draws stay independent given the history, and with several
    members or the mirror they come from the mixture (the ensemble, or the generator made mirror-symmetric).
    Each member decodes only the draws it makes, so the mixture costs about one generator's pass.
    """
    if len(members) == 1 and not plan.mirrored.any():
        return draw_world(members[0], features(histories), plan.z, histories, steps, min_step)
    worlds = [histories] + ([[h * MIRROR for h in histories]] if plan.mirrored.any() else [])
    feats = torch.cat([features(w) for w in worlds])  # (A * worlds, obs, F): agent a's mirror is row A + a
    frames = [agent_frames(w, min_step) for w in worlds]
    origin, heading = np.concatenate([f[0] for f in frames]), np.concatenate([f[1] for f in frames])
    out = np.empty((*plan.z.shape[:2], steps, 2))
    for j, model in enumerate(members):
        agent, draw = np.nonzero(plan.member == j)
        if not len(agent):
            continue
        row = agent + len(histories) * plan.mirrored[agent, draw]  # the draw's agent in its world
        rows = torch.as_tensor(row)
        with torch.no_grad():  # one history encoding per agent and world, gathered per draw
            cond = model.encode_history(feats)[rows]
            z = plan.z[torch.as_tensor(agent), torch.as_tensor(draw)][:, None]  # (n, 1, noise_dim)
            local = model.futures(cond, last_velocity(feats[rows]), z)[:, 0, :steps].double().numpy()
        world = from_frame(local[:, None], origin[row, None], heading[row, None])[:, 0]
        flip = plan.mirrored[agent, draw][:, None, None]
        out[agent, draw] = np.where(flip, world * MIRROR, world)
    return out
