"""``reachcast eval``: evaluate a checkpoint on ETH/UCY test windows and write the metrics."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from model.cli.help import DefaultsHelpFormatter
from model.host import machine_summary, source_commit

SCENE_CHOICES = ("eth", "hotel", "univ", "zara1", "zara2", "all")


def add_eval_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="minADE/minFDE@K, multimodality and baselines on ETH/UCY test data, one "
                       "request per test instant as a tracker would send it (model.instants)",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--checkpoint", help="checkpoint directory (omit: the shipped one)")
    p.add_argument("--data-dir", help="ETH/UCY root (<scene>/<split>/*.txt; `reachcast data eth-ucy` builds it); "
                   "required without --unseen")
    p.add_argument("--scene", choices=SCENE_CHOICES, default="all",
                   help="test scene, or 'all' for the five (use per-fold checkpoints for a fair number)")
    p.add_argument("--future-steps", type=int, choices=(12, 24), default=12, help="forecast horizon, in steps")
    p.add_argument("--num-samples", type=int, default=20, help="K: samples per agent (the best of K is scored)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the requests and of the CV-S noise")
    p.add_argument("--guidance-scale", type=float, default=None, help="omit: the checkpoint's default")
    p.add_argument("--max-instants", type=int, default=0,
                   help="evenly spaced test instants per scene, one request each (0: all)")
    p.add_argument("--draw", type=int, default=0,
                   help="draw this many samples per agent and keep --num-samples representatives (0: no selection)")
    p.add_argument("--ddim-steps", type=int, default=None,
                   help="sampler: DDIM with this many steps, 0 for DDPM over all K steps (omit: the checkpoint's)")
    p.add_argument("--out", help="write the metrics as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_unseen_args(p)
    p.set_defaults(func=run_eval)


def _add_unseen_args(p: argparse.ArgumentParser) -> None:
    from model.cross_dataset import CheckSpec
    from model.data.unseen import DEFAULT_UNSEEN_DIR, SETS

    g = p.add_argument_group("the cross-dataset check (--unseen; data/unseen/SOURCE.md gives its sampling rule)")
    g.add_argument("--unseen", action="store_true",
                   help="score the unseen sets instead of ETH/UCY: every engine, i.i.d. and with a draw, by speed "
                   "bin and behaviour, at 8->12 and 8->24 (--num-samples and --seeds apply; --out gets the JSON, "
                   "and the markdown table beside it as .md)")
    g.add_argument("--unseen-dir", default=str(DEFAULT_UNSEEN_DIR),
                   help="folder of the sets (arxiepiskopi1/, citr/, vru/); a set it lacks is read from the "
                   "repository's data/unseen where it ships, else skipped")
    g.add_argument("--sets", nargs="+", choices=SETS, default=list(SETS), help="the sets to score")
    g.add_argument("--max-agents", type=int, default=CheckSpec.max_agents,
                   help="instants are taken, in a shuffled order, until this many agents (VRU: all its windows)")
    g.add_argument("--unseen-draw", type=int, default=CheckSpec.draw, help="M of the rows with a draw")
    g.add_argument("--seeds", type=int, nargs="+", default=list(CheckSpec.seeds),
                   help="the requests' seeds: each agent's errors are averaged over them, and the spread over them "
                   "is reported (one seed's mean moves by about 0.02 from the next one's)")


METRIC_HEADER = ("| windows | minADE@K (m) | minFDE@K (m) | MM (m) | sample feas | GT feas "
                 "| CV ADE/FDE (m) | CV-S ADE/FDE (m) |")

LEGEND = """\
windows: scored agents (one per pedestrian with a full future at a test instant).
minADE@K / minFDE@K: mean over agents of the smallest average / final displacement error among the K samples,
  each minimum taken separately (Social-GAN style), in meters.
MM: multimodality, the mean distance between random pairs of samples of one agent, in meters.
sample feas / GT feas: share of chunk transitions inside the reachable sets, of the samples / of the true
  futures (n/a: the checkpoint has no reachable sets).
