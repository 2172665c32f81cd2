"""``reachcast-client forecast --url URL --input FILE [--out FILE]`` and
``reachcast-client replay --url URL --input FILE [--fps F] [--speed X] [--out forecasts.jsonl]``.

FILE is a recording (``clients.recording``): rows ``frame,id,x,y[,type]`` (a header line is optional; commas or
whitespace separate the fields, so TrajNet and the ETH/UCY text files work too), or a CSV whose header names a
``timestamp`` column in seconds (VRU's ``,timestamp,x,y``: one person a file); for ``forecast`` it may also be JSON:
a forecast request body or a list of agents. ``forecast`` sends the pedestrians present in the recording's last
frame (their tracks up to it; those with less than min_history points are left out, with a note). With ``--fps``
or ``--frame-dt``, or in a timestamped file, the rows carry timestamps and the service resamples them to the
model's dt; otherwise each agent's rows are taken as consecutive points dt apart. ``replay`` streams the whole
recording through /v1/stream (see ``clients.replay``), at ``--fps`` (a timestamped file needs none).

Both take the forecast options ``--num-samples``, ``--num-tokens``, ``--guidance-scale``, ``--engine`` (what
draws the samples: ``policy``, ``set``, ... as ``GET /v1/model`` lists them) and ``--seed``; one left out is
the service's default. ``replay`` sends them in its stream's hello, so they hold for every forecast.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from clients.client import ApiError, ForecastOptions, ReachcastClient
from clients.recording import frames, last_frame_tracks, read_recording, tracks

DEFAULT_URL = "http://127.0.0.1:8000"


def read_csv(text: str, frame_dt: float | None, *, last_frame: bool = False,
             default_id: str = "1") -> list[dict[str, Any]]:
    """Agents (oldest point first) from a recording's rows, in order of first appearance; with ``last_frame``,
    only those present in the file's last frame, each up to that frame. Timestamps are sent for a timestamped
    file, or with ``frame_dt`` (seconds per frame number); ``default_id`` names a file without an id column."""
    recording = read_recording(text, default_id)
    rows, frame_dt = recording.rows, 1.0 if recording.seconds else frame_dt
    chosen = last_frame_tracks(rows) if last_frame else tracks(rows)
    agents = []
    for agent_id, points in chosen.items():
        agent: dict[str, Any] = {"id": agent_id, "history": [[r.x, r.y] for r in points]}
        if frame_dt is not None:
            agent["timestamps"] = [r.frame * frame_dt for r in points]
        agents.append(agent)
    return agents


def is_json_input(path: Path, text: str | None = None) -> bool:
    text = path.read_text(encoding="utf-8") if text is None else text
    return path.suffix.lower() == ".json" or text.lstrip().startswith(("{", "["))


def read_input(path: Path, frame_dt: float | None) -> dict[str, Any]:
    """A forecast request body from a JSON file, or from a recording: the pedestrians of its last frame."""
    text = path.read_text(encoding="utf-8")
    if is_json_input(path, text):
        data = json.loads(text)
        return data if isinstance(data, dict) else {"agents": data}
    return {"agents": read_csv(text, frame_dt, last_frame=True, default_id=path.stem)}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=DEFAULT_URL, help=f"service base URL (default: {DEFAULT_URL}, `make serve`)")
    p.add_argument("--input", required=True, type=Path,
                   help="recording: CSV frame,id,x,y[,type], a TrajNet or ETH/UCY .txt (frame id x y), or a CSV "
                   "with a timestamp column (seconds) (required)")
    p.add_argument("--api-key", default=os.environ.get("REACHCAST_API_KEY"),
                   help="bearer key (default: $REACHCAST_API_KEY; none when unset)")
    # Unset request options are left out of the body, so the service's defaults apply (GET /v1/model).
    p.add_argument("--num-samples", type=int, help="samples per agent (default: the service's, 20)")
    p.add_argument("--num-tokens", type=int, help="forecast length in tokens (default: the model's default_tokens)")
    p.add_argument("--guidance-scale", type=float,
                   help="reachability guidance; 0 is off (default: the model's default_guidance_scale)")
    p.add_argument("--engine", help="what draws the samples: one of the model's engines (GET /v1/model), such as "
                   "policy (can be guided) or set (default: the model's default_engine, or a guidable engine "
                   "when --guidance-scale is above 0)")
    p.add_argument("--seed", type=int, help="same seed, same answer (default: a random seed, reported back)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reachcast-client", description="Client of the reachcast API")
    sub = parser.add_subparsers(dest="command", required=True)
    fc = sub.add_parser("forecast", help="forecast the pedestrians of a file's last frame",
                        description="Forecast the pedestrians present in the last frame of a recording (their "
                                    "tracks up to it), or the agents of a JSON request body.")
    _common(fc)
    fc.add_argument("--out", type=Path, help="write the JSON response here (default: stdout)")
    fc.add_argument("--frame-dt", type=float,
                    help="seconds per CSV frame unit: send timestamps (default: none; rows are dt apart)")
    fc.add_argument("--fps", type=float, help="frames per second of the frame numbers: --frame-dt 1/FPS")
    fc.add_argument("--timeout", type=float, default=60.0, help="seconds per HTTP attempt (default: 60)")
    fc.set_defaults(func=run_forecast)
    rp = sub.add_parser("replay", help="replay a recording through /v1/stream in real time",
                        description="Stream a recording frame by frame (frame number / fps seconds, any rate) "
                                    "and write each forecast as a JSON line; prints live tick latency and "
                                    "skipped frames.")
    _common(rp)
    rp.add_argument("--fps", type=float, help="frames per second of the recording's frame numbers (ETH/UCY: 25, "
                    "its frame numbers step by 10 every 0.4 s; CITR 29.97); required unless the file is timestamped")
    rp.add_argument("--speed", type=float, default=1.0, help="times real time (default 1)")
    rp.add_argument("--out", type=Path, help="forecasts as JSON lines (default: none kept)")
    rp.add_argument("--track-timeout", type=float,
                    help="seconds unseen before a track is dropped (default: the service's, 2.0)")
    rp.set_defaults(func=run_replay)
    return parser


def _options(args: argparse.Namespace) -> dict[str, Any]:
    """The forecast options given on the command line (``ForecastOptions`` names); the rest stay the service's."""
    given = {f.name: getattr(args, f.name, None) for f in fields(ForecastOptions)}
    return {name: value for name, value in given.items() if value is not None}


