"""speed.md and speed_roofline.png from a ``benchmark_speed.py`` JSON (tables, targets, the figure)."""

from __future__ import annotations

import os
from pathlib import Path

# The in-process speed targets the project set itself (guided, the bundle's sampler).
TARGETS = {"afps_64": 2000.0, "latency_1_ms": 5.0, "guided_ratio": 1.3, "bf16_peak_pct_64": 30.0}


def f1(x) -> str:
    return "—" if x is None else f"{x:.1f}" if abs(x) >= 10 else f"{x:.3g}"


def peaks(res: dict) -> dict[str, float]:
    """Best GFLOP/s per dtype over the reference shapes."""
    out: dict[str, float] = {}
    for r in res["matmul"]:
        out[r["dtype"]] = max(out.get(r["dtype"], 0.0), r["gflops"])
    return out


def built(res: dict, modifier: str) -> str:
    """How long the variants with ``+modifier`` took to compile, or that this run has none."""
    times = [f"{k} {v:.0f} s" for k, v in res["build_s"].items() if modifier in k.split("+")]
    return ", ".join(times) if times else "none in this run"


def find(rows: list[dict], variant: str, agents: int, guided: bool, sampler: str) -> dict | None:
    return next((r for r in rows if (r["variant"], r["agents"], r["guided"], r["sampler"]) ==
                 (variant, agents, guided, sampler)), None)


