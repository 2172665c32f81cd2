"""K of M samples that minimise every sample's distance to its nearest chosen one, for many agents at once.

The objective of the representatives' "greedy-ade", "greedy-ade-fde" and "swap-ade-fde" methods
(``model.representatives``): one or more distances between samples (ADE, and FDE), each with its own nearest
chosen sample, summed over the counted samples. Two steps, compiled with numba (the loops are small and many,
which is what numpy and torch do worst: a request's agents cost a few microseconds each instead of a few hundred
numpy calls each):

- the greedy build: start from the sample with the least total distance to the allowed ones, then repeatedly
  add the sample that lowers the objective most (a facility-location objective, so within 1 - 1/e of its best).
  Incremental: adding a sample changes the gain of every candidate only through the samples it is now nearest
  to, so only their rows are read again.
- the swap passes: each chosen sample in turn is replaced by the candidate that lowers the objective most, if
  any does (by more than SWAP_TOLERANCE of it). Incremental: with every sample's nearest and second-nearest
  chosen distance kept, the objective of every swap of one slot is a sum over the rows of the samples nearest
  to that slot, so a pass reads each row about once, plus once more after each swap.

Samples can be left out (``allowed``): they are then neither candidates nor counted in the objective, which is
how the "-feasible" methods choose among feasible samples only. Float64 throughout; candidates within TIE_TOLERANCE
of the best are tied, and ties go to the lowest index.
The distance matrices are symmetric (``ade_fde_distances``, of a set to itself), so rows stand for columns.
"""

from __future__ import annotations

from functools import cache

import numpy as np

SWAP_PASSES = 2  # swap passes at most; fewer once a pass changes nothing
SWAP_TOLERANCE = 1e-5  # a swap must lower the objective by more than this share (rounding is not a gain)
# Candidates within this share of the best count as tied, and the lowest index wins: draws that differ in their last
# bits (a matmul on another number of threads) then choose the same samples.
TIE_TOLERANCE = 1e-6


def ade_fde_distances(traj: np.ndarray) -> np.ndarray:
    """(A, 2, M, M) float64: the ADE and the FDE between every two of each agent's trajectories (A, M, T, 2)."""
    return _kernels().ade_fde(np.ascontiguousarray(traj.transpose(0, 2, 3, 1), dtype=np.float64))


def choose_all(dists: np.ndarray, k: int, allowed: np.ndarray, swap: bool) -> np.ndarray:
    """Indices (A, k) of each agent's choice, in the order chosen (the swaps replace in place).

    dists: (A, D, M, M) float64, D distances per agent, [sample, sample], symmetric; allowed: (A, M) bool, the
    samples each agent chooses among and counts (at least k each); swap: run the swap passes after the build.
    """
    return _kernels().choose_all(np.ascontiguousarray(dists, dtype=np.float64), k,
                                 np.ascontiguousarray(allowed, dtype=np.bool_), swap, SWAP_PASSES, SWAP_TOLERANCE,
                                 TIE_TOLERANCE)


@cache
def _kernels():
    """``model.facility_kernels``: numba is imported, and the kernels compiled or read from its cache, on first use."""
    from model import facility_kernels

    return facility_kernels
