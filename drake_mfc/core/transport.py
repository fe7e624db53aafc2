"""Exact Wasserstein-1 distances between point clouds (POT's network simplex).

W1 uses the Euclidean ground cost (not squared) and uniform weights, as docs/model.md
requires for the formation and moving-Gaussian rewards. POT's solver releases
the GIL, so a batch is spread over a small thread pool of as many threads as
torch is given (``torch.get_num_threads()``, at most 8): ``OMP_NUM_THREADS=1``
or ``torch.set_num_threads(1)`` (a sweep's cells) keeps the W1 on one core too.

``w1_single`` calls POT's C++ network simplex (``emd_c``, the solver behind
``ot.emd2``) directly with the same inputs ``ot.emd2`` would pass it, which
gives the same value bit for bit without ``ot.emd2``'s backend dispatch
(5-50% depending on size, 11% for 300 x 50; ``benchmarks/investigations/w1_solver.py``).
POT is pinned in constraints.txt; a test checks the value against ``ot.emd2``.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

_POOL: ThreadPoolExecutor | None = None
NUM_ITER_MAX = 10_000_000
MAX_THREADS = 8


def pool_size() -> int:
    """Threads a batch of W1 problems runs on: torch's thread count, 1 to ``MAX_THREADS``."""
    return max(1, min(MAX_THREADS, torch.get_num_threads()))


def _pool(size: int) -> ThreadPoolExecutor:
    """The pool of ``size`` threads (rebuilt when torch's thread count changed)."""
    global _POOL
    if _POOL is None or _POOL._max_workers != size:
        if _POOL is not None:
            _POOL.shutdown(wait=False)
        _POOL = ThreadPoolExecutor(max_workers=size, thread_name_prefix="drake_mfc-w1")
    return _POOL


def w1_single(x: np.ndarray, y: np.ndarray) -> float:
    """Exact W1 between uniform empirical measures on ``x [N, D]`` and ``y [S, D]``."""
    import ot                       # here, not at import: POT costs 1.3 s, and most commands never call it
    from ot.lp.emd_wrap import check_result, emd_c

    a = np.full(x.shape[0], 1.0 / x.shape[0])
    b = np.full(y.shape[0], 1.0 / y.shape[0])
    b = b * a.sum(0) / b.sum(0, keepdims=True)       # ot.emd2's mass equalisation
    cost = np.asarray(ot.dist(x, y, metric="euclidean"), dtype=np.float64, order="C")
    _, value, _, _, code = emd_c(a, b, cost, NUM_ITER_MAX, 1, None, None)
    check_result(code)                                # raises/warns exactly as ot.emd2 does
    return float(value)


def w1(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Batched exact W1 ``[B]`` between ``x [B, N, D]`` and ``y [B, S, D]`` (float64)."""
    xn = x.detach().cpu().to(torch.float64).numpy()
    yn = y.detach().cpu().to(torch.float64).numpy()
    size = pool_size()
    if xn.shape[0] == 1 or size == 1:
        vals = [w1_single(a, b) for a, b in zip(xn, yn)]
    else:
        vals = list(_pool(size).map(w1_single, xn, yn))
    return torch.tensor(vals, dtype=torch.float64, device=x.device)


def assignment(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Optimal assignment for equal sizes under Euclidean cost: ``perm`` with
    agent i sent to ``y[perm[i]]`` (an exact W1 plan is a permutation then)."""
    import ot
    from scipy.optimize import linear_sum_assignment

    cost = ot.dist(x, y, metric="euclidean")
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(x.shape[0], dtype=np.int64)
    perm[rows] = cols
    return perm
