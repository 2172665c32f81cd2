"""Training augmentation: whole recordings rotated about the origin by a random angle and mirrored, or jittered.

A scene is transformed as one rigid body (every track by the same rotation, and the same reflection),
so the geometry between pedestrians is kept: distances at every step are unchanged, and a reflection
turns left into right for everybody at once. The policy's features are in the agent frame, so a
rotation changes only agents that never moved (their frame is the world x axis) and the social
context sectors they see; a reflection gives genuinely new (mirrored) scenes. ``jitter_recordings`` adds a
tracker's noise to every point (the policy's history noise, ``TrainConfig.history_noise_m``).
"""

from __future__ import annotations

import numpy as np

from model.data.reader import Recording, Track
from model.frames import rotation


def transform_recording(rec: Recording, angle: float, reflect: bool) -> Recording:
    """The recording rotated by ``angle`` (rad) about the origin, after mirroring y -> -y if ``reflect``."""
    flip = np.diag([1.0, -1.0 if reflect else 1.0])
    m = rotation(np.asarray(angle)) @ flip  # (2, 2): mirror first, then rotate
    tracks = tuple(Track(t.ped_id, t.start_step, t.positions @ m.T) for t in rec.tracks)
    tag = f"{rec.name}@rot{np.degrees(angle):.0f}{'+mirror' if reflect else ''}"
    return Recording(tag, tracks, rec.frame_step)


def augment_recordings(recordings: list[Recording], copies: int, reflect_share: float,
                       rng: np.random.Generator) -> list[Recording]:
    """The recordings and ``copies`` transformed copies of each: uniform angle, mirrored with p=reflect_share."""
    out = list(recordings)
    for _ in range(copies):
        for rec in recordings:
            out.append(transform_recording(rec, float(rng.uniform(0, 2 * np.pi)), bool(rng.random() < reflect_share)))
    return out


def jitter_recordings(recordings: list[Recording], sigma: float, rng: np.random.Generator) -> list[Recording]:
    """The recordings with i.i.d. N(0, sigma^2) noise (metres) on both coordinates of every point of every track."""
    def jitter(t: Track) -> Track:
        return Track(t.ped_id, t.start_step, t.positions + rng.normal(0.0, sigma, t.positions.shape))

    return [Recording(rec.name, tuple(jitter(t) for t in rec.tracks), rec.frame_step) for rec in recordings]
