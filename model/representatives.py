"""Representatives: K of M drawn samples that stand for all M, each weighted by the share it stands for.

Best-of-K metrics reward K forecasts that cover the modes of the distribution; K i.i.d. samples
waste some of the K on near-duplicates of the likeliest mode. Drawing M >> K and keeping K medoids
of the M trajectories covers more of it (MoRE clusters 1000 samples to 20). The choice looks only
at the drawn samples, never at a ground truth, and every representative is one of the drawn samples
(so its trajectory is still ``decode(history, its tokens)``).

Methods (every one deterministic: the same drawn samples, so the same seed, give the same representatives):

- "k-medoids": farthest-point seeding from the overall medoid, then alternating k-medoids (assign every
  sample to its nearest medoid, move each medoid to the member closest to the rest of its cluster) until
  stable. The distance is the l2 norm over the whole flattened trajectory. The seeding reaches the
  outlying samples first, so rare modes get a representative, and so do stray samples.
- "k-means": k-means++ seeding (from a fixed generator), Lloyd rounds on the flattened trajectories, and
  each cluster represented by its member nearest the centroid. Seeding by distance squared, spread by the
  samples' density, lets the K follow where the mass of the M lies instead of its extremes.
- "k-means-endpoint": the same on the final positions only (what minFDE scores).
- "greedy-ade": the K that minimise the M samples' mean distance to their nearest chosen one, with the
  distance between two samples their average displacement (what minADE scores): greedy build (add the
  sample that lowers that mean most), then the k-medoids rounds. If the model's samples are distributed
  like the truth, this K minimises the expected minADE of the forecast.
- "greedy-ade-fde": the K that minimise the sum of the M samples' mean ADE to their nearest chosen one and
  their mean FDE to their nearest chosen one, each nearest taken on its own, as minADE and minFDE are
  scored. A greedy build on that sum (a facility-location objective, so the greedy build is within
  1 - 1/e of its best); no k-medoids rounds, which would optimise one distance only. greedy-ade's K cover
  the whole paths and leave the endpoints' spread to chance; this one covers both.
- "swap-ade-fde": greedy-ade-fde's K, then swap passes on the same objective: each chosen sample in turn is
  replaced by the sample that lowers the objective most, if any does (a pass changes each at most once;
  at most ``model.facility_location.SWAP_PASSES`` passes, fewer once a pass changes nothing). The greedy build
  fixes its first picks
  before it knows the rest; the swaps undo the worst of those early choices. It chooses the same or a
  lower objective than greedy-ade-fde, for the cost of the passes.

Each has a "-feasible" variant that chooses among the samples the reachable sets call feasible: a sample
the guidance could not bring into its reachable set is a poor one to return, and the plain methods'
spread reaches exactly those outliers.
"""

from __future__ import annotations

import numpy as np
import torch

from model.facility_location import ade_fde_distances, choose_all

DEFAULT_METHOD = "k-medoids"  # the method of a bundle that names none ("none"), as GET /v1/model names it
# how K are chosen from a set of samples
METHODS = ("k-medoids", "k-means", "k-means-endpoint", "greedy-ade", "greedy-ade-fde", "swap-ade-fde")
FEASIBLE_SUFFIX = "-feasible"  # the same method on the samples the reachable sets call feasible
ALL_METHODS = METHODS + tuple(m + FEASIBLE_SUFFIX for m in METHODS)
FEASIBLE = 0.5  # a sample counts as feasible at or above this reachability feasibility
MAX_ITERATIONS = 10  # k-medoids rounds at most; they settle in 2-4 on forecasts
LLOYD_ROUNDS = 20  # k-means rounds at most
KMEANS_SEED = 0  # the k-means++ generator's seed: a fixed one keeps the selection a function of the samples
ADE_FDE = ("greedy-ade-fde", "swap-ade-fde")  # the methods whose objective takes both minima
CHUNK_BYTES = 64 * 2 ** 20  # the ADE_FDE methods hold the (2, M, M) float64 distances of this many bytes of agents


def method_named(setting: str) -> str:
    """The method a bundle's ``InferenceConfig.selection`` names ("none", from older bundles: k-medoids)."""
    if setting == "none":
        return DEFAULT_METHOD
    if setting not in ALL_METHODS:
        raise ValueError(f"unknown representatives method {setting!r}; expected one of {ALL_METHODS}")
    return setting


def _steps(traj: np.ndarray, method: str) -> torch.Tensor:
    """What a method other than the ADE_FDE ones measures distance on, as (S, M, D) float64: greedy-ade the T
    positions (T, M, 2) (its distance is the mean over them), k-means-endpoint the final one (1, M, 2), the rest
    the whole flattened trajectory (1, M, 2T)."""
    if method == "greedy-ade":
        x = traj.transpose(1, 0, 2)
    elif method == "k-means-endpoint":
        x = traj[None, :, -1]
    else:
        x = traj.reshape(1, len(traj), -1)
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))


