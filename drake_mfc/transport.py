"""Exact Wasserstein-1 distances between point clouds (POT's network simplex).

W1 uses the Euclidean ground cost (not squared) and uniform weights, as SPEC
requires for the formation and moving-Gaussian rewards. POT's solver releases
the GIL, so a batch is spread over a small thread pool.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import ot
import torch

_POOL: ThreadPoolExecutor | None = None
NUM_ITER_MAX = 10_000_000


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)))
    return _POOL


def w1_single(x: np.ndarray, y: np.ndarray) -> float:
    """Exact W1 between uniform empirical measures on ``x [N, D]`` and ``y [S, D]``."""
    a = np.full(x.shape[0], 1.0 / x.shape[0])
    b = np.full(y.shape[0], 1.0 / y.shape[0])
    cost = ot.dist(x, y, metric="euclidean")
    return float(ot.emd2(a, b, cost, numItermax=NUM_ITER_MAX))


def w1(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Batched exact W1 ``[B]`` between ``x [B, N, D]`` and ``y [B, S, D]`` (float64)."""
    xn = x.detach().cpu().to(torch.float64).numpy()
    yn = y.detach().cpu().to(torch.float64).numpy()
    if xn.shape[0] == 1:
        vals = [w1_single(xn[0], yn[0])]
    else:
        vals = list(_pool().map(w1_single, xn, yn))
    return torch.tensor(vals, dtype=torch.float64, device=x.device)


def assignment(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Optimal assignment for equal sizes under Euclidean cost: ``perm`` with
    agent i sent to ``y[perm[i]]`` (an exact W1 plan is a permutation then)."""
    from scipy.optimize import linear_sum_assignment

    cost = ot.dist(x, y, metric="euclidean")
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(x.shape[0], dtype=np.int64)
    perm[rows] = cols
    return perm
