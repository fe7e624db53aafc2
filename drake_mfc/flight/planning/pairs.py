"""The closest pair at every sample, without a Python loop over pairs or a
``[samples, pairs, 3]`` array (830 MB for 100 drones over a 70-s flight at
100 Hz): one compiled pass per sample over the ``N (N - 1) / 2`` pairs."""
from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(parallel=True, cache=True, nogil=True)
def _closest(P, inv_radii, horizontal, dmin, imin, jmin):
    G, N = P.shape[0], P.shape[1]
    for g in nb.prange(G):
        best, bi, bj = np.inf, 0, 1
        for i in range(N - 1):
            xi, yi, zi = P[g, i, 0], P[g, i, 1], P[g, i, 2]
            for j in range(i + 1, N):
                dx = (P[g, j, 0] - xi) * inv_radii[0]
                dy = (P[g, j, 1] - yi) * inv_radii[1]
                dz = (P[g, j, 2] - zi) * inv_radii[2]
                d = dx * dx + dy * dy + dz * dz
                if d < best:
                    best, bi, bj = d, i, j
        dmin[g], imin[g], jmin[g] = horizontal * math.sqrt(best), bi, bj


def closest_series(arena, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample of ``P [G, N, 3]`` (m, N >= 2): the closest pair's ellipsoid
    distance (``arena.ellipsoid_distance``: horizontal metres) and the pair's
    indices ``i < j`` (the first such pair in ``triu`` order where several tie)."""
    P = np.ascontiguousarray(P, dtype=np.float64)
    G, N = P.shape[:2]
    if N < 2:
        raise ValueError(f"closest pairs need at least 2 drones, got {N}")
    dmin, imin, jmin = np.empty(G), np.empty(G, dtype=np.int64), np.empty(G, dtype=np.int64)
    _closest(P, 1.0 / arena.radii, float(arena.separation.horizontal), dmin, imin, jmin)
    return dmin, imin, jmin


__all__ = ["closest_series"]