def distances(traj: np.ndarray, method: str, to: np.ndarray | None = None) -> np.ndarray:
    """A method's distances (M, N) from every trajectory (M, T, 2) to those indexed by ``to`` (N,; all: M).

    The ADE_FDE methods' is ADE + FDE (``model.facility_location.ade_fde_distances``, what they choose on). The
    others': torch's kernel, not numpy's: it keeps to the process's torch threads (numpy's BLAS spins its own and
    stalls on a busy machine), in the direct form, not the Gram matrix, so equal samples are at exactly 0.
    """
    if method in ADE_FDE:
        both = ade_fde_distances(traj[None])[0]
        summed = both[0] + both[1]
        return summed if to is None else summed[:, np.asarray(to)]
    x = _steps(traj, method)
    y = x if to is None else x[:, torch.from_numpy(np.asarray(to))]
    return torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist").mean(0).numpy()


def _farthest_points(dist: np.ndarray, k: int) -> np.ndarray:
    """k seed indices: the overall medoid, then repeatedly the sample farthest from those chosen."""
    chosen = [int(np.argmin(dist.sum(1)))]
    nearest = dist[chosen[0]].copy()
    for _ in range(k - 1):
        nxt = int(np.argmax(nearest))  # ties: the lowest index
        chosen.append(nxt)
        nearest = np.minimum(nearest, dist[nxt])
    return np.asarray(chosen)


