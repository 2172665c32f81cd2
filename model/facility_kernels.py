"""The compiled loops of ``model.facility_location`` (numba; imported by it on first use, never at start-up).

Module-level functions, so that numba's on-disk cache (``cache=True``) keeps their machine code between runs.
"""

import numpy as np
from numba import njit


@njit(cache=True)
def first_near_min(values, allowed, tie):
    """The lowest allowed index whose value is within ``tie`` (relative) of the allowed minimum; -1 if none.

    Near-ties go to the lowest index, so that draws that differ in their last bits (a matmul on another number of
    threads) choose the same samples."""
    low = np.inf
    for c in range(len(values)):
        if allowed[c] and values[c] < low:
            low = values[c]
    for c in range(len(values)):
        if allowed[c] and values[c] <= low + tie * abs(low):
            return c
    return -1


@njit(cache=True)
def first_near_max(values, allowed, tie):
    """The lowest allowed index whose value is within ``tie`` (relative) of the allowed maximum; -1 if none."""
    high = -np.inf
    for c in range(len(values)):
        if allowed[c] and values[c] > high:
            high = values[c]
    for c in range(len(values)):
        if allowed[c] and values[c] >= high - tie * abs(high):
            return c
    return -1


@njit(cache=True)
def nearest_two(dists, chosen, n1, slot, n2):
    """Per distance and sample: its nearest chosen distance, that one's slot, and the second nearest."""
    for d in range(dists.shape[0]):
        for i in range(dists.shape[1]):
            first, second, where = np.inf, np.inf, 0
            for s in range(len(chosen)):
                v = dists[d, chosen[s], i]
                if v < first:
                    second, first, where = first, v, s
                elif v < second:
                    second = v
            n1[d, i], slot[d, i], n2[d, i] = first, where, second


@njit(cache=True)
def with_nearest(dists, n1, counted, out):
    """out[c]: the objective over the counted samples with candidate c added to the chosen (nearest distances n1)."""
    out[:] = 0.0
    for d in range(dists.shape[0]):
        for i in range(dists.shape[1]):
            if counted[i]:
                row, near = dists[d, i], n1[d, i]
                for c in range(len(out)):
                    out[c] += min(near, row[c])


@njit(cache=True)
def greedy(dists, k, allowed, tie):
    """(k,) the greedy build on dists (D, M, M) among the allowed samples (M,) bool, which it also counts."""
    n_d, m = dists.shape[0], dists.shape[1]
    chosen = np.empty(k, np.int64)
    free = allowed.copy()  # the allowed samples not chosen yet
    total = np.zeros(m)
    for d in range(n_d):
        for i in range(m):
            if allowed[i]:
                row = dists[d, i]
                for c in range(m):
                    total[c] += row[c]
    best = first_near_min(total, free, tie)
    chosen[0], free[best] = best, False
    nearest = np.empty((n_d, m))
    gain = np.zeros(m)  # what adding each candidate saves
    for d in range(n_d):
        for i in range(m):
            nearest[d, i] = dists[d, best, i]
            if allowed[i]:
                row, near = dists[d, i], nearest[d, i]
                for c in range(m):
                    if row[c] < near:
                        gain[c] += near - row[c]
    for j in range(1, k):
        best = first_near_max(gain, free, tie)
        chosen[j], free[best] = best, False
        for d in range(n_d):  # the gains lose what the samples now nearest to best contributed
            for i in range(m):
                new = dists[d, best, i]
                old = nearest[d, i]
                if new < old:
                    nearest[d, i] = new
                    if allowed[i]:
                        row = dists[d, i]
                        for c in range(m):
                            if row[c] < old:
                                gain[c] -= old - max(row[c], new)
    return chosen


@njit(cache=True)
def swaps(dists, chosen, allowed, passes, tolerance, tie):
    """chosen (K,) after at most ``passes`` swap passes among the allowed samples (in place, and returned)."""
    n_d, m, k = dists.shape[0], dists.shape[1], len(chosen)
    n1, n2 = np.empty((n_d, m)), np.empty((n_d, m))
    slot = np.empty((n_d, m), np.int64)
    added, cost = np.empty(m), np.empty(m)
    free = allowed.copy()  # the allowed samples not chosen: the candidates of every slot
    free[chosen] = False
    for _ in range(passes):
        changed = False
        nearest_two(dists, chosen, n1, slot, n2)
        with_nearest(dists, n1, allowed, added)
        for s in range(k):
            cost[:] = added
            for d in range(n_d):  # the samples nearest to slot s fall back to their second nearest
                for i in range(m):
                    if allowed[i] and slot[d, i] == s:
                        row, first, second = dists[d, i], n1[d, i], n2[d, i]
                        for c in range(m):
                            cost[c] += min(second, row[c]) - min(first, row[c])
            current = cost[chosen[s]]
            best = first_near_min(cost, free, tie)
            if best >= 0 and cost[best] < current * (1.0 - tolerance):
                free[chosen[s]], free[best] = True, False
                chosen[s] = best
                changed = True
                nearest_two(dists, chosen, n1, slot, n2)
                with_nearest(dists, n1, allowed, added)
        if not changed:
            break
    return chosen


@njit(cache=True)
def choose_all(dists, k, allowed, swap, passes, tolerance, tie):
    """(A, k): each agent's greedy build on dists (A, D, M, M) among allowed (A, M), then its swaps if ``swap``."""
    out = np.empty((dists.shape[0], k), np.int64)
    for a in range(dists.shape[0]):
        chosen = greedy(dists[a], k, allowed[a], tie)
        if swap:
            chosen = swaps(dists[a], chosen, allowed[a], passes, tolerance, tie)
        out[a] = chosen
    return out


@njit(cache=True, error_model="numpy")
def ade_fde(points):
    """points (A, T, 2, M): each step's coordinates of every sample, so that the inner loops run along M.

    Every pair is computed twice (both triangles): the plain loops along a row vectorise (four square roots at a
    time on AVX2), which a loop over one triangle's shrinking rows did not. Each sum runs over the steps in order.
    """
    a, t, m = points.shape[0], points.shape[1], points.shape[3]
    out = np.zeros((a, 2, m, m))
    for g in range(a):
        total, final = out[g, 0], out[g, 1]
        for s in range(t):
            x, y = points[g, s, 0], points[g, s, 1]
            for i in range(m):
                xi, yi, row = x[i], y[i], total[i]
                for j in range(m):
                    dx, dy = x[j] - xi, y[j] - yi
                    row[j] += np.sqrt(dx * dx + dy * dy)
                if s == t - 1:  # the FDE
                    row = final[i]
                    for j in range(m):
                        dx, dy = x[j] - xi, y[j] - yi
                        row[j] = np.sqrt(dx * dx + dy * dy)
        for i in range(m):
            for j in range(m):
                total[i, j] /= t
    return out
