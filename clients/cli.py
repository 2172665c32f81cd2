"""``reachcast-client forecast --url URL --input FILE [--out FILE]``.

FILE is either CSV rows ``frame,id,x,y`` (a header line is optional; commas or whitespace separate the
fields, so the ETH/UCY text files work too) or JSON: a forecast request body or a list of agents.
With ``--frame-dt`` the frames become timestamps and the service resamples them to the model's dt;
without it, each agent's rows are taken as consecutive points dt apart.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from clients.client import ApiError, ReachcastClient


def read_csv(text: str, frame_dt: float | None) -> list[dict[str, Any]]:
    """Agents (oldest point first) from ``frame,id,x,y`` rows, in order of first appearance."""
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        fields = line.replace(",", " ").split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 4:
            raise ValueError(f"line {lineno}: expected 4 fields frame,id,x,y, got {len(fields)}")
        try:
            frame, x, y = float(fields[0]), float(fields[2]), float(fields[3])
        except ValueError:
            if lineno == 1:
                continue  # the header line
            raise ValueError(f"line {lineno}: frame, x and y must be numbers") from None
        agent_id = fields[1].removesuffix(".0")  # ETH/UCY writes ids as floats
        rows.setdefault(agent_id, []).append((frame, x, y))
    agents = []
    for agent_id, points in rows.items():
        points.sort()
        agent: dict[str, Any] = {"id": agent_id, "history": [[x, y] for _, x, y in points]}
        if frame_dt is not None:
            agent["timestamps"] = [f * frame_dt for f, _, _ in points]
        agents.append(agent)
    return agents


def read_input(path: Path, frame_dt: float | None) -> dict[str, Any]:
    """A forecast request body from a CSV or JSON file."""
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".json" or text.lstrip().startswith(("{", "[")):
        data = json.loads(text)
        return data if isinstance(data, dict) else {"agents": data}
    return {"agents": read_csv(text, frame_dt)}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reachcast-client", description="Client of the reachcast API")
    sub = parser.add_subparsers(dest="command", required=True)
    fc = sub.add_parser("forecast", help="forecast the agents of a file")
    fc.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    fc.add_argument("--input", required=True, type=Path, help="CSV frame,id,x,y or JSON")
    fc.add_argument("--out", type=Path, help="write the JSON response here (default: stdout)")
    fc.add_argument("--api-key", default=os.environ.get("REACHCAST_API_KEY"),
                    help="bearer key (default: $REACHCAST_API_KEY)")
    fc.add_argument("--num-samples", type=int)
    fc.add_argument("--num-tokens", type=int)
    fc.add_argument("--guidance-scale", type=float)
    fc.add_argument("--seed", type=int)
    fc.add_argument("--frame-dt", type=float, help="seconds per CSV frame unit: send timestamps")
    fc.add_argument("--timeout", type=float, default=60.0, help="seconds per HTTP attempt")
    return parser


def _options(args: argparse.Namespace) -> dict[str, Any]:
    names = ("num_samples", "num_tokens", "guidance_scale", "seed")
    return {n: getattr(args, n) for n in names if getattr(args, n) is not None}


def run_forecast(args: argparse.Namespace) -> int:
    try:
        body = {**read_input(args.input, args.frame_dt), **_options(args)}
    except (OSError, ValueError) as exc:
        print(f"reachcast-client: cannot read {args.input}: {exc}", file=sys.stderr)
        return 2
    with ReachcastClient(args.url, api_key=args.api_key, timeout_s=args.timeout) as client:
        try:
            answer = client.request("POST", "/v1/forecast", body)
        except ApiError as exc:
            print(f"reachcast-client: {exc}", file=sys.stderr)
            for err in exc.errors:
                print(f"  {'.'.join(str(p) for p in err.get('loc', []))}: {err.get('msg')}", file=sys.stderr)
            return 1
    text = json.dumps(answer)
    if args.out is None:
        sys.stdout.write(text + "\n")
    else:
        args.out.write_text(text + "\n", encoding="utf-8")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return run_forecast(args)
    except Exception as exc:  # noqa: BLE001 - a network failure is a message, not a traceback
        print(f"reachcast-client: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
