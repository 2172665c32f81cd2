#!/usr/bin/env bash
# Soak test: serve a checkpoint on 127.0.0.1, drive bounded mixed load for DURATION seconds with a few
# concurrent clients (plus a burst beyond the queue every BURST_EVERY seconds, so 503s are exercised, and
# 3% of requests abandoned by their client after 20 ms, so the drop path is exercised),
# sample the server's RSS every 10 s into a CSV, and print requests served, answers by status, and RSS
# at start / after warm-up / at the end with the growth after warm-up.
#
#   scripts/soak.sh                        # 600 s on model/weights/default, else on a tiny checkpoint built now
#   DURATION=60 CONCURRENCY=2 scripts/soak.sh
#   env: DURATION (600), CONCURRENCY (4), PORT (18090), CHECKPOINT, PYTHON, CSV (scripts/results/soak_rss.csv),
#        WARMUP (60 s, RSS growth is measured from there), MAX_QUEUE (8), BURST (24), BURST_EVERY (30 s),
#        MAX_GROWTH_PCT (10)
# Exit status: 0 when only 200, the deliberate 422s and 503s under the bursts came back, and RSS grew
# less than MAX_GROWTH_PCT after warm-up; 1 otherwise.
set -euo pipefail
cd "$(dirname "$0")/.."
DURATION=${DURATION:-600}
CONCURRENCY=${CONCURRENCY:-4}
PORT=${PORT:-18090}
CSV=${CSV:-scripts/results/soak_rss.csv}
WARMUP=${WARMUP:-60}
MAX_QUEUE=${MAX_QUEUE:-8}
BURST=${BURST:-24}
BURST_EVERY=${BURST_EVERY:-30}
MAX_GROWTH_PCT=${MAX_GROWTH_PCT:-10}
if [ -z "${PYTHON:-}" ]; then
  if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=$(command -v python3); fi
fi
WORK=$(mktemp -d)
SERVER_PID=""
log() { printf '[soak %s] %s\n' "$(date +%T)" "$*" >&2; }

cleanup() {
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID" 2>/dev/null || true
    for _ in $(seq 100); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$SERVER_PID" 2>/dev/null || true
  fi
  rm -rf "$WORK"
}
trap cleanup EXIT

if [ -z "${CHECKPOINT:-}" ]; then
  if [ -f model/weights/default/manifest.json ]; then
    CHECKPOINT=model/weights/default
  else
    log "model/weights/default is not there: building a tiny checkpoint (~20 s)"
    CHECKPOINT="$WORK/tiny"
    OMP_NUM_THREADS=1 "$PYTHON" -c "import sys; from model.train import build_tiny_checkpoint; \
build_tiny_checkpoint(sys.argv[1], seed=0)" "$CHECKPOINT" >/dev/null
  fi
fi
log "checkpoint $CHECKPOINT, $DURATION s, $CONCURRENCY clients, queue $MAX_QUEUE, burst $BURST every ${BURST_EVERY}s"

REACHCAST_MAX_QUEUE=$MAX_QUEUE OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} PYTHONUNBUFFERED=1 \
  "$PYTHON" -m service.cli serve --checkpoint "$CHECKPOINT" --host 127.0.0.1 --port "$PORT" \
  --log-level warning >"$WORK/server.log" 2>&1 &
SERVER_PID=$!

mkdir -p "$(dirname "$CSV")"
set +e
"$PYTHON" - "$SERVER_PID" "http://127.0.0.1:$PORT" "$DURATION" "$CONCURRENCY" "$CSV" "$WARMUP" \
  "$BURST" "$BURST_EVERY" "$MAX_GROWTH_PCT" <<'PY'
import asyncio, collections, csv, json, os, random, sys, time

import httpx

from tests.serve_process import proc_status, wait_ready  # the repository root is the working directory

pid, url = int(sys.argv[1]), sys.argv[2]
duration, clients, csv_path, warmup = float(sys.argv[3]), int(sys.argv[4]), sys.argv[5], float(sys.argv[6])
burst, burst_every, max_growth = int(sys.argv[7]), float(sys.argv[8]), float(sys.argv[9])
MAX_REQUESTS = 2_000_000  # a count bound on top of the time bound
counts = collections.Counter()  # (kind, status) -> n; status "transport" for a failed connection
overload = {"bursting": False}  # a 503 is expected only while a burst fills the queue


def rss_kb() -> int:
    return proc_status(pid)["VmRSS"]


def forecast(rng: random.Random) -> dict:
    n = rng.randint(1, 8)
    agents = [{"id": str(i), "history": [[0.4 * t + i, 0.1 * t * rng.random()] for t in range(8)]} for i in range(n)]
    return {"agents": agents, "num_samples": rng.choice([4, 8, 20]), "seed": rng.randrange(2**31)}


def bad(rng: random.Random) -> dict:  # a deliberate client mistake: must be a 422, never a 5xx
    return rng.choice([{"agents": []}, {"agents": [{"id": "a", "history": [[0, 0]]}]},
                       {"agents": [{"id": "a", "history": [[0, 0], [1, 1]]}], "num_samples": 0}])