def workload_table(res: dict) -> list[str]:
    pk = peaks(res)
    out = ["| variant | sampler | agents | guided | rounds | p50 ms | p99 ms | CPU p50 ms | agent-forecasts/s "
           "| GFLOP/forecast "
           "| achieved GFLOP/s | % of bf16 peak | % of fp32 peak |",
           "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["workloads"]:
        share16, share32 = (f"{100 * r['achieved_gflops'] / pk[d]:.1f}%" for d in ("bfloat16", "float32"))
        if pk["bfloat16"] < pk["float32"]:
            share16 = "n/a"  # no bf16 matrix kernels: that "peak" is torch's reference path, no limit of the machine
        out.append(f"| {r['variant']} | {r['sampler']} | {r['agents']} | {'yes' if r['guided'] else 'no'} "
                   f"| {r['rounds']} | {f1(r['p50_ms'])} | {f1(r['p99_ms'])} | {f1(r.get('cpu_p50_ms'))} "
                   f"| {r['agent_forecasts_per_s']:.0f} "
                   f"| {r['gflop_per_forecast']:.3f} | {f1(r['achieved_gflops'])} | {share16} | {share32} |")
    return out


def ratio_table(res: dict) -> list[str]:
    """Guided/unguided per variant, and each variant's speed-up over the first (p50 ratios, same run)."""
    base = res["variants"][0]
    out = [f"| variant | sampler | agents | guided / unguided | speed-up over {base}, guided | unguided |",
           "|---|---|---:|---:|---:|---:|"]
    for r in res["workloads"]:
        if not r["guided"]:
            continue
        u = find(res["workloads"], r["variant"], r["agents"], False, r["sampler"])
        bg = find(res["workloads"], base, r["agents"], True, r["sampler"])
        bu = find(res["workloads"], base, r["agents"], False, r["sampler"])
        out.append(f"| {r['variant']} | {r['sampler']} | {r['agents']} | {r['p50_ms'] / u['p50_ms']:.2f} "
                   f"| {bg['p50_ms'] / r['p50_ms']:.2f}x | {bu['p50_ms'] / u['p50_ms']:.2f}x |")
    return out


def targets(res: dict) -> list[str]:
    pk, s = peaks(res), res["default_sampler"]
    out = ["| variant | 64 x 20 guided >= 2000 agent-fc/s | 1 x 20 guided p50 <= 5 ms | guided/unguided <= 1.3 "
           "(1, 8, 64) | >= 30% of the matmul peak at 64 (bf16; fp32 on a CPU where that is faster) |",
           "|---|---|---|---|---|"]
    limit = max(pk["bfloat16"], pk["float32"])  # without bf16 kernels (AVX2-only CPUs) fp32 is the machine's limit

    def mark(ok: bool) -> str:
        return "met" if ok else "missed"

    for v in res["variants"]:
        many, one = find(res["workloads"], v, 64, True, s), find(res["workloads"], v, 1, True, s)
        ratios = []
        for a in (1, 8, 64):
            g, u = find(res["workloads"], v, a, True, s), find(res["workloads"], v, a, False, s)
            if g and u:
                ratios.append(g["p50_ms"] / u["p50_ms"])
        cells = [f"{many['agent_forecasts_per_s']:.0f}/s ({mark(many['agent_forecasts_per_s'] >= TARGETS['afps_64'])})"
                 if many else "—",
                 f"{one['p50_ms']:.2f} ms ({mark(one['p50_ms'] <= TARGETS['latency_1_ms'])})" if one else "—",
                 (", ".join(f"{x:.2f}" for x in ratios) + f" ({mark(max(ratios) <= TARGETS['guided_ratio'])})")
                 if ratios else "—",
                 f"{100 * many['achieved_gflops'] / limit:.1f}% "
                 f"({mark(100 * many['achieved_gflops'] / limit >= TARGETS['bf16_peak_pct_64'])})"
                 if many else "—"]
        out.append(f"| {v} | " + " | ".join(cells) + " |")
    return out


def roofline(res: dict, path: Path) -> bool:
    """Achieved GFLOP/s per batch size and variant (guided, the bundle's sampler) under both peaks."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    pk, s = peaks(res), res["default_sampler"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for v in res["variants"]:
        rows = sorted((r for r in res["workloads"] if r["variant"] == v and r["guided"] and r["sampler"] == s),
                      key=lambda r: r["agents"])
        ax.plot([r["agents"] for r in rows], [r["achieved_gflops"] for r in rows], "o-", label=v)
    for dtype, style in (("bfloat16", "--"), ("float32", ":")):
        ax.axhline(pk[dtype], color="k", ls=style, lw=1)
        ax.text(1, pk[dtype] * 1.05, f"{dtype} matmul peak {pk[dtype]:.0f} GFLOP/s", fontsize=8)
    ax.axhline(0.3 * pk["bfloat16"], color="r", ls="--", lw=0.8)
    ax.text(1, 0.3 * pk["bfloat16"] * 1.05, "target: 30% of the bf16 peak", fontsize=8, color="r")
    ax.set(xscale="log", yscale="log", xlabel="agents per call (x 20 samples)",
           ylabel="achieved GFLOP/s (matmul FLOPs / p50)",
           title=f"Forecast, guided, {s}: achieved against the matmul peaks ({res['meta']['commit']})")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def models_table(models: list[dict]) -> list[str]:
    out = ["| model | denoiser | d_model | policy params | minADE | minFDE | unguided p50 ms | guided p50 ms |",
           "|---|---|---:|---:|---:|---:|---:|---:|"]
    for m in models:
        u, g = m.get("unguided", {}), m.get("guided", {})
        out.append(f"| {m['model']} | {m['denoiser']} | {m['d_model']} | {m['policy_params']:,} | {f1(m.get('ade'))} "
                   f"| {f1(m.get('fde'))} | {f1(u.get('p50_ms'))} | {f1(g.get('p50_ms'))} |")
    return out


def render(res: dict, md: Path) -> None:
    m, pk = res["meta"], peaks(res)
    fig = md.with_name(f"{md.stem}_roofline.png")
    busy = m.get("busy_before", 0.0)
    shared = (f"**The machine was shared while this ran** (other processes kept {100 * busy:.0f}% of the "
              f"{os.cpu_count()} cores busy just before it; load average {m['load_start']} at the start, "
              f"{m['load_end']} at the end): absolute times include other jobs' time. The variants took turns "
              f"inside each workload, so their ratios are measured under the same load." if busy > 0.15 else
              f"CPU busy with other processes just before the run: {100 * busy:.0f}%; load average {m['load_start']} "
              f"at the start, {m['load_end']} at the end.")
    lines = [f"# Speed ({m['date']})", "", f"Command: `{m['command']}`", "",
             f"Machine: {m['machine']}; Python {m['python']}, torch {m['torch']}, {m['threads']} threads. Commit "
             f"{m['commit']}; checkpoint `{m['checkpoint']}` (sha256 {res['checkpoint_sha256'][:12]}). Run time "
             f"{m['seconds']} s. The bundle samples with {res['default_sampler']}.", "", shared, "",
             "In-process `Forecaster.forecast`, one request per call, 20 samples, 3 tokens (12 steps). Variants: "
             "`module` = the nn.Modules in fp32 (the forward before the hand-written inference); `fp32` / `bf16` = "
             "model/diffusion/inference.py at that precision (eager fp32 runs the modules' own "
             "forward, the faster in fp32; bf16 and the compiled variants the hand-written one); `+compile` = "
             "torch.compile (inductor, dynamic shapes, freezing), compiled before timing ("
             + built(res, "compile") + "); `+autograd` = "
             "guidance's gradient by autograd instead of by hand, `+unpacked` = bf16 weights not packed for oneDNN "
             "(both: the code before the 2026-12-15 overhead work), `+cguide` = guidance's BRS lookup gradient "
             "through torch.compile (the bundle setting `compile_guidance`), compiled before timing ("
             + built(res, "cguide") + "). FLOPs: "
             "FlopCounterMode (matmul-like ops, guidance backward included) on the fp32 forward; "
             "achieved = FLOPs / p50.",
             "", "## Matmul peaks (same run)", "", "| dtype | shape | GFLOP/s |", "|---|---|---:|",
             *[f"| {r['dtype']} | {r['shape']} | {r['gflops']:.0f} |" for r in res["matmul"]], "",
             f"Best: bf16 {pk['bfloat16']:.0f} GFLOP/s, fp32 {pk['float32']:.0f} GFLOP/s "
             f"({pk['bfloat16'] / pk['float32']:.1f}x).", "", "## Targets (guided, the bundle's sampler)", "",
             *targets(res), "", "## Workloads", "", *workload_table(res), "",
             "## Guided / unguided and speed-ups (p50 ratios, same run)", "", *ratio_table(res)]
    if roofline(res, fig):
        lines += ["", "## Achieved against peak", "", f"![achieved GFLOP/s per batch size]({fig.name})"]
    if res.get("models"):
        lines += ["", "## Other checkpoints (64 agents x 20, module path)", "", *models_table(res["models"])]
    for name, table in res["profiles"].items():
        lines += ["", f"## Profile: {name}", "", "```", table, "```"]
    md.write_text("\n".join(lines) + "\n")
