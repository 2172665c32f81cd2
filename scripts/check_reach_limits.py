"""Share of ground-truth ETH/UCY test transitions that pass the reachability check, per candidate limits.

    nice python scripts/check_reach_limits.py --data-dir ../shared/data/eth_ucy

For each (a_max, omega_max, per-slice or tube) the BRS of every v_max value used by the candidate
sets is built once (cached under --cache-dir as safetensors); each v_max set list is then a choice of
those sets. Windows are 8 + 12 consecutive frames of one pedestrian (frames 10 apart, dt = 0.4 s),
read straight from the text files with numpy. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import time
from pathlib import Path

import numpy as np
import torch

from model.config import ReachConfig
from model.reach.field import ReachField
from model.reach.guidance import select_sets, transition_values
from model.reach.solver import (
    assemble_cache,
    build_cache,
    load_cache,
    save_cache,
    solve_set,
    to_float16,
)

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
DT = 0.4
CHUNK = 4


def read_tracks(path: Path) -> list[np.ndarray]:
    """Runs of consecutive frames (step 10) per pedestrian: list of (n, 2) positions."""
    rows = np.loadtxt(path, ndmin=2)
    out = []
    for ped in np.unique(rows[:, 1]):
        t = rows[rows[:, 1] == ped]
        t = t[np.argsort(t[:, 0])]
        breaks = np.where(np.diff(t[:, 0]) != 10)[0] + 1
        out.extend(seg[:, 2:4] for seg in np.split(t, breaks))
    return out


def scene_windows(data_dir: Path, scene: str, length: int) -> np.ndarray:
    """All windows of ``length`` consecutive points in <scene>/test, stride 1: (N, length, 2)."""
    wins = []
    for f in sorted((data_dir / scene / "test").glob("*.txt")):
        for tr in read_tracks(f):
            wins.extend(tr[s:s + length] for s in range(len(tr) - length + 1))
    return np.stack(wins) if wins else np.zeros((0, length, 2))


def solver_key(cfg: ReachConfig) -> str:
    """A digest of the fields the solver reads (not speed_margin or softness, which act at lookup)."""
    fields = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("speed_margin", "softness")}
    return hashlib.sha1(repr(sorted(fields.items())).encode()).hexdigest()[:10]


def get_cache(cfg: ReachConfig, cache_dir: Path) -> tuple[dict[str, np.ndarray], float]:
    """Build (or load) the cache of cfg; returns it and the build seconds (0 when loaded)."""
    tag = f"a{cfg.a_max}_w{cfg.omega_max}_{'tube' if cfg.tube else 'slice'}_v" + "-".join(map(str, cfg.v_max))
    path = cache_dir / f"brs_{tag}_{solver_key(cfg)}.safetensors"
    if path.exists():
        return load_cache(str(path)), 0.0
    t0 = time.time()
    cache = build_cache(cfg, DT, CHUNK, progress=True)
    seconds = time.time() - t0
    save_cache(str(path), cache)
    return cache, seconds


def subset_cache(cache: dict[str, np.ndarray], keep: list[int]) -> dict[str, np.ndarray]:
    """The cache restricted to some of its v_max sets (same grids): the per-set arrays indexed, the rest kept."""
    n_sets = len(cache["v_max"])
    per_set = [k for k, v in cache.items() if k not in ("dt", "a_max", "omega_max", "tube")]
    assert all(len(cache[k]) == n_sets for k in per_set), "a per-set array of another length"
    return {k: v[keep] if k in per_set else v for k, v in cache.items()}


def shuffled_chunks(windows: np.ndarray, obs: int, seed: int = 0) -> np.ndarray:
    """Negative control: each future chunk's steps taken from a random other window, chained on.

    (N, obs+pred, 2) -> same shape; the history is kept. Like a random token sequence: every
    transition joins two unrelated motions.
    """
    rng = np.random.default_rng(seed)
    steps = np.diff(windows[:, obs - 1:], axis=1)  # (N, pred, 2) world displacements
    mixed = steps.copy()
    for c in range(0, steps.shape[1], CHUNK):
        mixed[:, c:c + CHUNK] = steps[rng.permutation(len(steps)), c:c + CHUNK]
    fut = windows[:, obs - 1:obs] + np.cumsum(mixed, axis=1)
    return np.concatenate([windows[:, :obs], fut], axis=1)


def pass_rate(field: ReachField, windows: np.ndarray, obs: int, margin: float) -> tuple[float, np.ndarray]:
    """Share of passing transitions and the per-set share of windows, over (N, obs+pred, 2) windows."""
    pts = torch.as_tensor(windows, dtype=torch.float32)
    hist, fut = pts[:, :obs], pts[:, obs:]
    sets = select_sets(field, hist, margin)
    passed = []
    for i in range(0, len(pts), 4096):
        v, valid = transition_values(field, hist[i:i + 4096], fut[i:i + 4096], sets[i:i + 4096], CHUNK)
        passed.append(((v <= 0) | ~valid).all(dim=2).reshape(-1))
    usage = np.bincount(sets.numpy(), minlength=field.n_sets) / max(len(pts), 1)
    return float(torch.cat(passed).float().mean()), usage


def table_cells(field: ReachField, windows: dict[str, np.ndarray], args: argparse.Namespace,
                margin: float) -> str:
    """Per-scene, pooled and scene-mean pass rates (%), the same for shuffled chunks, and set use."""
    row, neg, usage, n_all = [], [], np.zeros(field.n_sets), []
    for s in SCENES:
        rate, use = pass_rate(field, windows[s], args.obs, margin)
        row.append(rate)
        neg.append(pass_rate(field, shuffled_chunks(windows[s], args.obs), args.obs, margin)[0])
        n_all.append(len(windows[s]))
        usage = usage + use * len(windows[s])
    usage /= sum(n_all)
    cells = " | ".join(f"{100 * r:.1f}" for r in row)
    use = "/".join(f"{100 * u:.0f}" for u in usage)
    pooled, pooled_neg = np.average(row, weights=n_all), np.average(neg, weights=n_all)
    return (f"{cells} | {100 * pooled:.1f} | {100 * np.mean(row):.1f} | {100 * pooled_neg:.1f} / "
            f"{100 * np.mean(neg):.1f} | {use}")


def build_default(path: Path, windows: dict[str, np.ndarray], args: argparse.Namespace) -> None:
    """Build, time, save and check the cache of the ReachConfig defaults; print its table row."""
    cfg = ReachConfig()
    t0 = time.time()
    solved = [solve_set(cfg, v, DT, CHUNK) for v in cfg.v_max]
    seconds = time.time() - t0
    raw = sum(int(((v <= 0) != (v.astype(np.float16) <= 0)).sum()) for v, _ in solved)
    flips = sum(int(((v <= 0) != (to_float16(v) <= 0)).sum()) for v, _ in solved)
    nodes = sum(v.size for v, _ in solved)
    smallest = min(float(np.abs(v).min()) for v, _ in solved)
    save_cache(str(path), assemble_cache(cfg, DT, solved))
    print(f"default cache {path}: {path.stat().st_size / 1e6:.2f} MB, built in {seconds:.0f} s; "
          f"float16 sign flips: {raw} of {nodes} nodes with a plain cast (smallest |V| {smallest:.1e}), "
          f"{flips} as stored (to_float16)")
    field = ReachField(load_cache(str(path)))
    print(f"| {cfg.a_max} | {cfg.omega_max} | {'tube' if cfg.tube else 'slice'} | {cfg.v_max} | "
          f"{cfg.speed_margin} | {table_cells(field, windows, args, cfg.speed_margin)} |")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, required=True)
    p.add_argument("--obs", type=int, default=8)
    p.add_argument("--pred", type=int, default=12)
    p.add_argument("--limits", nargs="+", help="a_max,omega_max pairs",
                   default=["0.5,1.0", "1.0,1.5", "1.0,2.0", "1.5,2.0", "2.0,2.0", "1.5,3.0", "2.0,3.0"])
    p.add_argument("--sets", nargs="+", default=["1.0,2.0,3.0", "1.0,1.5,2.0", "1.5,3.0", "3.0"],
                   help="v_max set lists")
    p.add_argument("--modes", nargs="+", default=["slice", "tube"], choices=["slice", "tube"])
    p.add_argument("--tube-limits", nargs="*", default=["0.5,1.0", "1.0,2.0", "1.5,2.0"],
                   help="the limits that also run as a tube")
    p.add_argument("--margins", nargs="+", type=float, default=[ReachConfig.speed_margin],
                   help="speed margins (m/s) for picking a set from the history")
    p.add_argument("--cache-dir", type=Path, default=Path("/tmp/reach_cache"))
    p.add_argument("--build-default", type=Path, default=None,
                   help="only build the ReachConfig defaults' cache to this path, report size/time/flips")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    windows = {s: scene_windows(args.data_dir, s, args.obs + args.pred) for s in SCENES}
    if args.build_default is not None:
        build_default(args.build_default, windows, args)
        return
    set_lists = [tuple(float(v) for v in s.split(",")) for s in args.sets]
    all_v = tuple(sorted({v for s in set_lists for v in s}))
    print("| a_max | omega_max | mode | v_max sets | margin | " + " | ".join(SCENES)
          + " | pooled | scene mean | shuffled: pooled / mean | set use % |")
    print("|---" * (len(SCENES) + 9) + "|")
    for lim in args.limits:
        a, w = (float(x) for x in lim.split(","))
        for mode in args.modes:
            if mode == "tube" and args.tube_limits is not None and lim not in args.tube_limits:
                continue
            cfg = dataclasses.replace(ReachConfig(), a_max=a, omega_max=w, v_max=all_v, tube=mode == "tube")
            cache, secs = get_cache(cfg, args.cache_dir)
            for sets in set_lists:
                sub = ReachField(subset_cache(cache, [all_v.index(v) for v in sets]))
                for margin in args.margins:
                    cells = table_cells(sub, windows, args, margin)
                    print(f"| {a} | {w} | {mode} | {sets} | {margin} | {cells} |", flush=True)
            if secs:
                print(f"<!-- built {len(all_v)} sets in {secs:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