async def one(client: httpx.AsyncClient, kind: str, body: dict) -> None:
    try:
        r = await client.post("/v1/forecast", json=body)
        status = r.status_code
    except httpx.HTTPError:
        status = "transport"
    if status == 503:  # overload: must come with Retry-After, and only while a burst is on
        ok = "retry-after" in r.headers and overload["bursting"]
        status = "503 (overload)" if ok else "503 (no burst or no Retry-After)"
    counts[(kind, status)] += 1


async def abandon(client: httpx.AsyncClient, body: dict) -> None:
    # The client gives up after 20 ms (httpx closes that connection): the server must drop it, not fail.
    try:
        await asyncio.wait_for(client.post("/v1/forecast", json=body), 0.02)
        counts[("abandon", "answered in time")] += 1
    except (TimeoutError, asyncio.TimeoutError):
        counts[("abandon", "abandoned")] += 1
    except httpx.HTTPError:
        counts[("abandon", "transport")] += 1


async def worker(seed: int, client: httpx.AsyncClient, deadline: float) -> None:
    rng = random.Random(seed)
    while time.monotonic() < deadline and sum(counts.values()) < MAX_REQUESTS:
        draw = rng.random()
        if draw < 0.05:
            await one(client, "bad", bad(rng))
        elif draw < 0.08:
            await abandon(client, forecast(rng))
        else:
            await one(client, "load", forecast(rng))


async def bursts(client: httpx.AsyncClient, deadline: float) -> None:
    rng = random.Random(99)
    while time.monotonic() + burst_every < deadline:
        await asyncio.sleep(burst_every)
        overload["bursting"] = True
        await asyncio.gather(*(one(client, "burst", forecast(rng)) for _ in range(burst)))
        await asyncio.sleep(1.0)  # answers to requests queued during the burst may still be 503s
        overload["bursting"] = False


async def sampler(writer, started: float, deadline: float, samples: list) -> None:
    while True:
        now = time.monotonic()
        samples.append((now - started, rss_kb()))
        writer.writerow([f"{now - started:.1f}", samples[-1][1], sum(counts.values()),
                         sum(n for (k, s), n in counts.items() if s != 200)])
        if now >= deadline:
            return
        await asyncio.sleep(min(10.0, max(deadline - now, 0.0)))


async def main() -> list:
    try:
        wait_ready(url, 300.0, lambda: os.path.exists(f"/proc/{pid}"), "the server exited")
    except (RuntimeError, TimeoutError) as exc:
        sys.exit(str(exc))
    limits = httpx.Limits(max_connections=clients + burst + 4)
    samples: list = []
    with open(csv_path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["t_s", "rss_kb", "requests", "non_200"])
        async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
            started = time.monotonic()
            deadline = started + duration
            tasks = [worker(i, client, deadline) for i in range(clients)]
            await asyncio.gather(sampler(writer, started, deadline, samples), bursts(client, deadline), *tasks)
    return samples


def cancelled_total() -> dict:
    text = httpx.get(url + "/metrics", timeout=10).text
    return {line.split('"')[1]: float(line.split()[-1]) for line in text.splitlines()
            if line.startswith("reachcast_cancelled_total{")}


samples = asyncio.run(main())
cancelled = cancelled_total()
start_kb = samples[0][1]
after_warmup = next((kb for t, kb in samples if t >= warmup), samples[-1][1])
end_kb = samples[-1][1]
growth = 100.0 * (end_kb - after_warmup) / after_warmup
by_status = collections.Counter()
for (kind, status), n in counts.items():
    by_status[f"{kind} {status}"] += n
expected = {"load 200", "burst 200", "burst 503 (overload)", "load 503 (overload)", "bad 422",
            "abandon abandoned", "abandon answered in time"}
unexpected = {k: n for k, n in by_status.items() if k not in expected}
served = sum(n for (kind, status), n in counts.items() if status == 200)
print(f"requests sent: {sum(counts.values())}, served (200): {served}")
print("answers by kind and status: " + ", ".join(f"{k}: {n}" for k, n in sorted(by_status.items())))
print("dropped uncomputed (reachcast_cancelled_total): " + ", ".join(f"{k}: {v:.0f}" for k, v in cancelled.items()))
print(f"RSS: start {start_kb / 1024:.1f} MB, after warm-up ({warmup:g} s) {after_warmup / 1024:.1f} MB, "
      f"end {end_kb / 1024:.1f} MB, growth after warm-up {growth:+.2f}% (limit {max_growth:g}%)")
print("summary " + json.dumps({"requests": sum(counts.values()), "served": served, "by_status": by_status,
                               "rss_start_kb": start_kb, "rss_warm_kb": after_warmup, "rss_end_kb": end_kb,
                               "growth_pct": round(growth, 3), "unexpected": unexpected, "cancelled": cancelled}))
ok = not unexpected and growth < max_growth
print("soak: OK" if ok else f"soak: FAILED (unexpected answers {unexpected}, growth {growth:+.2f}%)")
sys.exit(0 if ok else 1)
PY
rc=$?
set -e
if grep -q "Traceback\|ERROR" "$WORK/server.log"; then
  log "the server logged errors:"; tail -40 "$WORK/server.log" >&2; rc=1
fi
log "RSS samples in $CSV"
exit $rc
