"""Load test: ``reachcast serve`` on 127.0.0.1 under locust (scripts/locustfile.py) at 1, 8 and 32 concurrent users.

Starts one server on a free port with the given checkpoint (default: the shipped one) and waits for ``/readyz``; then,
for each user count, runs ``locust --headless`` for ``--duration`` seconds and reads the server's resident memory
(/proc/PID/status) before and after. Stops the server with SIGTERM and writes ``<out>.md`` and ``<out>.json``
(default scripts/results/load): p50/p95/p99 latency, requests/s, agent-forecasts/s, errors by kind, RSS per level,
the command, the machine and the date. Needs the ``bench`` extra (``pip install -e '.[bench]'``). About
``len(users) * (duration + 10)`` seconds plus the server's start-up (4 minutes with the defaults).

    python scripts/load_test.py [--users 1 8 32] [--duration 60] [--wait-s 0] [--checkpoint DIR] [--out PREFIX]
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from provenance import checkpoint as provenance
from provenance import machine

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests/ holds the server harness the benchmarks share with the tests
from tests.serve_process import ServeProcess, proc_status  # noqa: E402

DEFAULT_CHECKPOINT = REPO / "model" / "weights" / "default"
DEFAULT_OUT = REPO / "scripts" / "results" / "load"
LOCUSTFILE = REPO / "scripts" / "locustfile.py"
READY_TIMEOUT_S = 180.0  # torch import, checkpoint load and warm-up on a busy 2-core machine
LOCUST_GRACE_S = 120.0  # locust start-up and shutdown beyond the run's duration before it is killed
MAX_USERS, MAX_DURATION_S = 256, 3600  # bounds on what one run may ask for


def locust_argv(url: str, users: int, duration_s: int, csv_prefix: Path) -> list[str]:
    return [sys.executable, "-m", "locust", "-f", str(LOCUSTFILE), "--headless", "-u", str(users), "-r", str(users),
            "-t", f"{duration_s}s", "--host", url, "--csv", str(csv_prefix), "--only-summary"]


def run_level(url: str, users: int, duration_s: int, wait_s: float, work: Path) -> dict:
    """One locust run of ``users`` users for ``duration_s`` seconds, each pausing ``wait_s`` s between requests;
    returns its summary, computed from the per-request log the locustfile writes.

    Locust's ``--csv`` files stay in ``work`` for a look by hand; they are not read here, since the last
    ``_stats.csv`` write can miss the final second of a run. scripts/benchmark_cluster.py runs it too.
    """
    record_path, csv_prefix = work / f"records-{users}.json", work / f"locust-{users}"
    env = {**os.environ, "REACHCAST_LOAD_RECORD": str(record_path), "REACHCAST_LOAD_WAIT_S": str(wait_s)}
    with open(work / f"locust-{users}.log", "wb") as log:
        proc = subprocess.run(locust_argv(url, users, duration_s, csv_prefix), cwd=REPO, env=env, stdout=log,
                              stderr=subprocess.STDOUT, timeout=duration_s + LOCUST_GRACE_S, check=False)
    if not record_path.exists():
        raise RuntimeError(f"locust wrote no records (exit {proc.returncode}); see {work}/locust-{users}.log")
    log_data = json.loads(record_path.read_text(encoding="utf-8"))
    summary = summarise(log_data["records"], log_data["elapsed_s"])
    return {"users": users, "locust_exit_code": proc.returncode, **summary}


def summarise(records: list[list], elapsed_s: float) -> dict:
    """Latency of the answered requests, rates over the whole run, errors by kind, p50 by agent count.

    ``records``: one ``[agents, latency_ms, error kind or None]`` per request, as the locustfile logs them.
    """
    ok = [(n, ms) for n, ms, err in records if err is None]
    lat = np.array([ms for _, ms in ok], dtype=float)
    pct = {f"p{q}_ms": round(float(np.percentile(lat, q)), 1) if len(lat) else None for q in (50, 95, 99)}
    by_agents: dict[int, list[float]] = collections.defaultdict(list)
    for n, ms in ok:
        by_agents[n].append(ms)
    errors = collections.Counter(err for _, _, err in records if err is not None)
    return {"elapsed_s": round(elapsed_s, 2), "requests": len(records), "ok": len(ok), **pct,
            "max_ms": round(float(lat.max()), 1) if len(lat) else None,
            "requests_per_s": round(len(records) / elapsed_s, 2),
            "agent_forecasts": sum(n for n, _ in ok),
            "agent_forecasts_per_s": round(sum(n for n, _ in ok) / elapsed_s, 2),
            "mean_agents_per_request": round(sum(n for n, _ in ok) / len(ok), 2) if ok else None,
            "errors": sum(errors.values()), "errors_by_kind": dict(errors.most_common()),
            "p50_ms_by_agents": {n: round(float(np.median(v)), 1) for n, v in sorted(by_agents.items())}}


def rss_mib(pid: int) -> dict[str, float]:
    """Resident memory now (VmRSS) and at its peak so far (VmHWM), in MiB."""
    kb = proc_status(pid)
    return {"rss_mib": round(kb["VmRSS"] / 1024, 1), "peak_rss_mib": round(kb["VmHWM"] / 1024, 1)}


def start_server(checkpoint: Path, work: Path) -> ServeProcess:
    """The server as a child process, with the service's default settings and threads."""
    return ServeProcess(checkpoint, work, log_level="warning")


