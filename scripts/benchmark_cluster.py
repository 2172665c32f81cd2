"""Ray Serve against the plain server on this machine, and a scaling model for more machines.

Runs, one after another, on 127.0.0.1 with the same checkpoint: ``reachcast serve`` (one process, torch's
default threads), ``reachcast serve-ray --replicas 1 --threads-per-replica 2`` and ``--replicas 2
--threads-per-replica 1`` (a local Ray cluster of 2 CPUs). Each gets the load test's locust users
(scripts/locustfile.py via ``load_test.run_level``: scenes of 1-8 agents, 20 samples) at each ``--users``
level for ``--duration`` seconds; throughput, p50, p99 and the resident memory of every process of the
server (for Ray: driver, GCS, raylet, controller, proxy, replicas) are recorded. Writes ``<out>.md`` and
``<out>.json`` (default scripts/results/cluster). Each round runs the three setups in another order (the
machine's load drifts); the scaling model takes medians over the rounds. About rounds x 3 x (start-up +
levels x (duration + 10)) seconds.

    python scripts/benchmark_cluster.py [--users 1 16] [--duration 30] [--rounds 2] [--checkpoint DIR]
                                        [--machine-cores 16]
"""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path

from load_test import run_level
from provenance import checkpoint as provenance
from provenance import machine

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests/ holds the server harness the benchmarks share with the tests
from tests.cluster.ray_process import RayServeProcess, marked_pids, replica_pids  # noqa: E402
from tests.serve_process import ServeProcess, proc_status  # noqa: E402

DEFAULT_OUT = REPO / "scripts" / "results" / "cluster"
SETUPS = (("plain server", None, None), ("Ray 1 replica x 2 threads", 1, 2), ("Ray 2 replicas x 1 thread", 2, 1))


