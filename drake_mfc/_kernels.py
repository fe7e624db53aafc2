"""Numba kernels for the pairwise parts of the core (CPU tensors).

They implement exactly the formulas documented in :mod:`drake_mfc.avoidance`
and are checked against the plain torch reference there
(``tests/test_avoidance.py``). Memory is O(B N): no pair matrix is formed.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

_OPTS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


@nb.njit(inline="always", **_OPTS)
def _pair(pos, b, i, j, D):
    d2 = 0.0
    for k in range(D):
        t = pos[b, i, k] - pos[b, j, k]
        d2 += t * t
    return d2


@nb.njit(parallel=True, **_OPTS)
def velocity_brute(pos, tgt, gain, c_rep, rng_, vel, dmin2):
    """vel[b,i] = gain * ((tgt-pos)[b,i] + c_rep * sum_{j != i, 0 < d <= rng_}
    (1/d - 1/rng_) (x_i - x_j) / d^3); dmin2[b,i] = min_j d_ij^2 (all pairs)."""
    B, N, D = pos.shape
    r2 = rng_ * rng_
    inv_r = 1.0 / rng_
    for f in nb.prange(B * N):
        b = f // N
        i = f - b * N
        acc = np.zeros(3)
        m = np.inf
        for j in range(N):
            if j == i:
                continue
            d2 = _pair(pos, b, i, j, D)
            if d2 < m:
                m = d2
            if d2 <= r2 and d2 > 0.0:
                d = math.sqrt(d2)
                s = (1.0 / d - inv_r) / (d2 * d)
                for k in range(D):
                    acc[k] += s * (pos[b, i, k] - pos[b, j, k])
        for k in range(D):
            vel[b, i, k] = gain * ((tgt[b, i, k] - pos[b, i, k]) + c_rep * acc[k])
        dmin2[b, i] = m


@nb.njit(parallel=True, **_OPTS)
def build_cells(pos, lo, hi, ncell, order, starts, cell_of):
    """Counting sort of each swarm's agents into a grid of ``ncell`` cells per axis."""
    B, N, D = pos.shape
    total = ncell ** D
    for b in nb.prange(B):
        counts = np.zeros(total + 1, dtype=np.int64)
        for i in range(N):
            c = 0
            for k in range(D):
                r = (pos[b, i, k] - lo[k]) / (hi[k] - lo[k]) * ncell
                ck = int(math.floor(r))
                ck = 0 if ck < 0 else (ncell - 1 if ck > ncell - 1 else ck)
                c = c * ncell + ck
            cell_of[b, i] = c
            counts[c + 1] += 1
        for c in range(total):
            counts[c + 1] += counts[c]
        for c in range(total + 1):
            starts[b, c] = counts[c]
        fill = counts[:total].copy()
        for i in range(N):
            c = cell_of[b, i]
            order[b, fill[c]] = i
            fill[c] += 1


@nb.njit(parallel=True, **_OPTS)
def velocity_cells(pos, tgt, gain, c_rep, rng_, ncell, order, starts, cell_of, vel, dmin2):
    """As :func:`velocity_brute`, visiting only the 3^D neighbouring cells (cell
    size >= range); ``dmin2`` is exact below range^2 and +inf beyond."""
    B, N, D = pos.shape
    r2 = rng_ * rng_
    inv_r = 1.0 / rng_
    for f in nb.prange(B * N):
        b = f // N
        i = f - b * N
        c = cell_of[b, i]
        cc = np.zeros(3, dtype=np.int64)
        rem = c
        for k in range(D - 1, -1, -1):
            cc[k] = rem % ncell
            rem //= ncell
        acc = np.zeros(3)
        m = np.inf
        nbr = 3 ** D
        for o in range(nbr):
            t = o
            cell = 0
            ok = True
            for k in range(D):
                q = cc[k] + t % 3 - 1
                t //= 3
                if q < 0 or q >= ncell:
                    ok = False
                    break
                cell = cell * ncell + q
            if not ok:
                continue
            for p in range(starts[b, cell], starts[b, cell + 1]):
                j = order[b, p]
                if j == i:
                    continue
                d2 = _pair(pos, b, i, j, D)
                if d2 <= r2:
                    if d2 < m:
                        m = d2
                    if d2 > 0.0:
                        d = math.sqrt(d2)
                        s = (1.0 / d - inv_r) / (d2 * d)
                        for k in range(D):
                            acc[k] += s * (pos[b, i, k] - pos[b, j, k])
        for k in range(D):
            vel[b, i, k] = gain * ((tgt[b, i, k] - pos[b, i, k]) + c_rep * acc[k])
        dmin2[b, i] = m


@nb.njit(parallel=True, **_OPTS)
def euler_clip(pos, vel, h, lo, hi):
    """pos <- clip_X(pos + h * vel), in place."""
    B, N, D = pos.shape
    for f in nb.prange(B * N):
        b = f // N
        i = f - b * N
        for k in range(D):
            x = pos[b, i, k] + h * vel[b, i, k]
            pos[b, i, k] = lo[k] if x < lo[k] else (hi[k] if x > hi[k] else x)


@nb.njit(parallel=True, **_OPTS)
def min_dist2(pos, out):
    """out[b, i] = min_{j != i} |x_i - x_j|^2 over all pairs of swarm b."""
    B, N, D = pos.shape
    for f in nb.prange(B * N):
        b = f // N
        i = f - b * N
        m = np.inf
        for j in range(N):
            if j != i:
                d2 = _pair(pos, b, i, j, D)
                if d2 < m:
                    m = d2
        out[b, i] = m


@nb.njit(parallel=True, **_OPTS)
def offending(pos, min_d2, out):
    """out[b, i] = some j < i lies within distance^2 <= min_d2 (the later agent
    of each too-close pair is the one to redraw)."""
    B, N, D = pos.shape
    for f in nb.prange(B * N):
        b = f // N
        i = f - b * N
        bad = False
        for j in range(i):
            if _pair(pos, b, i, j, D) <= min_d2:
                bad = True
                break
        out[b, i] = bad


_G = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


@nb.njit(inline="always", **_OPTS)
def _mix(z):
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@nb.njit(**_OPTS)   # serial: it runs between torch ops, and numba's thread pool
def uniform_bits(keys, out):  # would compete with torch's for the cores
    """out[b, j] = (mix(keys[b] + (j + 1) G) >> 11) * 2^-53 (the torch path of
    :func:`drake_mfc.rng.uniform`, fused; uint64 arithmetic wraps by definition)."""
    B, n = out.shape
    scale = 2.0 ** -53
    for b in range(B):
        for j in range(n):
            z = _mix(keys[b] + np.uint64(j + 1) * _G)
            out[b, j] = np.float64(z >> np.uint64(11)) * scale
