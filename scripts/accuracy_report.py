"""Tables and figures of scripts/benchmark_accuracy.py, from its cached cells (no model is run here except for
the handful of example windows)."""

from __future__ import annotations

import argparse
import datetime
import shlex
import textwrap
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from provenance import commit

from model.evaluate import EvalSpec, forecast_instants, scene_instants
from model.host import machine_summary

EXAMPLES_PER_SCENE = 2  # example windows per scene in the figure
EXAMPLE_POOL = 40  # examples: the windows with the largest true displacement in the first this many instants


@dataclass
class Report:
    args: argparse.Namespace
    rows: list  # the selected Row objects, table order
    model_rows: list  # the rows that were evaluated (CV / CV-S come from these)
    cache: dict
    missing: dict[str, str]  # row key -> why it was not run
    cell_key: Callable
    seconds: float
    argv: list[str] = field(default_factory=list)

    def cells(self, row, scene: str, steps: int) -> list[dict] | None:
        """The row's cells for every base seed, or None unless all of them were run."""
        cells = [self.cache.get(self.cell_key(row, scene, steps, seed, self.args)) for seed in self.args.seeds]
        return None if any(c is None for c in cells) else cells

    def source(self, scene: str, steps: int) -> list[dict] | None:
        """The model cells whose windows carry the CV / CV-S numbers for (scene, steps): the first row's that ran
        (every model row scores the same windows)."""
        return next((c for r in self.model_rows if (c := self.cells(r, scene, steps)) is not None), None)

    def per_seed(self, row, scene: str, steps: int) -> list[dict] | None:
        """windows, ade, fde, mm, feas, ms (and the ADE-vs-horizon curve) of one row on one scene, per seed."""
        cells, prefix = (self.cells(row, scene, steps), "") if row.folds else \
            (self.source(scene, steps), row.key + "_")
        if cells is None:
            return None
        return [{"windows": c["windows"], "ade": c[prefix + "ade"], "fde": c[prefix + "fde"],
                 "mm": c[prefix + "multimodality"],
                 "feas": _number(c[prefix + "feasibility"] if prefix else c["sample_feasibility"]),
                 "ms": c.get("ms_per_agent", float("nan")) if not prefix else float("nan"),
                 "curve": c.get(prefix + "ade_by_horizon"), "gt_feas": _number(c["gt_feasibility"])} for c in cells]

    def values(self, row, scene: str, steps: int) -> dict | None:
        """Means over the base seeds, plus ``ade_sd`` / ``fde_sd`` (their standard deviation), or None."""
        return _summarise(self.per_seed(row, scene, steps))

    def average(self, row, steps: int) -> dict | None:
        """The five-scene average, per seed, then its mean and spread over the seeds."""
        per = [self.per_seed(row, s, steps) for s in self.args.scenes]
        if any(v is None for v in per):
            return None
        seeds = []
        for k in range(len(self.args.seeds)):
            scenes = [p[k] for p in per]
            avg = {m: float(np.mean([v[m] for v in scenes])) for m in ("ade", "fde", "mm", "feas", "gt_feas", "ms")}
            avg["windows"] = int(sum(v["windows"] for v in scenes))
            curves = [v["curve"] for v in scenes]
            avg["curve"] = np.mean(curves, axis=0).tolist() if all(curves) else None
            seeds.append(avg)
        return _summarise(seeds)


def _number(value: float | None) -> float:
    """A feasibility, NaN for a model without reachable sets (which has none)."""
    return float("nan") if value is None else value


def _summarise(per_seed: list[dict] | None) -> dict | None:
    if per_seed is None:
        return None
    out = {m: float(np.mean([v[m] for v in per_seed])) for m in ("ade", "fde", "mm", "feas", "gt_feas", "ms")}
    out.update(windows=per_seed[0]["windows"], ade_sd=float(np.std([v["ade"] for v in per_seed])),
               fde_sd=float(np.std([v["fde"] for v in per_seed])))
    curves = [v["curve"] for v in per_seed]
    out["curve"] = np.mean(curves, axis=0).tolist() if all(curves) else None
    return out


