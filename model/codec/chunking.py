"""Chaining chunks: chunk frames, decoding token sequences, and open/closed-loop encoding.

Each chunk lives in its own frame: origin at the point before it, x along the heading there, and
lengths divided by ``scale = max(entry step length, scale_floor)`` so that fast and slow walkers
share codes. Decoding chains the chunks: the next frame comes from the last decoded points. The
heading keeps its previous value across steps shorter than the stationary step (see model.frames).

The numpy path (float64, a precomputed code table) is exact and batch-independent and is what
the service returns; the torch path is differentiable and feeds reachability guidance.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from model.frames import from_frame, headings, last_step_length, to_frame, wrap_angle


@dataclass(frozen=True)
class ChunkGeometry:
    chunk_steps: int
    scale_floor: float  # meters per step
    min_step: float  # meters per step below which the heading is kept


def start_frame(points: np.ndarray, geo: ChunkGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame after ``points (B, T, 2)``: origin (B, 2), heading (B,), scale (B,)."""
    origin = points[:, -1, :].copy()
    heading = headings(points, geo.min_step)[:, -1]
    scale = np.maximum(last_step_length(points), geo.scale_floor)
    return origin, heading, scale


def _advance(chunk_world: np.ndarray, heading: np.ndarray, geo: ChunkGeometry):
    """Frame after a decoded chunk (B, c, 2), keeping ``heading`` across stationary steps."""
    disp = np.diff(chunk_world, axis=1)  # (B, c, 2)
    moving = np.hypot(disp[..., 0], disp[..., 1]) >= geo.min_step
    # The heading of each row's last moving step (every step's at once: the same numbers as stepping through them),
    # or the one it came with where none moved.
    last = disp.shape[1] - 1 - np.argmax(moving[:, ::-1], axis=1)
    step = disp[np.arange(len(disp)), last]
    head = np.where(moving.any(axis=1), np.arctan2(step[:, 1], step[:, 0]), heading)
    return chunk_world[:, -1, :].copy(), head, np.maximum(last_step_length(chunk_world), geo.scale_floor)


def place_chunk(rel: np.ndarray, origin, heading, scale) -> np.ndarray:
    """Normalised chunk-frame points (B, c, 2) into the world."""
    return from_frame(rel * scale[:, None, None], origin, heading)