CV / CV-S: constant velocity, and constant velocity with Gaussian heading noise (K samples), on the same agents."""


def _share(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def metric_cells(r: dict) -> str:
    """The metric columns of one result row of ``model.evaluate.evaluate_scene`` (matches METRIC_HEADER)."""
    return (f"| {r['windows']} | {r['ade']:.3f} | {r['fde']:.3f} | {r['multimodality']:.3f} "
            f"| {_share(r['sample_feasibility'])} | {_share(r['gt_feasibility'])} "
            f"| {r['cv_ade']:.3f}/{r['cv_fde']:.3f} | {r['cvs_ade']:.3f}/{r['cvs_fde']:.3f} |")


def _table(rows: list[dict], k: int) -> str:
    lines = ["| scene " + METRIC_HEADER.replace("@K", f"@{k}"), "|---" * 9 + "|"]
    lines += [f"| {r['scene']} " + metric_cells(r) for r in rows]
    return "\n".join(lines + ["", LEGEND.replace("the K samples", f"the K = {k} samples")])


def _warn_if_trained_on(checkpoint: str | None, data_dir: str, scenes: tuple[str, ...]) -> None:
    """Warn (stderr) for each scene whose test recordings the checkpoint was trained on."""
    from model.checkpoint import read_manifest
    from model.evaluate import trained_on
    from model.forecaster import DEFAULT_CHECKPOINT

    manifest = read_manifest(Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT)
    for scene in scenes:
        seen = trained_on(manifest, data_dir, scene)
        if seen:
            print(f"warning: the checkpoint was trained on {', '.join(seen)}, which scene {scene}'s test split "
                  f"also holds: its numbers there are not held-out (use that scene's leave-one-out fold)",
                  file=sys.stderr)


def run_eval(args: argparse.Namespace) -> int:
    if args.unseen:
        return run_unseen(args)
    if not args.data_dir:
        raise ValueError("--data-dir is required (the ETH/UCY layout that `reachcast data eth-ucy --out DIR` "
                         "builds), or --unseen for the unseen sets")
    from model.data.splits import SCENES
    from model.evaluate import EvalSpec, average, evaluate_scene
    from model.forecaster import load_forecaster

    fc = load_forecaster(args.checkpoint)  # ours or a baseline's
    if args.ddim_steps is not None:  # a sampler of the policy's: checked as the bundle's inference config is
        if "policy" not in fc.engines:
            raise ValueError("--ddim-steps applies to checkpoints with the diffusion policy only")
        fc = fc.with_inference(sampler="ddim" if args.ddim_steps else "ddpm", steps=args.ddim_steps)
    spec = EvalSpec(future_steps=args.future_steps, num_samples=args.num_samples, seed=args.seed,
                    guidance_scale=args.guidance_scale, max_instants=args.max_instants, draw=args.draw)
    scenes = SCENES if args.scene == "all" else (args.scene,)
    _warn_if_trained_on(args.checkpoint, args.data_dir, scenes)
    rows = [evaluate_scene(fc, args.data_dir, s, spec, progress=not args.quiet) for s in scenes]
    if len(rows) > 1:
        rows.append(average(rows))
    print(_table(rows, spec.num_samples))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        payload = {"spec": dataclasses.asdict(spec), "rows": rows}
        Path(args.out).write_text(json.dumps(payload, indent=2, default=str) + "\n")
        print(f"metrics written to {args.out}")
    return 0


def run_unseen(args: argparse.Namespace) -> int:
    """``reachcast eval --unseen``: the cross-dataset check (model.cross_dataset), a table and JSON."""
    import shlex
    import time

    import torch

    from model.cross_dataset import CheckSpec, run_check
    from model.forecaster import load_forecaster

    if args.max_agents < 1 or args.num_samples < 1 or args.unseen_draw < args.num_samples:
        raise ValueError("--max-agents and --num-samples must be >= 1, and --unseen-draw >= --num-samples")
    if len(set(args.seeds)) != len(args.seeds):
        raise ValueError(f"--seeds must differ, got {args.seeds}")
    fc = load_forecaster(args.checkpoint)
    spec = CheckSpec(num_samples=args.num_samples, seeds=tuple(args.seeds), draw=args.unseen_draw,
                     max_agents=args.max_agents)
    log = (lambda _: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    started = time.time()
    result = run_check(fc, args.unseen_dir, tuple(args.sets), spec, log)
    result["checkpoint"] = {"name": fc.info.name, "sha256": fc.info.checkpoint_sha256}
    result["run"] = {"command": shlex.join(["reachcast", *getattr(args, "argv", ["eval", "--unseen"])]),
                     "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                     "seconds": round(time.time() - started), "torch_threads": torch.get_num_threads(),
                     "machine": machine_summary(), "commit": source_commit()}
    table = unseen_markdown(result)
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1) + "\n")
        out.with_suffix(".md").write_text(table + "\n")
        print(f"results written to {out} and {out.with_suffix('.md')}")
    return 0


def _pair(a: float | None, b: float | None, digits: int = 2) -> str:
    return "n/a" if a is None or b is None else f"{a:.{digits}f}/{b:.{digits}f}"


def _ratio_cell(c: dict) -> str:
    return f"{_pair(c.get('ade_ratio'), c.get('fde_ratio'))} ({c['agents']})" if c["agents"] else "– (0)"


def _sd(c: dict) -> str:
    """" ± sd/sd" over the seeds, or nothing for one seed (or a result written before the seeds)."""
    sd = c.get("ade_ratio_sd"), c.get("fde_ratio_sd")
    return f" ± {_pair(*sd)}" if None not in sd and any(sd) else ""


def unseen_markdown(result: dict) -> str:
    """The check's tables: per horizon, each set and request kind (overall and by speed bin), the mean over the
    sets, and each set's behaviours where it has them (VRU)."""
    from model.cross_dataset import HORIZONS

    spec, ck, run = result["spec"], result.get("checkpoint", {}), result.get("run", {})
    where = "".join(f", {k} {run[k]}" for k in ("machine", "commit") if k in run)
    lines = [f"`{run['command']}` ({run['date']}, {run['seconds']} s, {run['torch_threads']} torch threads{where})",
             ""] if run else []
    seeds = ", ".join(map(str, spec["seeds"]))
    lines += [f"Checkpoint {ck.get('name', '?')} ({str(ck.get('sha256', ''))[:16]}). Requests: seeds {seeds} (CV-S "
              f"numpy seeded alike), {spec['num_samples']} samples, one per instant; at most {spec['max_agents']} "
              "agents a set. Ratio cells: the model's minADE/minFDE over CV-S's on the same agents (agents), each "
              "agent's errors averaged over the seeds; ± the standard deviation over the seeds of each seed's "
              "ratio."]
    lines += [f"- {name}: skipped ({s['skipped']})" for name, s in result["sets"].items() if "skipped" in s]
    for horizon in map(str, HORIZONS):
        lines += _horizon_tables(result, horizon)
    return "\n".join(lines)


