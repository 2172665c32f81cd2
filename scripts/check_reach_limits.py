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
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.config import ReachConfig  # noqa: E402
from model.reach.field import ReachField  # noqa: E402
from model.reach.guidance import select_sets, transition_values  # noqa: E402
from model.reach.solver import build_cache, load_cache, save_cache  # noqa: E402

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


def get_field(cfg: ReachConfig, cache_dir: Path) -> tuple[ReachField, float]:
    """Build (or load) the cache of cfg; returns the field and the build seconds (0 when loaded)."""
    tag = f"a{cfg.a_max}_w{cfg.omega_max}_{'tube' if cfg.tube else 'slice'}_v" + "-".join(map(str, cfg.v_max))
    path = cache_dir / f"brs_{tag}_{hashlib.sha1(repr(cfg).encode()).hexdigest()[:10]}.safetensors"
    if path.exists():
        return ReachField(load_cache(str(path))), 0.0
    t0 = time.time()
    cache = build_cache(cfg, DT, CHUNK, progress=True)
    seconds = time.time() - t0
    save_cache(str(path), cache)
    return ReachField(cache), seconds


def subset_field(field: ReachField, keep: list[int]) -> ReachField:
    """The field restricted to some of its v_max sets (same grids)."""
    sub = object.__new__(ReachField)
    sub.__dict__.update(field.__dict__)
    for name in ("values", "v_max", "extent", "speed_tol", "radius"):
        setattr(sub, name, getattr(field, name)[keep])
    sub._flat = sub.values.reshape(-1, field.nx, field.ny, field.nv, field.ntheta)
    return sub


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


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, required=True)
    p.add_argument("--obs", type=int, default=8)
    p.add_argument("--pred", type=int, default=12)
    p.add_argument("--limits", nargs="+", help="a_max,omega_max pairs",
                   default=["0.5,1.0", "1.0,2.0", "1.5,1.5", "1.5,2.0", "1.5,3.0", "2.0,2.0"])
    p.add_argument("--sets", nargs="+", default=["1.0,2.0,3.0", "1.5,3.0", "3.0"], help="v_max set lists")
    p.add_argument("--modes", nargs="+", default=["slice", "tube"], choices=["slice", "tube"])
    p.add_argument("--tube-limits", nargs="*", default=None, help="limits to also run as tube (default: all)")
    p.add_argument("--margin", type=float, default=ReachConfig.speed_margin)
    p.add_argument("--cache-dir", type=Path, default=Path("/tmp/reach_cache"))
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    windows = {s: scene_windows(args.data_dir, s, args.obs + args.pred) for s in SCENES}
    set_lists = [tuple(float(v) for v in s.split(",")) for s in args.sets]
    all_v = tuple(sorted({v for s in set_lists for v in s}))
    print("| a_max | omega_max | mode | v_max sets | " + " | ".join(SCENES)
          + " | pooled | scene mean | set use |")
    print("|---" * (len(SCENES) + 7) + "|")
    for lim in args.limits:
        a, w = (float(x) for x in lim.split(","))
        for mode in args.modes:
            if mode == "tube" and args.tube_limits is not None and lim not in args.tube_limits:
                continue
            cfg = dataclasses.replace(ReachConfig(), a_max=a, omega_max=w, v_max=all_v, tube=mode == "tube")
            field, secs = get_field(cfg, args.cache_dir)
            for sets in set_lists:
                sub = subset_field(field, [all_v.index(v) for v in sets])
                row, usage, n_all, n_pass = [], np.zeros(len(sets)), 0, 0.0
                for s in SCENES:
                    rate, use = pass_rate(sub, windows[s], args.obs, args.margin)
                    row.append(rate)
                    n = len(windows[s]) * (args.pred // CHUNK)
                    n_all, n_pass, usage = n_all + n, n_pass + rate * n, usage + use * len(windows[s])
                usage /= sum(len(x) for x in windows.values())
                cells = " | ".join(f"{100 * r:.1f}" for r in row)
                use = "/".join(f"{100 * u:.0f}" for u in usage)
                print(f"| {a} | {w} | {mode} | {sets} | {cells} | {100 * n_pass / n_all:.1f} | "
                      f"{100 * np.mean(row):.1f} | {use} |", flush=True)
            if secs:
                print(f"<!-- built {len(all_v)} sets in {secs:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
