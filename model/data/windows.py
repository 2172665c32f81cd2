"""Training and evaluation windows: ``obs_steps`` observed points, then up to ``future_steps`` future ones.

Stride is one step, and the pedestrian is present in every step of a window. A window's future
may be shorter than ``future_steps`` (down to ``min_future_steps``); the rest is NaN and
``future_len`` says how much is real. With ``min_future_steps == future_steps`` every window is full.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.config import DataConfig
from model.data.context import sector_context, tracks_context
from model.data.reader import Recording
from model.frames import headings


@dataclass(frozen=True)
class Windows:
    history: np.ndarray  # (N, obs_steps, 2) world frame
    future: np.ndarray  # (N, future_steps, 2) world frame, NaN after future_len
    future_len: np.ndarray  # (N,) int
    context: np.ndarray  # (N, obs_steps + future_steps, C), zero after the real steps

    def __len__(self) -> int:
        return int(self.history.shape[0])

    def select(self, idx: np.ndarray) -> Windows:
        return Windows(self.history[idx], self.future[idx], self.future_len[idx], self.context[idx])


def concat_windows(parts: list[Windows], cfg: DataConfig) -> Windows:
    """Concatenate windows; an empty list gives zero windows of the right shapes."""
    parts = [p for p in parts if len(p)]
    if not parts:
        f, c = cfg.future_steps, cfg.context_dim
        return Windows(np.zeros((0, cfg.obs_steps, 2)), np.zeros((0, f, 2)), np.zeros(0, np.int64),
                       np.zeros((0, cfg.obs_steps + f, c)))
    return Windows(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                     ("history", "future", "future_len", "context")))


def _dense_positions(rec: Recording) -> np.ndarray:
    """All tracks on the recording's step grid: (n_steps, n_tracks, 2), NaN where absent."""
    n_steps = max(t.start_step + len(t.positions) for t in rec.tracks)
    dense = np.full((n_steps, len(rec.tracks), 2), np.nan)
    for j, track in enumerate(rec.tracks):
        dense[track.start_step:track.start_step + len(track.positions), j] = track.positions
    return dense


def track_context(rec: Recording, cfg: DataConfig) -> list[np.ndarray]:
    """Social context (T_j, C) of every track of a recording, from the others at the same steps."""
    dense = _dense_positions(rec)
    min_step = cfg.stationary_speed * cfg.dt
    out = []
    for j, track in enumerate(rec.tracks):
        steps = slice(track.start_step, track.start_step + len(track.positions))
        others = np.delete(dense[steps], j, axis=1)
        heading = headings(track.positions, min_step)
        if cfg.context_kind == "tracks":
            before = (np.delete(dense[track.start_step - 1], j, axis=0) if track.start_step
                      else np.full((others.shape[1], 2), np.nan))
            out.append(tracks_context(track.positions, heading, others, before, cfg.context_neighbors,
                                      cfg.context_radius))
        else:
            out.append(sector_context(track.positions, heading, others, cfg.context_sectors, cfg.context_radius))
    return out


def recording_windows(rec: Recording, cfg: DataConfig, with_context: bool = True) -> Windows:
    """Every window of one recording."""
    obs, fut, min_fut = cfg.obs_steps, cfg.future_steps, cfg.min_future_steps
    contexts = track_context(rec, cfg) if with_context else None
    hist, futs, lens, ctxs = [], [], [], []
    for j, track in enumerate(rec.tracks):
        n = len(track.positions)
        for start in range(0, n - obs - min_fut + 1):
            flen = min(fut, n - start - obs)
            f = np.full((fut, 2), np.nan)
            f[:flen] = track.positions[start + obs:start + obs + flen]
            c = np.zeros((obs + fut, cfg.context_dim))
            if contexts is not None:
                c[:obs + flen] = contexts[j][start:start + obs + flen]
            hist.append(track.positions[start:start + obs])
            futs.append(f)
            lens.append(flen)
            ctxs.append(c)
    if not hist:
        return concat_windows([], cfg)
    return Windows(np.asarray(hist), np.asarray(futs), np.asarray(lens, np.int64), np.asarray(ctxs))


def make_windows(recordings: list[Recording], cfg: DataConfig, with_context: bool = True) -> Windows:
    """Windows of several recordings, concatenated in order."""
    return concat_windows([recording_windows(r, cfg, with_context) for r in recordings], cfg)
