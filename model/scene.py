"""Scene helpers for callers that send several agents at once: social context from one another.

The agents of one request are one scene and their histories end at the same instant, so history
step ``-1`` of every agent is the same moment; a shorter history simply starts later.
"""

from __future__ import annotations

import numpy as np

from model.codec.chunking import indices_by_length
from model.config import DataConfig
from model.data.context import backward_velocity, sector_nearness, track_slots
from model.diffusion.history import feature_dim, history_features
from model.frames import headings


def aligned_others(histories: list[np.ndarray], i: int) -> np.ndarray:
    """Positions of the other agents at agent i's history steps: (T_i, M, 2), NaN where unknown."""
    t_i = len(histories[i])
    others = [h for j, h in enumerate(histories) if j != i]
    out = np.full((t_i, len(others), 2), np.nan)
    for m, h in enumerate(others):
        n = min(len(h), t_i)
        out[t_i - n:, m] = h[len(h) - n:]
    return out


def _aligned_scene(histories: list[np.ndarray], min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(A, T, 2)`` and headings ``(A, T)`` of a scene's agents aligned at their last step.

    T is the longest history; a shorter one is NaN (position) and 0 (heading) before its first point.
    """
    t = max(len(h) for h in histories)
    pos = np.full((len(histories), t, 2), np.nan)
    head = np.zeros((len(histories), t))
    for idx in indices_by_length(histories):  # histories of one length: their headings in one call
        n = len(histories[idx[0]])
        block = np.stack([histories[i] for i in idx])
        pos[idx, t - n:] = block
        head[idx, t - n:] = headings(block, min_step)
    return pos, head


def _per_agent(aligned: np.ndarray, histories: list[np.ndarray]) -> list[np.ndarray]:
    """Each agent's own steps ``(T_i, ...)`` of an array ``(A, T, ...)`` aligned as ``_aligned_scene``'s."""
    t = aligned.shape[1]
    return [aligned[i, t - len(h):] for i, h in enumerate(histories)]


def neighbor_context(histories: list[np.ndarray], n_sectors: int, radius: float, min_step: float) -> list[np.ndarray]:
    """Social context (T_i, n_sectors) of every agent, from the other agents of the same scene.

    The same as ``sector_context(h_i, headings(h_i), aligned_others(histories, i))`` for each agent, computed
    for all pairs at once: agent by agent, a crowded scene would cost one pass per agent.
    """
    a = len(histories)
    if a == 1 or n_sectors == 0:
        return [np.zeros((len(h), n_sectors)) for h in histories]
    pos, head = _aligned_scene(histories, min_step)
    rel = pos[None, :, :, :] - pos[:, None, :, :]  # (agent i, other j, T, 2)
    sector, near = sector_nearness(rel, head[:, None, :], n_sectors, radius)  # (i, j, T)
    near[np.arange(a), np.arange(a)] = 0.0  # never oneself (a zero offset already is not counted)
    onehot = sector[..., None] == np.arange(n_sectors)  # (i, j, T, S)
    out = np.where(onehot, near[..., None], 0.0).max(axis=1)  # (i, T, S)
    return _per_agent(out, histories)


def neighbor_tracks(histories: list[np.ndarray], k: int, radius: float, min_step: float) -> list[np.ndarray]:
    """"tracks" context (T_i, k * TRACK_FEATURES) of every agent, from the other agents of the same scene.

    The same as ``tracks_context`` of each agent against ``aligned_others``, for all pairs at once.
    """
    pos, head = _aligned_scene(histories, min_step)
    vel = backward_velocity(pos)
    rel = (pos[None, :] - pos[:, None]).transpose(0, 2, 1, 3)  # (agent i, T, other j, 2)
    rel_vel = (vel[None, :] - np.nan_to_num(vel)[:, None]).transpose(0, 2, 1, 3)
    out = track_slots(rel, rel_vel, head, k, radius)  # oneself sits at a zero offset: never in a slot
    return _per_agent(out, histories)


def scene_context(histories: list[np.ndarray], dc: DataConfig, min_step: float) -> list[np.ndarray]:
    """Social context (T_i, dc.context_dim) of every agent of one scene, of the kind ``dc`` names."""
    if dc.context_kind == "tracks":
        return neighbor_tracks(histories, dc.context_neighbors, dc.context_radius, min_step)
    return neighbor_context(histories, dc.context_sectors, dc.context_radius, min_step)


def scene_features(histories: list[np.ndarray], contexts: list[np.ndarray] | None, context_source: str,
                   dc: DataConfig, min_step: float) -> np.ndarray:
    """Policy features ``(A, obs_steps, feature_dim(context_dim))`` of the agents of one scene.

    contexts: per agent (T_i, context_dim), or None; given contexts win (evaluation passes the recording's
    own). Without them the context comes from the other agents when ``context_source`` is "neighbors", and is
    zero otherwise ("none", or "caller" without arrays). Histories of one length are featurised together.
    """
    if contexts is None and context_source == "neighbors":
        contexts = scene_context(histories, dc, min_step)
    out = np.empty((len(histories), dc.obs_steps, feature_dim(dc.context_dim)))
    for idx in indices_by_length(histories):
        ctx = None if contexts is None else np.stack([contexts[i] for i in idx])
        out[idx] = history_features(np.stack([histories[i] for i in idx]), ctx, dc.obs_steps, dc.context_dim,
                                    min_step)
    return out