def _horizon_tables(result: dict, horizon: str) -> list[str]:
    from model.data.unseen import speed_bin_names

    bins = speed_bin_names()
    rows, behaviour_tables = [], []
    for name, s in result["sets"].items():
        h = s.get("horizons", {}).get(horizon)
        if h is None:
            continue
        if h.get("too_few"):
            rows.append(f"| {name} ({h['agents']}) | too few windows this long |" + " |" * (3 + len(bins)))
            continue
        for label, r in h["rows"].items():
            a = r["all"]
            rows.append(f"| {name} ({h['agents']}) | {label} | {_pair(a['ade'], a['fde'], 3)} | "
                        f"{_pair(a['cvs_ade'], a['cvs_fde'], 3)} | **{_pair(a['ade_ratio'], a['fde_ratio'])}**"
                        f"{_sd(a)} | "
                        + " | ".join(_ratio_cell(r["speed"][b]) for b in bins) + " |")
        behaviour_tables += _behaviour_table(name, horizon, h["rows"])
    if not rows:
        return []
    means = [f"| mean of {m['sets']} sets | {label} | | | **{_pair(m['ade_ratio'], m['fde_ratio'])}**{_sd(m)} |"
             + " |" * len(bins) for label, m in result["mean"].get(horizon, {}).items()]
    head = ("| set (agents) | request | minADE/minFDE (m) | CV-S (m) | model/CV-S | "
            + " | ".join(f"last speed {b}" for b in bins) + " |")
    return ["", f"## 8 → {horizon}", "", head, "|---" * (5 + len(bins)) + "|", *rows, *means, *behaviour_tables]


def _behaviour_table(name: str, horizon: str, rows: dict) -> list[str]:
    """The set's ratio cells by behaviour, one row a request kind; nothing for a set without behaviours."""
    labelled = {label: r["behaviour"] for label, r in rows.items() if "behaviour" in r}
    if not labelled:
        return []
    names = list(next(iter(labelled.values())))
    out = ["", f"{name} by behaviour, 8 → {horizon}:", "", "| request | " + " | ".join(names) + " |",
           "|---" * (1 + len(names)) + "|"]
    return out + [f"| {label} | " + " | ".join(_ratio_cell(cells[n]) for n in names) + " |"
                  for label, cells in labelled.items()]