def run(args: argparse.Namespace, work: Path) -> dict:
    result = {"date": datetime.datetime.now().astimezone().isoformat(timespec="minutes"),
              "command": "python scripts/load_test.py " + shlex.join(sys.argv[1:]),
              "locust_command": f"locust -f scripts/locustfile.py --headless -u N -r N -t {args.duration}s "
                                "--host URL --csv PREFIX --only-summary",
              "machine": machine(), "checkpoint": str(args.checkpoint), **provenance(args.checkpoint),
              "duration_s": args.duration,
              "wait_s": args.wait_s, "work_dir": str(work), "levels": []}
    with start_server(args.checkpoint, work) as server:
        print(f"server pid {server.pid} on {server.url}: waiting for /readyz", flush=True)
        t0 = time.monotonic()
        server.wait_ready(READY_TIMEOUT_S)
        result["ready_after_s"] = round(time.monotonic() - t0, 1)
        result["rss_ready"] = rss_mib(server.pid)
        for users in args.users:
            before = rss_mib(server.pid)
            level = run_level(server.url, users, args.duration, args.wait_s, work)
            level.update(rss_before=before, rss_after=rss_mib(server.pid),
                         load_average_after=[round(x, 2) for x in os.getloadavg()])
            result["levels"].append(level)
            print(progress(level), flush=True)
        try:
            result["server_exit_code"] = server.terminate()
        except subprocess.TimeoutExpired:
            result["server_exit_code"] = "killed: no exit within 60 s of SIGTERM"
    return result


def progress(lv: dict) -> str:
    return (f"{lv['users']:>3} users: {lv['requests']} requests in {lv['elapsed_s']:.0f} s, "
            f"{lv['requests_per_s']:.2f} req/s, {lv['agent_forecasts_per_s']:.2f} agent-forecasts/s, "
            f"p50/p95/p99 {lv['p50_ms']}/{lv['p95_ms']}/{lv['p99_ms']} ms, {lv['errors']} errors, "
            f"RSS {lv['rss_before']['rss_mib']:.0f} -> {lv['rss_after']['rss_mib']:.0f} MiB")


def markdown(res: dict) -> str:
    m = res["machine"]
    lines = [f"# Load test ({res['date']})", "",
             f"Machine: {m['description']} ({m['cpu']}; Python {m['python']}; niceness {m['niceness']}; "
             f"load average {m['load_average_at_start'][0]} at the start). Checkpoint: `{res['checkpoint']}` "
             f"(weights sha256 `{res['weights_sha256']}`); commit `{res['commit']}`.", "",
             "Command:", "", f"    {res['command']}", "",
             f"which runs, per level, `{res['locust_command']}` against one `reachcast serve` on 127.0.0.1 "
             f"(default settings; ready {res['ready_after_s']} s after start; exit code {res['server_exit_code']} "
             "after SIGTERM). Locust runs on the same machine, so it shares the CPUs with the server.", "",
             "Each request is one scene of 1-8 agents (weights 25/20/15/12/10/8/5/5 %), 20 samples, the default "
             f"horizon and guidance; each user sends its next request {res['wait_s']} s after the last answer. "
             "Latency: send to full body, client side, answered (200, well-formed) requests only; req/s counts "
             "every completed request; agent-forecasts/s counts the agents of answered requests. RSS in MiB.", "",
             "| users | requests | req/s | agent-forecasts/s | p50 ms | p95 ms | p99 ms | errors | RSS before | "
             "RSS after | peak RSS |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for lv in res["levels"]:
        lines.append(f"| {lv['users']} | {lv['requests']} | {lv['requests_per_s']:.2f} | "
                     f"{lv['agent_forecasts_per_s']:.2f} | {lv['p50_ms']} | {lv['p95_ms']} | {lv['p99_ms']} | "
                     f"{lv['errors']} | {lv['rss_before']['rss_mib']:.0f} | {lv['rss_after']['rss_mib']:.0f} | "
                     f"{lv['rss_after']['peak_rss_mib']:.0f} |")
    lines += ["", "Errors by kind: " + "; ".join(map(error_kinds, res["levels"])) + ".", "",
              "Median latency (ms) by agents per request:", "",
              "| users | " + " | ".join(f"{n} agents" for n in range(1, 9)) + " |", "|---:" * 9 + "|"]
    for lv in res["levels"]:
        cells = [str(lv["p50_ms_by_agents"].get(n, "-")) for n in range(1, 9)]
        lines.append(f"| {lv['users']} | " + " | ".join(cells) + " |")
    lines += ["", f"The raw numbers and the load average after each level are in `{Path(res['out']).name}.json`; "
              "locust's own CSV files and the server log were left in the run's temporary folder.", ""]
    return "\n".join(lines)


def error_kinds(lv: dict) -> str:
    kinds = ", ".join(f"{kind} x{count}" for kind, count in lv["errors_by_kind"].items())
    return f"{lv['users']} user{'s' if lv['users'] > 1 else ''}: {kinds or 'none'}"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--users", type=int, nargs="+", default=[1, 8, 32], help="concurrent users per level")
    p.add_argument("--duration", type=int, default=60, help="seconds per level (default 60)")
    p.add_argument("--wait-s", type=float, default=0.0, help="pause between a user's requests (default 0)")
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="writes OUT.md and OUT.json")
    args = p.parse_args(argv)
    if not all(0 < u <= MAX_USERS for u in args.users) or not 0 < args.duration <= MAX_DURATION_S:
        p.error(f"users must be in 1..{MAX_USERS} and --duration in 1..{MAX_DURATION_S}")
    if args.wait_s < 0:
        p.error("--wait-s must be >= 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="reachcast-load-"))
    print(f"locust and server logs in {work}", flush=True)
    result = run(args, work)
    result["out"] = str(args.out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    args.out.with_suffix(".md").write_text(markdown(result), encoding="utf-8")
    print(f"wrote {args.out.with_suffix('.md')} and {args.out.with_suffix('.json')}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