def start_frames(histories: list[np.ndarray], geo: ChunkGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``start_frame`` of histories of different lengths: origin (B, 2), heading (B,), scale (B,).

    Histories of one length go through ``start_frame`` together (a forecast repeats each agent's history
    once per sample, so one call per history was most of its numpy time).
    """
    uniq, inverse = unique_objects(histories)
    b = len(uniq)
    origin, heading, scale = np.empty((b, 2)), np.empty(b), np.empty(b)
    for idx in indices_by_length(uniq):
        o, hd, sc = start_frame(np.stack([uniq[i] for i in idx]), geo)
        origin[idx], heading[idx], scale[idx] = o, hd, sc
    return origin[inverse], heading[inverse], scale[inverse]


def indices_by_length(items: list) -> list[list[int]]:
    """Indices of ``items`` grouped by ``len``, so each group stacks into one array (first-seen order)."""
    groups: dict[int, list[int]] = {}
    for i, item in enumerate(items):
        groups.setdefault(len(item), []).append(i)
    return list(groups.values())


def unique_objects(items: list) -> tuple[list, np.ndarray]:
    """The distinct objects of ``items`` (by identity, first-seen order) and, per item, its index among them.

    A forecast lists each agent's history once per sample, as the same array object; per-history work
    is then done once per agent. Vectorised over the ids: a draw of 200 lists each history 200 times.
    """
    ids = np.fromiter(map(id, items), np.int64, len(items))
    _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)  # sorted by id
    order = np.argsort(first)  # the distinct objects in first-seen order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return [items[i] for i in first[order]], rank[inverse.reshape(-1)]


def decode_from(frame: tuple[np.ndarray, np.ndarray, np.ndarray], tokens: np.ndarray, table: np.ndarray,
                geo: ChunkGeometry) -> np.ndarray:
    """World-frame futures ``(B, k*c, 2)`` of tokens ``(B, k)`` starting from frames (origin, heading, scale).

    table: (codebook_size, c, 2) the decoded normalised chunk of each token.
    """
    origin, heading, scale = frame
    out = []
    for j in range(tokens.shape[1]):
        world = place_chunk(table[tokens[:, j]], origin, heading, scale)
        out.append(world)
        origin, heading, scale = _advance(np.concatenate([origin[:, None], world], 1), heading, geo)
    return np.concatenate(out, 1) if out else np.zeros((tokens.shape[0], 0, 2))


def decode_tokens(history: np.ndarray, tokens: np.ndarray, table: np.ndarray, geo: ChunkGeometry) -> np.ndarray:
    """``decode_from`` after equal-length histories ``(B, T, 2)``."""
    return decode_from(start_frame(history, geo), tokens, table, geo)


def normalise_chunk(chunk_world: np.ndarray, origin, heading, scale) -> np.ndarray:
    """World chunk (B, c, 2) into its normalised chunk frame."""
    return to_frame(chunk_world, origin, heading) / scale[:, None, None]


def encode_search(history: np.ndarray, future: np.ndarray, table: np.ndarray, geo: ChunkGeometry,
                  beam: int = 1) -> np.ndarray:
    """Closed-loop encoding by search: tokens whose decoded chain, each chunk placed in the frame left by
    the previously *decoded* chunk, is nearest (summed squared meters) to the truth. ``beam=1`` is greedy;
    a wider beam keeps the ``beam`` best partial sequences per item.

    history: (B, T, 2); future: (B, k*c, 2). Returns tokens (B, k).
    """
    c, n = geo.chunk_steps, history.shape[0]
    origin, heading, scale = start_frame(history, geo)
    item = np.arange(n)  # which item each beam row belongs to
    cost = np.zeros(n)
    seqs = np.zeros((n, 0), np.int64)
    # |target - code|^2 = |target|^2 - 2 target.code + |code|^2: one matrix product instead of a
    # (rows, codebook, c, 2) difference array (several times faster for the many rows of a forecast's draws).
    flat = torch.from_numpy(np.ascontiguousarray(table.reshape(len(table), -1)))
    code_sq = (flat ** 2).sum(1)
    neg2flat_t = (-2.0 * flat).T  # exact: a power of two scales every product and sum without rounding
    for j in range(future.shape[1] // c):
        target = normalise_chunk(future[item, j * c:(j + 1) * c], origin, heading, scale).reshape(len(item), -1)
        # The squared distances before their clamp at 0, in place: (rows, codebook) is the largest temporary of
        # a forecast's draws, and only each row's few cheapest entries go on to the costs.
        t = torch.from_numpy(target)
        sq = (t @ neg2flat_t).add_((t ** 2).sum(1)[:, None]).add_(code_sq[None]).numpy()
        rows, toks, cost = _best_per_item(sq, cost, scale ** 2, n, beam)
        item = item[rows]
        seqs = np.concatenate([seqs[rows], toks[:, None]], 1)
        world = place_chunk(table[toks], origin[rows], heading[rows], scale[rows])
        origin, heading, scale = _advance(np.concatenate([origin[rows][:, None], world], 1), heading[rows], geo)
    if seqs.shape[1] == 0:
        return np.zeros((n, 0), np.int64)
    first_of_item = np.arange(n) * (len(item) // n)  # each item's rows come cheapest first
    return seqs[first_of_item]


SMALL_SEARCH = 32_768  # (rows x codebook) cost entries at most that numpy selects from faster than torch


def _best_per_item(sq: np.ndarray, cost: np.ndarray, scale_sq: np.ndarray, n: int,
                   beam: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``beam`` cheapest (row, token) expansions of each item, and their costs.

    sq: (rows, codebook_size) squared distances in chunk units, before the clamp at 0; an expansion costs its
    row's ``cost`` (rows,) plus ``scale_sq`` (rows,) times its clamped distance, so each row's order is its
    distances' and only the ``beam`` cheapest of a row are costed. Rows are grouped by item, the same number
    per item (1 at the start, ``beam`` afterwards), which lets every step work on dense (n, rows_per_item * beam)
    arrays.
    """
    rows_per_item = sq.shape[0] // n
    width = min(beam, sq.shape[1])
    if width >= sq.shape[1]:
        top = np.tile(np.arange(sq.shape[1]), (sq.shape[0], 1))
    elif width == 1:  # the greedy search: a row's minimum, without a selection's sort
        top = sq.argmin(1)[:, None]
    elif width == 2:  # the set engine's beam: a row's minimum, then the minimum of the rest (two passes, no sort)
        rows = np.arange(sq.shape[0])
        first = sq.argmin(1)
        low = sq[rows, first]
        sq[rows, first] = np.inf
        top = np.stack([first, sq.argmin(1)], 1)
        sq[rows, first] = low
    elif sq.size > SMALL_SEARCH:  # torch's top-k: a partial selection numpy's argpartition does several times slower
        top = torch.topk(torch.from_numpy(sq), width, dim=1, largest=False, sorted=True).indices.numpy()
    else:  # below it, a torch call costs more than the selection itself
        top = np.argpartition(sq, width - 1, axis=1)[:, :width]
    chosen = np.maximum(np.take_along_axis(sq, top, 1), 0.0) * scale_sq[:, None] + cost[:, None]
    cand_cost = chosen.reshape(n, rows_per_item * width)
    keep = min(beam, cand_cost.shape[1])
    pick = np.argsort(cand_cost, axis=1, kind="stable")[:, :keep]  # (n, keep), cheapest first
    local_row, local_col = pick // width, pick % width
    rows = (np.arange(n)[:, None] * rows_per_item + local_row).reshape(-1)
    return rows, top[rows, local_col.reshape(-1)], np.take_along_axis(cand_cost, pick, 1).reshape(-1)


def encode_with(history, future, context, token_fn, table, geo: ChunkGeometry, closed_loop: bool) -> np.ndarray:
    """Encoding with the codec's encoders, open-loop (frames from the truth) or closed-loop (frames
    from the decoded chunks).

    context: (B, k*c, C) or None; token_fn maps (normalised chunks (B, c, 2), context (B, c, C) | None)
    to tokens (B,). Returns tokens (B, k).
    """
    c = geo.chunk_steps
    origin, heading, scale = start_frame(history, geo)
    tokens = []
    for j in range(future.shape[1] // c):
        truth = future[:, j * c:(j + 1) * c]
        ctx = None if context is None else context[:, j * c:(j + 1) * c]
        tok = token_fn(normalise_chunk(truth, origin, heading, scale), ctx)
        tokens.append(tok)
        placed = place_chunk(table[tok], origin, heading, scale) if closed_loop else truth
        origin, heading, scale = _advance(np.concatenate([origin[:, None], placed], 1), heading, geo)
    return np.stack(tokens, 1) if tokens else np.zeros((history.shape[0], 0), np.int64)


def decode_soft(frame: tuple[np.ndarray, np.ndarray, np.ndarray], chunks_rel: torch.Tensor,
                geo: ChunkGeometry) -> torch.Tensor:
    """Differentiable chaining: normalised chunks ``(B, k, c, 2)`` from start frames (origin (B, 2),
    heading (B,), scale (B,); see ``start_frame``) into world points ``(B, k*c, 2)``. Headings are soft:
    the atan2 of the last displacement, blended with the previous heading by a smooth gate on its
    length, so gradients stay finite.
    """
    return _soft_chain(frame, chunks_rel, geo)[0]


def decode_soft_and_vjp(frame: tuple[np.ndarray, np.ndarray, np.ndarray], chunks_rel: torch.Tensor,
                        geo: ChunkGeometry) -> tuple[torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
    """``decode_soft`` and its vector-Jacobian product by hand: points (B, k*c, 2) and
    ``vjp(grad_points (B, k*c, 2)) -> grad_chunks (B, k, c, 2)``, autograd's derivatives without a graph.

    The chain is walked back chunk by chunk: each chunk's points depend on its frame (origin, heading,
    scale), and the next frame on its last two points.
    """
    points, tape = _soft_chain(frame, chunks_rel, geo)
    c = chunks_rel.shape[2]
    slope = 1.0 / (0.25 * geo.min_step + 1e-9)

    def vjp(grad_points: torch.Tensor) -> torch.Tensor:
        grads = []
        g_o = g_h = g_s = None  # gradients of the frame the chunk after this one starts from
        for j in range(len(tape) - 1, -1, -1):
            step = tape[j]
            gw = grad_points[:, j * c:(j + 1) * c]
            if g_o is not None:
                # origin' = last point; scale' = clamp(length); heading' = h + gate(length) * wrap(atan2(d) - h)
                g_len = g_s * (step.length >= geo.scale_floor) + g_h * step.delta * step.gate * (1 - step.gate) * slope
                g_new = g_h * step.gate
                dxe, dy = step.d[:, 0] + 1e-12, step.d[:, 1]
                den = dxe * dxe + dy * dy
                g_d = step.d * (g_len / step.length)[:, None] + (g_new / den)[:, None] * torch.stack([-dy, dxe], 1)
                last = (g_o + g_d)[:, None]
                if c >= 2:
                    gw = gw + torch.cat([gw.new_zeros(gw.shape[0], c - 2, 2), -g_d[:, None], last], 1)
                else:
                    gw = gw + last
                g_h_prev = g_h * (1 - step.gate)
            # world = R(h) (chunk * s) + o
            cos, sin = step.cos, step.sin
            gx, gy = gw[..., 0], gw[..., 1]
            g_rel = torch.stack([cos * gx + sin * gy, cos * gy - sin * gx], -1)
            g_h = (gy * step.rotated[..., 0] - gx * step.rotated[..., 1]).sum(1)
            if g_o is not None:
                g_h = g_h + g_h_prev
            g_o = gw.sum(1)
            if c < 2 and j < len(tape) - 1:
                g_o = g_o - g_d
            g_s = (g_rel * chunks_rel[:, j]).sum((1, 2))
            grads.append(g_rel * step.scale[:, None, None])
        return torch.stack(grads[::-1], 1)

    return points, vjp


@dataclass(frozen=True)
class _ChainStep:
    """What ``decode_soft_and_vjp`` keeps of one chunk for the way back."""

    scale: torch.Tensor  # (B,) the chunk's scale s
    cos: torch.Tensor  # (B, 1) cos of its heading
    sin: torch.Tensor  # (B, 1)
    rotated: torch.Tensor  # (B, c, 2) R(h) (chunk * s): its points relative to its origin
    d: torch.Tensor  # (B, 2) its last displacement
    length: torch.Tensor  # (B,) |d| (softened)
    gate: torch.Tensor  # (B,) how much of the new heading is taken
    delta: torch.Tensor  # (B,) wrapped new heading - old heading


def _soft_chain(frame, chunks_rel: torch.Tensor, geo: ChunkGeometry) -> tuple[torch.Tensor, list[_ChainStep]]:
    o, h, s = (torch.as_tensor(a, dtype=chunks_rel.dtype) for a in frame)
    out, tape = [], []
    for j in range(chunks_rel.shape[1]):
        rel = chunks_rel[:, j] * s[:, None, None]
        cos, sin = torch.cos(h)[:, None], torch.sin(h)[:, None]
        rotated = torch.stack([cos * rel[..., 0] - sin * rel[..., 1], sin * rel[..., 0] + cos * rel[..., 1]], -1)
        world = rotated + o[:, None]
        out.append(world)
        prev = torch.cat([o[:, None], world], 1)
        d = prev[:, -1] - prev[:, -2]
        length = torch.sqrt((d ** 2).sum(-1) + 1e-12)
        gate = torch.sigmoid((length - geo.min_step) / (0.25 * geo.min_step + 1e-9))
        new_h = torch.atan2(d[:, 1], d[:, 0] + 1e-12)
        delta = wrap_angle(new_h - h)
        tape.append(_ChainStep(s, cos, sin, rotated, d, length, gate, delta))
        h = h + gate * delta
        o, s = world[:, -1], torch.clamp(length, min=geo.scale_floor)
    return torch.cat(out, 1), tape
