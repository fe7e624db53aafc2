"""Numba kernels for the core's hot paths on CPU tensors.

Each implements a formula documented beside its torch version (random
streams in :mod:`drake_mfc.core.rng`, binning in :mod:`drake_mfc.core.space`, moves in
:mod:`drake_mfc.core.rules`, the potential field in :mod:`drake_mfc.core.avoidance`,
rewards in :mod:`drake_mfc.core.tasks`), and the tests check each against that
torch reference. Pair kernels use O(B N) memory: no pair matrix is formed.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np
import torch

_OPTS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


def as_array(t) -> np.ndarray:
    """A torch tensor as a C-contiguous float64 NumPy array (no copy when it already is one)."""
    return t.detach().to(torch.float64).contiguous().numpy()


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


# The pair loop vectorises only with reassociation allowed (it is a sum) and only
# outside the prange body, hence a separate row function. Still deterministic:
# the order of the sum depends on N alone, not on the batch or the run.
_VEC = dict(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract", "arcp"})


@nb.njit(inline="never", **_VEC)
def _repulsion_row_2d(xi, yi, px, py, r2, inv_r):
    """sum_j (1/d - 1/range) (x_i - x_j) / d^3 over 0 < d <= range, branch-free."""
    ax = 0.0
    ay = 0.0
    for j in range(px.shape[0]):
        dx = xi - px[j]
        dy = yi - py[j]
        d2 = dx * dx + dy * dy
        w = 1.0 if (d2 <= r2) & (d2 > 0.0) else 0.0
        inv = 1.0 / math.sqrt(d2 + (1.0 - w))
        s = w * (inv - inv_r) * (inv * inv * inv)
        ax += s * dx
        ay += s * dy
    return ax, ay


@nb.njit(inline="never", **_OPTS)
def _min_row_2d(i, px, py):
    """min_{j != i} |x_i - x_j|^2."""
    xi = px[i]
    yi = py[i]
    m = np.inf
    for j in range(i):
        dx = xi - px[j]
        dy = yi - py[j]
        m = min(m, dx * dx + dy * dy)
    for j in range(i + 1, px.shape[0]):
        dx = xi - px[j]
        dy = yi - py[j]
        m = min(m, dx * dx + dy * dy)
    return m


@nb.njit(parallel=True, **_OPTS)
def velocity_2d(px, py, tx, ty, gain, c_rep, rng_, want_min, vx, vy, dmin2):
    """2-D :func:`velocity_brute` on split coordinates ``px, py [B, N]``; the squared
    minimal distance only when ``want_min`` (it is a second, scalar pass)."""
    B, N = px.shape
    r2 = rng_ * rng_
    inv_r = 1.0 / rng_
    for f in nb.prange(B * N):
        b = f // N
        i = f - b * N
        ax, ay = _repulsion_row_2d(px[b, i], py[b, i], px[b], py[b], r2, inv_r)
        vx[b, i] = gain * ((tx[b, i] - px[b, i]) + c_rep * ax)
        vy[b, i] = gain * ((ty[b, i] - py[b, i]) + c_rep * ay)
        dmin2[b, i] = _min_row_2d(i, px[b], py[b]) if want_min else np.inf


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


@nb.njit(**_OPTS)   # serial: the loop vectorises and is ~0.1 ms for 150k words
def uniform_bits(keys, out):
    """out[b, j] = (mix(keys[b] + (j + 1) G) >> 11) * 2^-53 (the torch path of
    :func:`drake_mfc.core.rng.uniform`, fused; uint64 arithmetic wraps by definition)."""
    B, n = out.shape
    scale = 2.0 ** -53
    for b in range(B):
        for j in range(n):
            z = _mix(keys[b] + np.uint64(j + 1) * _G)
            out[b, j] = np.float64(z >> np.uint64(11)) * scale


# Wichura's AS241 (PPND16) inverse normal CDF, ~1e-16 relative accuracy:
# M. J. Wichura, "Algorithm AS 241: The percentage points of the normal
# distribution", Applied Statistics 37(3), 1988. Coefficients in ascending powers.
AS241_A = (3.387132872796366608, 133.14166789178437745, 1971.5909503065514427, 13731.693765509461125,
           45921.953931549871457, 67265.770927008700853, 33430.575583588128105, 2509.0809287301226727)
AS241_B = (1.0, 42.313330701600911252, 687.1870074920579083, 5394.1960214247511077,
           21213.794301586595867, 39307.89580009271061, 28729.085735721942674, 5226.495278852545925)
AS241_C = (1.42343711074968357734, 4.6303378461565452959, 5.7694972214606914055, 3.64784832476320460504,
           1.27045825245236838258, 0.24178072517745061177, 0.0227238449892691845833, 7.7454501427834140764e-4)
AS241_D = (1.0, 2.05319162663775882187, 1.6763848301838038494, 0.68976733498510000455,
           0.14810397642748007459, 0.0151986665636164571966, 5.475938084995344946e-4, 1.05075007164441684324e-9)
AS241_E = (6.6579046435011037772, 5.4637849111641143699, 1.7848265399172913358, 0.29656057182850489123,
           0.026532189526576123093, 0.0012426609473880784386, 2.71155556874348757815e-5, 2.01033439929228813265e-7)
AS241_F = (1.0, 0.59983220655588793769, 0.13692988092273580531, 0.0148753612908506148525,
           7.868691311456132591e-4, 1.8463183175100546818e-5, 1.4215117583164458887e-7, 2.04426310338993978564e-15)


@nb.njit(inline="always", **_OPTS)
def _horner(c, r):
    # written out: constant tuple indices compile to constants, a loop index would not
    return (((((((c[7] * r + c[6]) * r + c[5]) * r + c[4]) * r + c[3]) * r + c[2]) * r + c[1]) * r + c[0])


@nb.njit(inline="always", **_OPTS)
def _ndtri_central(q):
    """AS241 for |q| = |p - 1/2| <= 0.425 (85% of draws): a rational function."""
    r = 0.180625 - q * q
    return q * _horner(AS241_A, r) / _horner(AS241_B, r)


@nb.njit(inline="always", **_OPTS)
def _ndtri_tail(p, q):
    r = p if q < 0.0 else 1.0 - p
    r = math.sqrt(-math.log(r))
    if r <= 5.0:
        r -= 1.6
        v = _horner(AS241_C, r) / _horner(AS241_D, r)
    else:
        r -= 5.0
        v = _horner(AS241_E, r) / _horner(AS241_F, r)
    return -v if q < 0.0 else v


@nb.njit(inline="always", **_OPTS)
def ndtri(p):
    """Inverse standard normal CDF for p in (0, 1) (AS241)."""
    q = p - 0.5
    if abs(q) <= 0.425:
        return _ndtri_central(q)
    return _ndtri_tail(p, q)


@nb.njit(inline="always", **_OPTS)
def _open_uniform(key, j):
    """((bits >> 11) + 1/2) * 2^-53: the uniform of element j, strictly inside (0, 1)."""
    z = _mix(key + np.uint64(j + 1) * _G)
    return (np.float64(z >> np.uint64(11)) + 0.5) * (2.0 ** -53)


@nb.njit(**_OPTS)
def _normal_row(key, out):
    """out[j] = ndtri(open uniform j of key), in passes that vectorise: the hash and
    the central rational function for all j; then, for the ~15% in the tails, the
    scalar sqrt(-log p) gathered into a compact list, the tail rational function
    on that list, and the scatter back."""
    n = out.shape[0]
    u = np.empty(n)
    for j in range(n):
        p = _open_uniform(key, j)
        u[j] = p
        out[j] = _ndtri_central(p - 0.5)
    idx = np.empty(n, dtype=np.int64)
    r = np.empty(n)
    nt = 0
    for j in range(n):
        q = u[j] - 0.5
        if abs(q) > 0.425:
            idx[nt] = j
            r[nt] = math.sqrt(-math.log(u[j] if q < 0.0 else 1.0 - u[j]))
            nt += 1
    v = np.empty(nt)
    for t in range(nt):
        x = r[t] - 1.6
        v[t] = _horner(AS241_C, x) / _horner(AS241_D, x)
    for t in range(nt):
        j = idx[t]
        if r[t] > 5.0:      # p < 1.4e-11: the far tail
            x = r[t] - 5.0
            v[t] = _horner(AS241_E, x) / _horner(AS241_F, x)
        out[j] = -v[t] if u[j] < 0.5 else v[t]


@nb.njit(parallel=True, **_OPTS)
def normal_bits(keys, out):
    """out[b, j] = ndtri(open uniform of element j of key b)."""
    for b in nb.prange(out.shape[0]):
        _normal_row(keys[b], out[b])


@nb.njit(parallel=True, **_OPTS)
def bin_histogram(pos, lo, hi, edges, bins, hist):
    """bins[b, i]: row-major bin of agent i (numpy.histogram's left-closed bins on
    ``edges [D, G+1]``: the number of inner edges <= x, so outside points land in
    the first/last bin); hist[b]: counts / N."""
    B, N, D = pos.shape
    g = edges.shape[1] - 1
    M = hist.shape[1]
    for b in nb.prange(B):
        for i in range(N):          # branch-free, so it vectorises
            c = 0
            for k in range(D):
                x = pos[b, i, k]
                t = 0
                for e in range(1, g):
                    t += x >= edges[k, e]
                c = c * g + t
            bins[b, i] = c
        for m in range(M):
            hist[b, m] = 0.0
        for i in range(N):
            hist[b, bins[b, i]] += 1.0
        if N > 0:
            for m in range(M):
                hist[b, m] /= N


@nb.njit(parallel=True, **_OPTS)
def draw_gaussian(bins, means, variances, keys, u_max, out):
    """out[b, i] = project_U(means[bin] + sqrt(variances[bin]) * z), z_k the normal of
    element i*D + k of key b. ``means``/``variances`` have batch 1 (shared) or B."""
    B, N, D = out.shape
    shared = means.shape[0] == 1
    r2 = u_max * u_max
    M = means.shape[1]
    for b in nb.prange(B):
        bm = b - b if shared else b      # (b - b keeps the prange index type)
        sd = np.empty((M, D))
        for m in range(M):
            for k in range(D):
                sd[m, k] = math.sqrt(variances[bm, m, k])
        z = np.empty(N * D)
        _normal_row(keys[b], z)
        for i in range(N):
            m = bins[b, i]
            n2 = 0.0
            for k in range(D):
                u = means[bm, m, k] + sd[m, k] * z[i * D + k]
                out[b, i, k] = u
                n2 += u * u
            if n2 > r2:
                s = u_max / math.sqrt(n2)
                for k in range(D):
                    out[b, i, k] *= s


@nb.njit(parallel=True, **_OPTS)
def aggregation_reward(pos, moves, move_cost, out):
    """out[b] = -(1/N) sum_i |x_i - xbar| - move_cost (1/N) sum_i |u_i| (docs/model.md, task 1)."""
    B, N, D = pos.shape
    for b in nb.prange(B):
        c = np.zeros(D)
        for i in range(N):
            for k in range(D):
                c[k] += pos[b, i, k]
        for k in range(D):
            c[k] /= N
        spread = 0.0
        effort = 0.0
        for i in range(N):
            s2 = 0.0
            m2 = 0.0
            for k in range(D):
                t = pos[b, i, k] - c[k]
                s2 += t * t
                m2 += moves[b, i, k] * moves[b, i, k]
            spread += math.sqrt(s2)
            effort += math.sqrt(m2)
        out[b] = -(spread + move_cost * effort) / N


@nb.njit(parallel=True, **_OPTS)
def add_clip(x, u, lo, hi, out):
    """out = clip_X(x + u) componentwise."""
    B, N, D = x.shape
    for b in nb.prange(B):
        for i in range(N):
            for k in range(D):
                v = x[b, i, k] + u[b, i, k]
                out[b, i, k] = lo[k] if v < lo[k] else (hi[k] if v > hi[k] else v)


@nb.njit(parallel=True, **_OPTS)
def task_processing(tasks, pos, radius, out):
    """out[b, l] = min(1, (1/N) sum_i max(0, 1 - |x_i - x_l| / radius)) (docs/model.md, task 3)."""
    B, K, _ = tasks.shape
    N = pos.shape[1]
    for b in nb.prange(B):
        for l in range(K):
            acc = 0.0
            for i in range(N):
                dx = pos[b, i, 0] - tasks[b, l, 0]
                dy = pos[b, i, 1] - tasks[b, l, 1]
                w = 1.0 - math.sqrt(dx * dx + dy * dy) / radius
                acc += w if w > 0.0 else 0.0
            v = acc / N if N > 0 else 0.0
            out[b, l] = v if v < 1.0 else 1.0


@nb.njit(**_OPTS)
def stream_keys(seeds, stream_term, step_g, out):
    """out[b] = mix(mix(mix(seed_b + G) ^ stream_term) + step_g[b]) — the keys of
    :func:`drake_mfc.core.rng.keys` with ``stream_term = stream * G`` and ``step_g = step * G``."""
    for b in range(seeds.shape[0]):
        out[b] = _mix(_mix(_mix(seeds[b] + _G) ^ stream_term) + step_g[b])


# -- small inputs run serially ---------------------------------------------
# A parallel kernel pays for waking its worker threads on every call (tens of
# microseconds, far more when other processes hold the cores). One swarm of a
# few hundred agents is less work than that (the Drake diagram calls the
# potential field 100 times per epoch at B = 1), so below SERIAL_BELOW work
# units (pairs or elements) each kernel runs a serial compilation of the same
# function: identical arithmetic, no thread hand-off.
SERIAL_BELOW = 50_000


def _serial_twin(kernel):
    import types

    f = kernel.py_func
    g = types.FunctionType(f.__code__, f.__globals__, f.__name__ + "_serial", f.__defaults__, f.__closure__)
    g.__qualname__ = f.__qualname__ + "_serial"      # its own numba cache file
    return nb.njit(**_OPTS)(g)


class _Dispatch:
    """Calls the parallel kernel, or its serial twin when ``work(*args) < SERIAL_BELOW``."""

    def __init__(self, kernel, work):
        self.parallel, self.serial, self.work = kernel, _serial_twin(kernel), work
        self.__doc__, self.__name__ = kernel.__doc__, kernel.__name__
        self.py_func = kernel.py_func

    def __call__(self, *args):
        return (self.serial if self.work(*args) < SERIAL_BELOW else self.parallel)(*args)


_pairs = lambda a, *_: a.shape[0] * a.shape[1] * a.shape[1]          # noqa: E731  [B, N(, D)] -> B N^2
_size = lambda a, *_: a.size                                           # noqa: E731
velocity_2d = _Dispatch(velocity_2d, _pairs)
velocity_brute = _Dispatch(velocity_brute, _pairs)
min_dist2 = _Dispatch(min_dist2, _pairs)
offending = _Dispatch(offending, _pairs)
euler_clip = _Dispatch(euler_clip, _size)
add_clip = _Dispatch(add_clip, _size)
aggregation_reward = _Dispatch(aggregation_reward, _size)
bin_histogram = _Dispatch(bin_histogram, _size)
draw_gaussian = _Dispatch(draw_gaussian, _size)
normal_bits = _Dispatch(normal_bits, lambda keys, out: out.size)
task_processing = _Dispatch(task_processing, lambda tasks, pos, *_: pos.size * tasks.shape[1])