# -- markdown ---------------------------------------------------------------------------------------------
# Published best-of-20 per scene (eth, hotel, univ, zara1, zara2) and average, leak-free as far as known
# (quoted from their papers), for the comparison beside ours.
PUBLISHED = {
    "MoFlow": ("0.40/0.57", "0.11/0.17", "0.23/0.39", "0.15/0.26", "0.12/0.22", "0.20/0.32"),
    "SingularTrajectory": ("0.35/0.42", "0.13/0.19", "0.25/0.44", "0.19/0.32", "0.15/0.25", "0.21/0.32"),
    "AgentFormer (normalisation-leak fix)": ("0.45/0.75", "0.14/0.22", "0.25/0.45", "0.18/0.30", "0.14/0.24",
                                             "0.23/0.39"),
}


def _full_table(report: Report, steps: int, scene: str | None) -> str:
    lines = ["| method | windows | minADE@20 (± sd over seeds) | minFDE@20 (± sd) | multimodality "
             "| sample feasibility | ms per agent |", "|---" * 7 + "|"]
    gt = None
    for row in report.rows:
        v = report.average(row, steps) if scene is None else report.values(row, scene, steps)
        if v is None:
            lines.append(f"| {row.label} | not run | | | | | |")
            continue
        gt = v["gt_feas"]
        ms = "" if np.isnan(v["ms"]) else f"{v['ms']:.2f}"
        lines.append(f"| {row.label} | {v['windows']} | {v['ade']:.3f} ± {v['ade_sd']:.3f} "
                     f"| {v['fde']:.3f} ± {v['fde_sd']:.3f} | {v['mm']:.3f} | {v['feas']:.3f} | {ms} |")
    note = f"\n\nGround-truth feasibility on these windows: {gt:.3f}." if gt is not None and gt == gt else ""
    return "\n".join(lines) + note


def _scene_matrix(report: Report, steps: int) -> str:
    scenes = report.args.scenes
    lines = ["| method | " + " | ".join(scenes) + " | average |", "|---" * (len(scenes) + 2) + "|"]
    for row in report.rows:
        cells = []
        for v in [report.values(row, s, steps) for s in scenes] + [report.average(row, steps)]:
            cells.append("not run" if v is None else f"{v['ade']:.3f}/{v['fde']:.3f}")
        lines.append(f"| {row.label} | " + " | ".join(cells) + " |")
    if steps == 12 and tuple(scenes) == ("eth", "hotel", "univ", "zara1", "zara2"):
        lines += [f"| *published: {name}* | " + " | ".join(vals) + " |" for name, vals in PUBLISHED.items()]
    return "\n".join(lines)


def _machine() -> str:
    return (f"{machine_summary()}, shared with other jobs "
            f"(torch {torch.__version__}, {torch.get_num_threads()} threads)")


def _checkpoints(report: Report) -> str:
    """``folds/eth 1a2b...`` for every fold whose cells are in the tables."""
    seen: dict[str, str] = {}
    for row in report.model_rows:
        for scene in report.args.scenes:
            for c in report.cells(row, scene, report.args.future_steps[0]) or []:
                seen.setdefault(f"{row.folds}/{scene}", c.get("weights_sha256", "?")[:16])
    return ", ".join(f"`{k}` {v}" for k, v in sorted(seen.items())) or "none"


