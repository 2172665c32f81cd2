"""Test instants as a tracker would send them: one request per instant of a recording.

At step ``t`` a tracker sees every pedestrian present at ``t``, each with its track so far; it sends
them all in one request, the short tracks too (down to ``min_history`` points; a track still shorter
cannot be sent), and the service computes the social context from those agents alone. Here the
history of an agent is its last ``obs_steps`` points at most (the service uses no more), and the agents
whose track holds ``obs_steps`` points up to ``t`` and ``future_steps`` points after it are scored:
exactly the full windows of ``model.data.windows``, each scored once, at its own instant.

``request_windows`` turns the instants of training recordings into policy windows whose history context
is the one the service computes (the recording's own sees tracks a caller never sends).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.config import DataConfig
from model.data.reader import Recording
from model.data.windows import Windows, concat_windows
from model.scene import scene_context


@dataclass(frozen=True)
class Instant:
    recording: int  # index of the recording in the list given to ``instants``
    step: int  # the last observed step, on the recording's step grid
    histories: list[np.ndarray]  # per visible agent (T_i, 2), min_history <= T_i <= obs_steps, ending at step
    scored: np.ndarray  # (S,) indices into ``histories`` of the agents with a full window
    futures: np.ndarray  # (S, future_steps, 2) their true futures, NaN after future_len
    future_len: np.ndarray  # (S,) real future points (future_steps unless min_future was lower)

    def seed(self, base_seed: int) -> int:
        """This instant's request seed, derived from a base seed (independent streams per instant)."""
        state = np.random.SeedSequence([base_seed, self.recording, self.step]).generate_state(2, np.uint64)
        return int(state[0] % np.uint64(2 ** 63))


def recording_instants(rec: Recording, index: int, obs_steps: int, min_history: int, future_steps: int,
                       min_future: int | None = None) -> list[Instant]:
    """The instants of one recording that score at least one agent, in step order.

    An agent is scored with a full history and at least ``min_future`` (default: all ``future_steps``)
    future points.
    """
    min_future = future_steps if min_future is None else min_future
    starts = np.array([t.start_step for t in rec.tracks])
    ends = starts + np.array([len(t.positions) for t in rec.tracks])  # one past the last step
    out = []
    for step in range(int(starts.min()), int(ends.max())):
        visible = np.nonzero((starts <= step) & (step < ends))[0]
        histories, scored, futures, lens = [], [], [], []
        for j in visible:
            track = rec.tracks[j]
            last = step - track.start_step  # index of the current point in the track
            first = max(0, last - obs_steps + 1)
            if last - first + 1 < min_history:
                continue
            if last - first + 1 == obs_steps and last + min_future < len(track.positions):
                real = track.positions[last + 1:last + 1 + future_steps]
                scored.append(len(histories))
                futures.append(np.concatenate([real, np.full((future_steps - len(real), 2), np.nan)]))
                lens.append(len(real))
            histories.append(track.positions[first:last + 1])
        if scored:
            out.append(Instant(index, step, histories, np.asarray(scored), np.stack(futures), np.asarray(lens)))
    return out


def instants(recordings: list[Recording], obs_steps: int, min_history: int, future_steps: int,
             max_instants: int = 0, min_future: int | None = None) -> list[Instant]:
    """Every scoring instant of the recordings; ``max_instants`` > 0 keeps that many, evenly spaced."""
    out = [i for r, rec in enumerate(recordings)
           for i in recording_instants(rec, r, obs_steps, min_history, future_steps, min_future)]
    if max_instants and len(out) > max_instants:
        out = [out[k] for k in np.linspace(0, len(out) - 1, max_instants).round().astype(int)]
    return out


def request_windows(recordings: list[Recording], dc: DataConfig) -> Windows:
    """Training windows (futures of ``min_future_steps`` .. ``future_steps``) with the service's context.

    The history context of each window comes from the agents a tracker would send at its last observed
    step (``scene_context`` over that instant's histories); the future context is zero (the policy
    reads only the history's).
    """
    obs, fut = dc.obs_steps, dc.future_steps
    parts = []
    for inst in instants(recordings, obs, dc.min_history, fut, min_future=dc.min_future_steps):
        ctx = scene_context(inst.histories, dc, dc.stationary_speed * dc.dt)
        context = np.zeros((len(inst.scored), obs + fut, dc.context_dim))
        context[:, :obs] = np.stack([ctx[k] for k in inst.scored])
        parts.append(Windows(np.stack([inst.histories[k] for k in inst.scored]), inst.futures, inst.future_len,
                             context))
    return concat_windows(parts, dc)