def _k_medoids(dist: np.ndarray, medoids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Alternating k-medoids from seeds (K,); returns the medoids (K,) and every sample's cluster (M,)."""
    k = len(medoids)
    cluster = np.argmin(dist[:, medoids], axis=1)
    for _ in range(MAX_ITERATIONS):
        same = cluster[:, None] == cluster[None, :]
        cost = np.where(same, dist, 0.0).sum(0)  # (M,) each sample's distance to the rest of its cluster
        member = cluster[None, :] == np.arange(k)[:, None]  # (K, M)
        new = np.where(member, cost[None, :], np.inf).argmin(1)
        empty = ~member.any(1)  # a duplicate seed keeps its place (its cluster is empty)
        new[empty] = medoids[empty]
        new_cluster = np.argmin(dist[:, new], axis=1)
        if np.array_equal(new, medoids) and np.array_equal(new_cluster, cluster):
            break
        medoids, cluster = new, new_cluster
    return medoids, cluster


def _k_means(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """k-means++ then Lloyd on points (M, D); returns each cluster's member nearest its centroid (K,) and
    every sample's cluster (M,)."""
    x = points.astype(np.float64)
    rng = np.random.default_rng(KMEANS_SEED)
    centres = [x[int(np.argmin(((x - x.mean(0)) ** 2).sum(1)))]]  # the sample nearest the mean starts
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(k - 1):
        total = d2.sum()
        nxt = int(rng.choice(len(x), p=d2 / total)) if total > 0 else int(np.argmax(d2))
        centres.append(x[nxt])
        d2 = np.minimum(d2, ((x - x[nxt]) ** 2).sum(1))
    c = np.stack(centres)
    cluster = np.zeros(len(x), dtype=np.int64)
    for _ in range(LLOYD_ROUNDS):
        dist = ((x[:, None, :] - c[None]) ** 2).sum(-1)  # (M, K)
        new_cluster = dist.argmin(1)
        counts = np.bincount(new_cluster, minlength=k)
        sums = np.zeros_like(c)
        np.add.at(sums, new_cluster, x)
        filled = counts > 0  # an empty cluster keeps its centre
        c[filled] = sums[filled] / counts[filled, None]
        if np.array_equal(new_cluster, cluster):
            break
        cluster = new_cluster
    dist = ((x[:, None, :] - c[None]) ** 2).sum(-1)
    cluster = dist.argmin(1)
    member = cluster[None, :] == np.arange(k)[:, None]  # (K, M)
    chosen = np.where(member, dist.T, np.inf).argmin(1)
    empty = ~member.any(1)  # duplicates left a cluster empty: its nearest sample overall stands in
    chosen[empty] = dist[:, empty].argmin(0)
    return chosen, cluster


def _choose_ade_fde(traj: np.ndarray, allowed: np.ndarray, k: int, method: str) -> tuple[np.ndarray, np.ndarray]:
    """An ADE_FDE method's K chosen indices (A, K) and every sample's nearest chosen one (A, M), for trajectories
    (A, M, T, 2) and the samples each agent chooses among, ``allowed`` (A, M) bool (at least K each), which are
    also the samples its objective counts."""
    chosen, cluster = [np.zeros((0, k), np.int64)], [np.zeros((0, traj.shape[1]), np.int64)]  # for 0 agents
    chunk = max(1, CHUNK_BYTES // (2 * traj.shape[1] ** 2 * 8))
    for lo in range(0, len(traj), chunk):
        dists = ade_fde_distances(traj[lo:lo + chunk])  # (A, 2, M, M)
        picks = choose_all(dists, k, allowed[lo:lo + chunk], swap=method == "swap-ade-fde")
        summed = dists[:, 0] + dists[:, 1]
        near = np.take_along_axis(summed, picks[:, None, :], 2)  # (A, M, K)
        chosen.append(picks)
        cluster.append(near.argmin(2))  # every sample counts toward its nearest pick, allowed or not
    return np.concatenate(chosen), np.concatenate(cluster)


def _chosen(traj: np.ndarray, k: int, method: str) -> tuple[np.ndarray, np.ndarray]:
    """One base method's K chosen indices (K,) and every sample's cluster (M,), for M > K samples (not ADE_FDE)."""
    if method == "k-medoids":
        dist = distances(traj, method)
        return _k_medoids(dist, _farthest_points(dist, k))
    if method == "greedy-ade":
        dist = distances(traj, method)
        return _k_medoids(dist, choose_all(dist[None, None], k, np.ones((1, len(traj)), bool), swap=False)[0])
    return _k_means(_steps(traj, method)[0].numpy(), k)


def _allowed(feasibility: np.ndarray | None, k: int, m: int) -> np.ndarray | None:
    """(M,) the feasible samples a "-feasible" method chooses among, or None where it chooses among all: without
    reachable sets (feasibility None), when fewer than K are feasible, or when all are."""
    if feasibility is None:
        return None
    ok = feasibility >= FEASIBLE
    return ok if k <= ok.sum() < m else None


def _weights(chosen: np.ndarray, cluster: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The chosen (..., K) sorted by their cluster's share of the M samples, and those shares (..., K)."""
    counts = (cluster[..., None] == np.arange(k)).sum(-2)
    order = np.argsort(-counts, axis=-1, kind="stable")
    return np.take_along_axis(chosen, order, -1), np.take_along_axis(counts, order, -1) / cluster.shape[-1]


def representatives(traj: np.ndarray, k: int, method: str = DEFAULT_METHOD,
                    feasibility: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices (K,) of K representatives of trajectories (M, T, 2) and their weights (K,).

    A weight is the share of the M samples nearest to that representative; the weights sum to 1 and
    come in decreasing order (ties keep the order of selection). With M == K every sample is its own
    representative, in the drawn order, with weight 1/K. ``method`` is one of ALL_METHODS: a "-feasible"
    one chooses among the samples whose ``feasibility`` (M,) is at least FEASIBLE when K of them are (else
    among all, as does a model without reachable sets), and weighs by all M.
    """
    m = len(traj)
    _check(method, k, m)
    if k == m:
        return np.arange(m), np.full(m, 1.0 / m)
    base = method.removesuffix(FEASIBLE_SUFFIX)
    if base in ADE_FDE:  # the batched choice, for one agent
        chosen, weights = choose(traj[None], None if feasibility is None else feasibility[None], k, method)
        return chosen[0], weights[0]
    ok = None if base == method else _allowed(feasibility, k, m)
    if ok is not None:
        chosen = np.nonzero(ok)[0][_chosen(traj[ok], k, base)[0]]
        cluster = distances(traj, base, chosen).argmin(1)  # every sample counts toward its nearest pick
    else:
        chosen, cluster = _chosen(traj, k, base)
    return _weights(chosen, cluster, k)


def _check(method: str, k: int, m: int) -> None:
    if method not in ALL_METHODS:
        raise ValueError(f"unknown selection {method!r}; expected one of {ALL_METHODS}")
    if not 1 <= k <= m:
        raise ValueError(f"cannot choose {k} representatives of {m} samples")


def choose(traj: np.ndarray, feasibility: np.ndarray | None, k: int,
           method: str = DEFAULT_METHOD) -> tuple[np.ndarray, np.ndarray]:
    """Indices (A, K) of every agent's representatives among trajectories (A, M, T, 2) and their weights (A, K);
    feasibility (A, M), or None without reachable sets. The same as ``representatives`` agent by agent; the
    ADE_FDE methods choose for all the agents at once."""
    a, m = traj.shape[:2]
    _check(method, k, m)
    base = method.removesuffix(FEASIBLE_SUFFIX)
    if base in ADE_FDE and k < m:
        allowed = np.ones((a, m), bool)
        if base != method and feasibility is not None:
            for agent in range(a):
                ok = _allowed(feasibility[agent], k, m)
                allowed[agent] = True if ok is None else ok
        return _weights(*_choose_ade_fde(traj, allowed, k, base), k)
    picks = [representatives(t, k, method, None if feasibility is None else feasibility[agent])
             for agent, t in enumerate(traj)]
    return np.stack([p[0] for p in picks]), np.stack([p[1] for p in picks])


def select(traj: np.ndarray, tokens: np.ndarray, feasibility: np.ndarray | None, k: int,
           method: str = DEFAULT_METHOD) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Representatives of every agent: inputs (A, M, T, 2), (A, M, tau), (A, M) or None (no reachable sets);
    outputs with K for M, plus the weights (A, K)."""
    idx, weights = choose(traj, feasibility, k, method)
    rows = np.arange(len(traj))[:, None]
    return traj[rows, idx], tokens[rows, idx], None if feasibility is None else feasibility[rows, idx], weights
