"""Replay of a tracker recording through ``/v1/stream`` at its own pace (``speed`` times real time).

A sender puts each frame on the wire at its time (frame number / fps, divided by ``speed``), while a receiver
writes each forecast as one JSON line and measures its tick latency: from sending a frame to receiving its
forecast, as the robot would see it. Frames the server skipped (a newer one arrived while the model was busy)
are counted from the forecasts' ``skipped`` field.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TextIO

import numpy as np

from clients.stream import ReachcastStream, StreamError, StreamForecast

DRAIN_TIMEOUT_S = 30.0  # after the last frame, wait at most this long for its forecast
Frames = Sequence[tuple[float, dict[str, tuple[float, float]]]]


@dataclass
class ReplayStats:
    frames: int = 0
    forecasts: int = 0
    skipped: int = 0
    errors: int = 0
    latencies_ms: list[float] = field(default_factory=list)

    def percentile(self, q: float) -> float | None:
        return float(np.percentile(self.latencies_ms, q)) if self.latencies_ms else None

    def summary(self) -> dict[str, Any]:
        return {"frames": self.frames, "forecasts": self.forecasts, "skipped": self.skipped, "errors": self.errors,
                "tick_ms_p50": self.percentile(50), "tick_ms_p99": self.percentile(99),
                "tick_ms_max": max(self.latencies_ms) if self.latencies_ms else None}

    def line(self, total: int) -> str:
        p50, p99 = self.percentile(50), self.percentile(99)
        last = self.latencies_ms[-1] if self.latencies_ms else None
        fmt = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
        return (f"frames {self.frames}/{total}  forecasts {self.forecasts}  skipped {self.skipped}  "
                f"errors {self.errors}  tick ms: last {fmt(last)} p50 {fmt(p50)} p99 {fmt(p99)}")


class _Progress:
    """A live status line on a terminal (rewritten in place), one line every few seconds otherwise."""

    def __init__(self, out: TextIO | None, total: int) -> None:
        self.out, self.total = out, total
        self.tty = bool(out is not None and out.isatty())
        self.every_s = 0.25 if self.tty else 5.0
        self.next_at = 0.0

    def show(self, stats: ReplayStats, final: bool = False) -> None:
        now = time.monotonic()
        if self.out is None or (now < self.next_at and not final):
            return
        self.next_at = now + self.every_s
        self.out.write(("\r" if self.tty else "") + stats.line(self.total) + ("\n" if final or not self.tty else ""))
        self.out.flush()


async def replay(base_url: str, frames: Frames, *, fps: float, speed: float = 1.0, out: TextIO | None = None,
                 progress: TextIO | None | Literal["stderr"] = "stderr", api_key: str | None = None,
                 **options: Any) -> ReplayStats:
    """Stream ``frames`` (frame number, {id: (x, y)}) and collect the forecasts; see the module doc.

    ``progress``: where the live status line goes ("stderr": the ``sys.stderr`` of the moment; None: nowhere).
    ``options``: the session's hello (``clients.stream.ReachcastStream``: the forecast options, engine included,
    and ``track_timeout_s``).
    """
    stats = ReplayStats()
    sent_at: dict[float, float] = {}
    # sys.stderr is looked up now, not when the module was imported: it may have been replaced since.
    bar = _Progress(sys.stderr if progress == "stderr" else progress, len(frames))
    last_t = frames[-1][0] / fps if frames else None
    async with ReachcastStream(base_url, api_key=api_key, **options) as stream:
        receiver = asyncio.create_task(_receive(stream, stats, sent_at, last_t, out, bar))
        try:
            await _send(stream, frames, fps, speed, stats, sent_at, bar)
            await asyncio.wait_for(asyncio.shield(receiver), DRAIN_TIMEOUT_S)
        except TimeoutError:
            pass  # the summary says how many forecasts came back
        finally:
            receiver.cancel()
            await asyncio.gather(receiver, return_exceptions=True)
    bar.show(stats, final=True)
    return stats


async def _send(stream: ReachcastStream, frames: Frames, fps: float, speed: float, stats: ReplayStats,
                sent_at: dict[float, float], bar: _Progress) -> None:
    if not frames:
        return
    t0, start = frames[0][0] / fps, time.perf_counter()
    for number, agents in frames:
        t = number / fps
        delay = start + (t - t0) / speed - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        sent_at[t] = time.perf_counter()
        await stream.send(t, agents)
        stats.frames += 1
        bar.show(stats)


async def _receive(stream: ReachcastStream, stats: ReplayStats, sent_at: dict[float, float],
                   last_t: float | None, out: TextIO | None, bar: _Progress) -> None:
    while True:
        try:
            forecast = await stream.recv()
        except StreamError as exc:
            stats.errors += 1
            print(f"\n{exc}", file=sys.stderr)
            if exc.t is not None and exc.t == last_t:
                return
            continue
        _record(forecast, stats, sent_at, out)
        bar.show(stats)
        if forecast.t == last_t:
            return


def _record(forecast: StreamForecast, stats: ReplayStats, sent_at: dict[float, float], out: TextIO | None) -> None:
    now = time.perf_counter()
    sent = sent_at.pop(forecast.t, None)
    for t in [t for t in sent_at if t < forecast.t]:
        del sent_at[t]  # frames the server skipped
    latency = None if sent is None else (now - sent) * 1000.0
    stats.forecasts += 1
    stats.skipped += forecast.skipped
    if latency is not None:
        stats.latencies_ms.append(latency)
    if out is not None:
        out.write(json.dumps({**forecast.raw, "client_tick_ms": latency}) + "\n")