def rss_mib(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            total += proc_status(pid)["VmRSS"]
        except (OSError, KeyError):
            pass
    return round(total / 1024, 1)


def run_setup(name: str, replicas: int | None, threads: int | None, args: argparse.Namespace, work: Path) -> dict:
    out: dict = {"setup": name, "replicas": replicas, "threads_per_replica": threads, "levels": []}
    t0 = time.monotonic()
    if replicas is None:
        server = ServeProcess(args.checkpoint, work, log_level="warning")
        all_pids = replica = lambda: [server.pid]  # noqa: E731
    else:
        server = RayServeProcess(["--checkpoint", str(args.checkpoint), "--replicas", str(replicas),
                                  "--threads-per-replica", str(threads), "--num-cpus", "2"], work)
        all_pids, replica = (lambda: marked_pids(server.marker)), (lambda: replica_pids(server.marker))
    try:
        server.wait_ready(240)
        out["ready_after_s"] = round(time.monotonic() - t0, 1)
        out["rss_ready_mib"], out["rss_replicas_ready_mib"] = rss_mib(all_pids()), rss_mib(replica())
        for users in args.users:
            level = run_level(server.url, users, args.duration, args.wait_s, work)
            level.update(rss_mib=rss_mib(all_pids()), rss_replicas_mib=rss_mib(replica()))
            out["levels"].append(level)
            print(f"{name}, {users} users: {level['requests_per_s']} req/s, {level['agent_forecasts_per_s']} "
                  f"agent-forecasts/s, p50/p99 {level['p50_ms']}/{level['p99_ms']} ms, {level['errors']} errors, "
                  f"RSS {level['rss_mib']} MiB", flush=True)
    finally:
        out["exit_code"] = server.terminate() if replicas is None else server.stop()
    return out


def median_level(results: list[dict], setup: str, users: int, key: str) -> float:
    """The median over the rounds of one setup's ``key`` at one user level."""
    values = [lv[key] for r in results if r["setup"] == setup for lv in r["levels"] if lv["users"] == users]
    return float(statistics.median(values))


def scaling(results: list[dict], cores: int) -> dict:
    """Per-replica capacity from the 2 x 1 runs at the highest level, Ray's overhead from the 1-user p50s
    (medians over the rounds)."""
    users = sorted({lv["users"] for r in results for lv in r["levels"]})
    low, top = users[0], users[-1]
    per_replica = median_level(results, "Ray 2 replicas x 1 thread", top, "agent_forecasts_per_s") / 2
    overhead_ms = round(median_level(results, "Ray 1 replica x 2 threads", low, "p50_ms")
                        - median_level(results, "plain server", low, "p50_ms"), 1)
    replicas_per_machine = cores - 1  # one core left to the node's proxy, raylet and the OS
    table = {m: round(m * replicas_per_machine * per_replica) for m in (1, 4, 16, 64)}
    return {"per_replica_agent_forecasts_per_s": round(per_replica, 1), "ray_overhead_ms_per_request": overhead_ms,
            "machine_cores": cores, "replicas_per_machine": replicas_per_machine,
            "expected_agent_forecasts_per_s": table}


def markdown(res: dict) -> str:
    m, sc = res["machine"], res["scaling"]
    lines = [f"# Ray Serve vs the plain server ({res['date']})", "",
             f"Machine: {m['description']} ({m['cpu']}; Python {m['python']}; load average "
             f"{m['load_average_at_start'][0]} at the start). **The machine was shared with other engineers' "
             "test runs while this ran: the absolute numbers are low and noisy; compare the ratios within this "
             "run.** Locust runs on the same 2 cores as the servers.", "",
             f"Commit `{res['commit']}`, checkpoint `{res['checkpoint']}` (weights sha256 `{res['weights_sha256']}`).",
             "", "Command:", "", f"    {res['command']}", "",
             "Load: scripts/locustfile.py (scenes of 1-8 agents, mean 3.3, 20 samples each, the default horizon),"
             f" closed loop, {res['duration_s']} s per level. RSS: every process of the server (for Ray: driver, "
             "GCS, raylet, dashboard agent, Serve controller, proxy and replicas), then the replicas alone, MiB.", "",
             "| round | setup | users | req/s | agent-forecasts/s | p50 ms | p99 ms | errors | RSS all | "
             "RSS replicas |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sorted(res["setups"], key=lambda r: (r["round"], [s[0] for s in SETUPS].index(r["setup"]))):
        for lv in r["levels"]:
            cells = (r["round"], r["setup"], lv["users"], lv["requests_per_s"], lv["agent_forecasts_per_s"],
                     lv["p50_ms"], lv["p99_ms"], lv["errors"], lv["rss_mib"], lv["rss_replicas_mib"])
            lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    table = " | ".join(f"{v:,}" for v in sc["expected_agent_forecasts_per_s"].values())
    lines += ["", "## Scaling model", "",
              f"- Per-replica capacity: {sc['per_replica_agent_forecasts_per_s']} agent-forecasts/s (the 2 x 1 "
              "setup at its highest level, median over the rounds, divided by 2; one torch thread per replica).",
              f"- Ray's overhead per request: {sc['ray_overhead_ms_per_request']:.1f} ms (p50 at 1 user, Ray 1 x 2 "
              "minus the plain server, medians over the rounds: the proxy hop, and the request and answer passing "
              "through Ray).",
              f"- Machines of {sc['machine_cores']} cores like this one's, {sc['replicas_per_machine']} replicas of "
              "one thread each (a core left to the node's proxy and raylet), the head node on its own:", "",
              "| machines | 1 | 4 | 16 | 64 |", "|---|---:|---:|---:|---:|",
              f"| expected agent-forecasts/s | {table} |", "",
              "Assumptions: throughput adds up per replica (a replica shares nothing with another: its own model "
              "and batcher; Ray's proxies run on every node, so the proxy is not one bottleneck; clients spread "
              "over the nodes' proxies through a load balancer); the per-core speed of this machine; the same "
              "request mix; the load generator elsewhere (here it took CPU from the servers, so the measured "
              "capacity is a lower bound); the network adds no more than Ray's measured hop. Not modelled: the "
              "head node's control plane limits (Serve's controller handles thousands of replicas), cross-node "
              "latency, and autoscaling's ramp-up time.", ""]
    return "\n".join(lines)


def _shown(path: Path) -> str:
    """A path inside the repository relative to it (results name no one's home folder)."""
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--users", type=int, nargs="+", default=[1, 16])
    p.add_argument("--duration", type=int, default=30)
    p.add_argument("--wait-s", type=float, default=0.0, help=argparse.SUPPRESS)  # as scripts/load_test.py
    p.add_argument("--checkpoint", type=Path, default=REPO / "model" / "weights" / "default")
    p.add_argument("--machine-cores", type=int, default=16, help="cores per machine in the scaling model")
    p.add_argument("--rounds", type=int, default=2, help="runs of the three setups, each round in another order")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    res = {"date": datetime.datetime.now().astimezone().isoformat(timespec="minutes"),
           **provenance(args.checkpoint),
           "command": "python scripts/benchmark_cluster.py " + shlex.join(sys.argv[1:]),
           "machine": machine(), "checkpoint": _shown(args.checkpoint),
           "duration_s": args.duration, "setups": []}
    with tempfile.TemporaryDirectory(prefix="reachcast-cluster-bench-") as tmp:
        for k in range(args.rounds):  # each round in another order: the machine's load drifts over a run
            for name, replicas, threads in SETUPS[k % 3:] + SETUPS[:k % 3]:
                res["setups"].append({"round": k + 1, **run_setup(name, replicas, threads, args, Path(tmp))})
    res["scaling"] = scaling(res["setups"], args.machine_cores)
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(markdown(res))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
