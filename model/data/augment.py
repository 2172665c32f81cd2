"""Training augmentation: whole recordings rotated about the origin, mirrored and rescaled, or jittered.

A scene is transformed as one rigid body (every track by the same rotation, and the same reflection),
so the geometry between pedestrians is kept: distances at every step are unchanged, and a reflection
turns left into right for everybody at once. The policy's features are in the agent frame, so a
rotation changes only agents that never moved (their frame is the world x axis) and the social
context sectors they see; a reflection gives genuinely new (mirrored) scenes. A scale factor s multiplies
every position, so every speed (the sampling rate is fixed) and every distance: the same scene walked s times
faster. It is there for held-out scenes whose walkers are faster or slower than the training scenes' (ETH's
median speed is about twice that of the other four). ``jitter_recordings`` adds a
tracker's noise to every point (the policy's history noise, ``TrainConfig.history_noise_m``).
"""

from __future__ import annotations

import numpy as np

from model.data.reader import Recording, Track
from model.frames import rotation


def transform_recording(rec: Recording, angle: float, reflect: bool, scale: float = 1.0) -> Recording:
    """The recording mirrored y -> -y if ``reflect``, rotated by ``angle`` (rad) about the origin, then every
    position multiplied by ``scale`` (> 0)."""
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    flip = np.diag([1.0, -1.0 if reflect else 1.0])
    m = scale * rotation(np.asarray(angle)) @ flip  # (2, 2): mirror first, then rotate, then scale
    tracks = tuple(Track(t.ped_id, t.start_step, t.positions @ m.T) for t in rec.tracks)
    tag = f"{rec.name}@rot{np.degrees(angle):.0f}{'+mirror' if reflect else ''}"
    if scale != 1.0:
        tag += f"x{scale:.2f}"
    return Recording(tag, tracks, rec.frame_step)


def augment_recordings(recordings: list[Recording], copies: int, reflect_share: float,
                       rng: np.random.Generator, max_scale: float = 1.0) -> list[Recording]:
    """The recordings and ``copies`` transformed copies of each: uniform angle, mirrored with p=reflect_share,
    and scaled by a factor log-uniform in [1/max_scale, max_scale] (``max_scale`` >= 1; 1: unscaled, and the
    random stream is then the one of the rotation-only copies, so older recipes rebuild the same data)."""
    if not max_scale >= 1.0:
        raise ValueError(f"augment_scale must be >= 1 (1: off), got {max_scale}")
    out = list(recordings)
    for _ in range(copies):
        for rec in recordings:
            angle, reflect = float(rng.uniform(0, 2 * np.pi)), bool(rng.random() < reflect_share)
            scale = float(np.exp(rng.uniform(-1.0, 1.0) * np.log(max_scale))) if max_scale > 1.0 else 1.0
            out.append(transform_recording(rec, angle, reflect, scale))
    return out


def jitter_recordings(recordings: list[Recording], sigma: float, rng: np.random.Generator,
                      per_track: bool = False) -> list[Recording]:
    """The recordings with i.i.d. N(0, s^2) noise (metres) on both coordinates of every point of every track:
    s = ``sigma``, or with ``per_track`` each track's own s, uniform in [0, sigma]."""
    def jitter(t: Track) -> Track:
        s = sigma * rng.uniform() if per_track else sigma
        return Track(t.ped_id, t.start_step, t.positions + rng.normal(0.0, s, t.positions.shape))

    return [Recording(rec.name, tuple(jitter(t) for t in rec.tracks), rec.frame_step) for rec in recordings]
