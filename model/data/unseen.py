"""The unseen sets of the cross-dataset check, as requests: which windows, in which requests, by which rule.

Three sets (``SETS``) of real recordings from places and sensors that ETH/UCY lacks (data/unseen/SOURCE.md),
never trained on. Each becomes a list of ``AgentGroup``: the agents of one request, with full windows of
``obs + future`` points at the model's dt (positions linearly interpolated, ``model.data.formats``).

- ``arxiepiskopi1`` (TrajNet ``frame id x y``, frame step 10) and ``citr`` (``<recording>/p*.csv`` at 29.97 fps, one
  pedestrian a file, one clock a recording): an instant is a window start, at any frame of the recording that has
  a row, with every pedestrian whose track covers the whole window from there. The instants are ordered (recording,
  start), shuffled with numpy seed 0 and taken until ``max_agents`` agents are reached.
- ``vru`` (``<behaviour>/<track>.csv`` with a timestamp column, one person a file, no shared clock): one window per
  track long enough, centred in it, each sent alone; labelled with its behaviour (the folder).

A set's folder is looked up in the given unseen folder first, then in the repository's data/unseen (which ships
arxiepiskopi1 only); ``find_set`` says why a set is missing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.data.formats import EPS, TimedRecording, TimedTrack, interpolate, read_timed
from model.data.layout import REPO_DATA

SETS = ("arxiepiskopi1", "citr", "vru")
REPO_UNSEEN = REPO_DATA / "unseen"
DEFAULT_UNSEEN_DIR = REPO_DATA.parent.parent / "shared" / "data" / "unseen"  # beside a source checkout
CITR_FPS = 29.97
ARXIEPISKOPI_FRAME_STEP = 10.0
MAX_AGENTS = 300
SHUFFLE_SEED = 0


@dataclass(frozen=True)
class AgentGroup:
    """The agents of one request: full windows, at dt."""

    history: np.ndarray  # (A, obs, 2) metres, world frame
    future: np.ndarray  # (A, future, 2)
    labels: tuple[str, ...]  # (A,) behaviour (VRU), "" where the set has none


def find_set(name: str, unseen_dir: str | Path) -> tuple[Path | None, str]:
    """The set's folder (or None) and, when None, why: the places looked in."""
    if name not in SETS:
        raise ValueError(f"unknown unseen set {name!r}; expected one of {SETS}")
    places = [Path(unseen_dir) / name, REPO_UNSEEN / name]
    for place in places:
        if place.is_dir() and any(place.iterdir()):
            return place, ""
    return None, f"{name}: no folder {' or '.join(str(p) for p in dict.fromkeys(places))}"


def load_set(name: str, folder: str | Path, obs: int, future: int, dt: float = 0.4,
             max_agents: int = MAX_AGENTS) -> list[AgentGroup]:
    """The requests of one set by its sampling rule (module docstring); FileNotFoundError for an empty folder."""
    folder = Path(folder)
    if name == "vru":
        return vru_groups(folder, obs, future, dt)
    if name == "arxiepiskopi1":
        files = sorted(folder.glob("*.txt"))
        recordings = [read_timed(f, "trajnet", dt=dt, frame_step=ARXIEPISKOPI_FRAME_STEP) for f in files]
    elif name == "citr":
        folders = sorted({p.parent for p in folder.glob("*/*/p*.csv")})
        recordings = [read_timed(sorted(d.glob("p*.csv")), "csv", dt=dt, fps=CITR_FPS,
                                 name=f"{d.parent.name}/{d.name}") for d in folders]
    else:
        raise ValueError(f"unknown unseen set {name!r}; expected one of {SETS}")
    if not recordings:
        raise FileNotFoundError(f"{folder}: no recordings of {name}")
    groups = [g for rec in recordings for g in any_start_groups(rec, obs, future)]
    return take_until(groups, max_agents, SHUFFLE_SEED)


def any_start_groups(rec: TimedRecording, obs: int, future: int) -> list[AgentGroup]:
    """One group per start time (any time a row of the recording has), with every track covering its window."""
    n = obs + future
    starts = np.unique(np.concatenate([t.steps for t in rec.tracks]))
    members: dict[int, list[np.ndarray]] = {}
    for track in rec.tracks:
        ok = np.nonzero((starts >= track.steps[0] - EPS) & (starts + n - 1 <= track.steps[-1] + EPS))[0]
        if ok.size:
            windows = interpolate(track, (starts[ok, None] + np.arange(n)).ravel()).reshape(ok.size, n, 2)
            for s, window in zip(ok, windows):
                members.setdefault(int(s), []).append(window)
    return [_group(np.stack(members[s]), obs) for s in sorted(members)]


def vru_groups(folder: Path, obs: int, future: int, dt: float = 0.4) -> list[AgentGroup]:
    """One centred window per track long enough, alone in its request, labelled with the track's behaviour."""
    files = sorted(folder.glob("*/*.csv"))
    if not files:
        raise FileNotFoundError(f"{folder}: no <behaviour>/<track>.csv files of vru")
    groups = []
    for path in files:
        track = max(read_timed(path, "timestamp", dt=dt).tracks, key=lambda t: t.steps[-1] - t.steps[0])
        window = centred_window(track, obs + future)
        if window is not None:
            groups.append(_group(window[None], obs, (path.parent.name,)))
    return groups


def centred_window(track: TimedTrack, n: int) -> np.ndarray | None:
    """The (n, 2) window at dt centred in the track's time span; None when the track is shorter."""
    spare = track.steps[-1] - track.steps[0] - (n - 1)
    if spare < -EPS:
        return None
    return interpolate(track, track.steps[0] + max(0.0, spare) / 2 + np.arange(n))


def take_until(groups: list[AgentGroup], max_agents: int, seed: int) -> list[AgentGroup]:
    """The groups in an order shuffled with numpy ``seed``, taken until ``max_agents`` agents are reached."""
    taken, agents = [], 0
    for i in np.random.default_rng(seed).permutation(len(groups)):
        if agents >= max_agents:
            break
        taken.append(groups[i])
        agents += len(groups[i].history)
    return taken


def _group(windows: np.ndarray, obs: int, labels: tuple[str, ...] | None = None) -> AgentGroup:
    return AgentGroup(windows[:, :obs], windows[:, obs:], labels or ("",) * len(windows))


def last_speeds(history: np.ndarray, dt: float) -> np.ndarray:
    """(A,) speed of the last observed step, m/s, from history (A, obs, 2)."""
    return np.linalg.norm(history[:, -1] - history[:, -2], axis=-1) / dt


SPEED_BINS = (0.3, 0.7, 1.1)  # m/s edges of the last observed speed's bins


def speed_bin_names() -> list[str]:
    edges = ["0", *(f"{e:g}" for e in SPEED_BINS)]
    return [f"{a}-{b} m/s" for a, b in zip(edges, edges[1:])] + [f">={SPEED_BINS[-1]:g} m/s"]


def speed_bins(speeds: np.ndarray) -> np.ndarray:
    """(A,) index of each speed's bin: below 0.3, 0.3-0.7, 0.7-1.1, 1.1 m/s and above."""
    return np.digitize(speeds, SPEED_BINS)