def markdown(report: Report, figures: dict[str, str]) -> str:
    a = report.args
    cell_seconds = sum(c.get("cell_seconds", 0.0) for c in report.cache.values()
                       if c.get("row") in {r.key for r in report.model_rows})
    cmd = "python scripts/benchmark_accuracy.py " + shlex.join(report.argv)
    out = [
        "# Accuracy on ETH/UCY, leave-one-scene-out", "",
        f"Command: `{cmd}`  ", f"Machine: {_machine()}  ", f"Date: {datetime.date.today().isoformat()}  ",
        f"Run time: {report.seconds:.0f} s for this invocation; {cell_seconds:.0f} s of evaluation in all cells "
        "(cached cells included)", "",
        f"Each fold's checkpoint (`{a.folds_root}/<dir>/<scene>`) on its held-out test scene, **on the service "
        "path**: one request per test instant with every pedestrian visible then (short tracks included, down "
        "to min_history), the context computed by the Forecaster from those agents, a seed per request derived "
        f"from the base seed; base seeds {', '.join(map(str, a.seeds))} (mean ± standard deviation over them). "
        f"Subsampling, the same for every row: at most {a.max_instants or 'all'} evenly spaced test instants "
        "per scene; every full window (8 observed + the horizon) of those instants is scored (counts in the "
        f"tables). Best of {a.num_samples}, each minimum over the samples taken separately (Social-GAN style). "
        "Rows with a draw M draw M samples per agent and return 20 representatives of them (chosen by the "
        "row's selection, `model.representatives`; the choice never sees the ground truth). "
        "CV and CV-S (Gaussian heading noise, σ = 25°) run on the same windows in the same run. "
        "Multimodality: mean l2 distance between 20 random pairs of samples of one input. Sample feasibility: "
        "share of the samples' chunk transitions inside the backward reachable sets. ms per agent: forecast "
        "wall time per agent sent (all agents of the requests, scored or not), on the shared machine. "
        "Raw cells: `accuracy.json`.",
    ]
    out += ["", f"Commit: {commit()}. Checkpoints (weights sha256, first 16 hex digits): " + _checkpoints(report)]
    not_run = [(r, report.missing[r.key]) for r in report.rows if r.key in report.missing]
    if not_run:
        out += ["", "Not run:", ""] + [f"- {r.label}: {why}" for r, why in not_run]
    for steps in a.future_steps:
        out += ["", f"## 8→{steps}", "", f"### Average over the scenes ({', '.join(a.scenes)})", "",
                _full_table(report, steps, None),
                "", "### Per scene (minADE/minFDE@20, m)", "", _scene_matrix(report, steps), "",
                "<details><summary>per-scene tables with every column</summary>", ""]
        for scene in a.scenes:
            out += [f"#### {scene}", "", _full_table(report, steps, scene), ""]
        out += ["</details>"]
    if "horizon" in figures:
        out += ["", "## minADE@20 against the horizon", "",
                f"From the 8→{max(a.future_steps)} samples: minADE@20 over the first h steps, averaged over the "
                "scenes.", "", f"![ADE against horizon]({figures['horizon']})", "", figures["horizon_table"]]
    if "examples" in figures:
        out += ["", "## Example forecasts", "", figures["examples_note"], "",
                f"![examples]({figures['examples']})"]
    return "\n".join(out) + "\n"


# -- figures ----------------------------------------------------------------------------------------------
def draw_figures(report: Report, out: Path, example_model) -> dict[str, str]:
    """The figures' file names and notes; none without matplotlib (the ``bench`` extra), the tables still come."""
    try:
        import matplotlib
    except ImportError:
        print("matplotlib is not installed (pip install -e '.[bench]'): no figures this time", flush=True)
        return {}

    matplotlib.use("Agg")
    figures: dict[str, str] = {}
    _horizon_figure(report, out, figures)
    if example_model is not None:
        _examples_figure(report, out, example_model, figures)
    return figures