def _print_problem(exc: ApiError) -> None:
    if not exc.errors:
        print(f"reachcast-client: {exc}", file=sys.stderr)
        return
    print(f"reachcast-client: HTTP {exc.status}: the request was refused:", file=sys.stderr)
    for err in exc.errors:
        print(f"  {'.'.join(str(p) for p in err.get('loc', []))}: {err.get('msg')}", file=sys.stderr)


def forecastable(agents: list[dict[str, Any]], info: dict[str, Any]) -> list[dict[str, Any]]:
    """The agents with enough history for the model (by their timestamps' span where they have them), at most
    limits.max_agents; says what it left out."""
    need, dt = int(info["min_history"]), float(info["dt"])

    def enough(agent: dict[str, Any]) -> bool:
        if "timestamps" not in agent:
            return len(agent["history"]) >= need
        times = agent["timestamps"]
        return times[-1] - times[0] >= (need - 1) * dt - 1e-9

    kept = [a for a in agents if enough(a)]
    if len(kept) < len(agents):
        print(f"reachcast-client: left out {len(agents) - len(kept)} pedestrian(s) of the last frame with less "
              f"than min_history={need} points of history", file=sys.stderr)
    limit = int(info["limits"]["max_agents"])
    if len(kept) > limit:
        print(f"reachcast-client: the last frame has {len(kept)} pedestrians; forecasting the first "
              f"max_agents={limit}", file=sys.stderr)
    return kept[:limit]


def run_forecast(args: argparse.Namespace) -> int:
    if args.fps is not None and (args.frame_dt is not None or not args.fps > 0):
        print("reachcast-client: --fps must be > 0, and not given with --frame-dt", file=sys.stderr)
        return 2
    frame_dt = args.frame_dt if args.fps is None else 1.0 / args.fps
    try:
        body = {**read_input(args.input, frame_dt), **_options(args)}
    except (OSError, ValueError) as exc:
        print(f"reachcast-client: cannot read {args.input}: {exc}", file=sys.stderr)
        return 2
    with ReachcastClient(args.url, api_key=args.api_key, timeout_s=args.timeout) as client:
        try:
            if not is_json_input(args.input):
                body["agents"] = forecastable(body["agents"], client.model())
                if not body["agents"]:
                    print("reachcast-client: no pedestrian of the last frame has enough history", file=sys.stderr)
                    return 1
            answer = client.request("POST", "/v1/forecast", body)
        except ApiError as exc:
            _print_problem(exc)
            return 1
    text = json.dumps(answer)
    if args.out is None:
        sys.stdout.write(text + "\n")
    else:
        args.out.write_text(text + "\n", encoding="utf-8")
    return 0


def run_replay(args: argparse.Namespace) -> int:
    from clients.replay import replay  # imported here: the forecast command needs no websockets
    from clients.stream import StreamClosed, StreamError

    try:
        recording = read_recording(args.input.read_text(encoding="utf-8"), args.input.stem)
    except (OSError, ValueError) as exc:
        print(f"reachcast-client: cannot read {args.input}: {exc}", file=sys.stderr)
        return 2
    fps = 1.0 if recording.seconds else args.fps  # a timestamp is its own second
    if fps is None:
        print(f"reachcast-client: {args.input} numbers its frames: give their rate with --fps", file=sys.stderr)
        return 2
    if fps <= 0 or args.speed <= 0:
        print("reachcast-client: --fps and --speed must be > 0", file=sys.stderr)
        return 2
    options = {**_options(args), "track_timeout_s": args.track_timeout}
    out = None if args.out is None else args.out.open("w", encoding="utf-8")
    try:
        stats = asyncio.run(replay(args.url, frames(recording.rows), fps=fps, speed=args.speed, out=out,
                                   api_key=args.api_key, **options))
    except (StreamError, StreamClosed) as exc:
        print(f"reachcast-client: {exc}", file=sys.stderr)
        return 1
    finally:
        if out is not None:
            out.close()
    print(json.dumps(stats.summary()))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except Exception as exc:  # noqa: BLE001 - a network failure is a message, not a traceback
        print(f"reachcast-client: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