def _horizon_figure(report: Report, out: Path, figures: dict[str, str]) -> None:
    import matplotlib.pyplot as plt

    steps = max(report.args.future_steps)
    curves = {r.label: c["curve"] for r in report.rows if r.curve and (c := report.average(r, steps)) and c["curve"]}
    if not curves:
        return
    dt = 0.4  # ETH/UCY step (s)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, curve in curves.items():
        h = np.arange(4, 4 + len(curve))
        ax.plot(h * dt, curve, marker="o", markersize=3, label=textwrap.fill(label, 60))  # long labels wrap
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("minADE@20 (m)")
    ax.set_title(f"ETH/UCY leave-one-scene-out, mean over {', '.join(report.args.scenes)}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")  # the curves rise to the right: the upper left stays clear
    fig.tight_layout()
    fig.savefig(out / "accuracy_horizon.png", dpi=120)
    plt.close(fig)
    shown = [h for h in (4, 8, 12, 16, 20, 24) if h <= steps]
    lines = ["| method | " + " | ".join(f"h={h}" for h in shown) + " |", "|---" * (len(shown) + 1) + "|"]
    lines += [f"| {label} | " + " | ".join(f"{c[h - 4]:.3f}" for h in shown) + " |" for label, c in curves.items()]
    figures.update(horizon="accuracy_horizon.png", horizon_table="\n".join(lines))


def _pick_examples(w, steps: int) -> np.ndarray:
    disp = np.linalg.norm(w.future[:, steps - 1] - w.history[:, -1], axis=-1)
    return np.argsort(-disp, kind="stable")[:EXAMPLES_PER_SCENE]


def _examples_figure(report: Report, out: Path, example_model, figures: dict[str, str]) -> None:
    import matplotlib.pyplot as plt

    loader, row = example_model
    a = report.args
    steps = max(a.future_steps)
    spec = EvalSpec(future_steps=steps, num_samples=a.num_samples, seed=a.seeds[0], guidance_scale=row.guidance_scale,
                    max_instants=a.max_instants, draw=row.draw)
    panels = []
    for scene in a.scenes:
        fc = loader(scene)  # served with the row's inference settings
        if fc is None:
            continue
        w, samples, _ = forecast_instants(fc, scene_instants(fc, a.data_dir, scene, spec)[:EXAMPLE_POOL], spec)
        idx = _pick_examples(w, steps)
        panels += [(scene, int(i), w.history[i], w.future[i, :steps], samples[i]) for i in idx]
    if not panels:
        return
    nrow = (len(panels) + EXAMPLES_PER_SCENE - 1) // EXAMPLES_PER_SCENE
    fig, axes = plt.subplots(nrow, EXAMPLES_PER_SCENE, figsize=(4.2 * EXAMPLES_PER_SCENE, 3.8 * nrow), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax, (scene, i, hist, truth, samp) in zip(axes.flat, panels):
        for k, s in enumerate(samp):
            ax.plot(s[:, 0], s[:, 1], color="tab:blue", alpha=0.35, lw=0.8, label="20 samples" if k == 0 else None)
        ax.plot(hist[:, 0], hist[:, 1], "k.-", label="history (3.2 s)")
        ax.plot(np.r_[hist[-1:, 0], truth[:, 0]], np.r_[hist[-1:, 1], truth[:, 1]], color="tab:green", lw=2,
                label="ground truth")
        ade = np.linalg.norm(samp - truth, axis=-1).mean(-1).min()
        ax.set_title(f"{scene}, window {i}: minADE {ade:.2f} m", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=7, loc="best")
    title = f"{row.label}, 8→{steps}, guidance scale {row.guidance_scale:g}, base seed {a.seeds[0]}"
    title = textwrap.fill(title, 40 * EXAMPLES_PER_SCENE)  # long row labels: wrapped, not cut
    fig.suptitle(title, fontsize=9)
    # tight_layout leaves the suptitle out: keep 0.18 in per title line free above the panels
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.18 * (title.count("\n") + 1) / fig.get_figheight()))
    fig.savefig(out / "accuracy_examples.png", dpi=110)
    plt.close(fig)
    figures.update(examples="accuracy_examples.png", examples_note=(
        f"Per scene, the {EXAMPLES_PER_SCENE} test windows with the largest true displacement over 8→{steps} among "
        f"the windows of the first {EXAMPLE_POOL} test instants; black: history, green: ground truth, blue: the "
        f"{a.num_samples} samples (metres, world frame)."))
