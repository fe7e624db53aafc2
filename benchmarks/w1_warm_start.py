"""Would reusing the previous epoch's solution make formation's exact W1
faster? A shortest-augmenting-path assignment solver (Hungarian, numba, exact:
it must give POT's value to 1e-9) started cold (row and column reductions) or
warm (the previous epoch's row potentials of the same swarm, columns by
c-transform), against POT's network simplex (drake_mfc.core.transport), on the
W1 problems of a formation episode of the shipped policy (N = 300 agents
against 300 fresh target samples per epoch).

    python benchmarks/w1_warm_start.py [--epochs 100]

The targets are fresh samples every epoch, so only the agents' side of the
previous solution carries over; the table shows whether that pays.
"""
from __future__ import annotations

import argparse
import math
import time

import numba as nb
import numpy as np

from drake_mfc.env.swarm import SwarmEnv
from drake_mfc.env.evaluate import resolve_controller
from drake_mfc.scenario import Scenario
from drake_mfc.core.transport import w1_single

@nb.njit(cache=True, nogil=True)
def assign(x, y, u, warm, match_row):
    """Min-cost perfect matching of x[n,D] to y[n,D] (Euclidean cost), shortest
    augmenting paths (Hungarian) from row potentials u (warm) or row minima.
    Returns the sum of matched costs; u is updated in place."""
    n, D = x.shape
    c = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(D):
                t = x[i, k] - y[j, k]
                s += t * t
            c[i, j] = math.sqrt(s)
    INF = np.inf
    if not warm:
        for i in range(n):
            m = INF
            for j in range(n):
                if c[i, j] < m:
                    m = c[i, j]
            u[i] = m
    v = np.empty(n)
    col_row = np.full(n, -1)          # row matched to column
    row_col = np.full(n, -1)
    for j in range(n):
        m = INF; am = -1
        for i in range(n):
            r = c[i, j] - u[i]
            if r < m:
                m = r; am = i
        v[j] = m
        if row_col[am] < 0:
            row_col[am] = j; col_row[j] = am
    minv = np.empty(n)
    way = np.empty(n, np.int64)
    used = np.empty(n, np.bool_)
    for i in range(n):
        if row_col[i] >= 0:
            continue
        # Dijkstra from free row i over columns (reduced costs)
        for j in range(n):
            minv[j] = INF; used[j] = False; way[j] = -1
        i0 = i; j0 = -1
        # visited rows tracked via columns' matched rows; root row i
        while True:
            delta = INF; j1 = -1
            for j in range(n):
                if not used[j]:
                    cur = c[i0, j] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur; way[j] = j0
                    if minv[j] < delta:
                        delta = minv[j]; j1 = j
            # update potentials: root row and rows of used columns get +delta
            u[i] += delta
            for j in range(n):
                if used[j]:
                    u[col_row[j]] += delta; v[j] -= delta
                else:
                    minv[j] -= delta
            used[j1] = True
            j0 = j1
            if col_row[j0] < 0:
                break
            i0 = col_row[j0]
        # augment along way
        while True:
            jp = way[j0]
            if jp < 0:
                col_row[j0] = i; row_col[i] = j0
                break
            r = col_row[jp]
            col_row[j0] = r; row_col[r] = j0
            j0 = jp
    total = 0.0
    for i in range(n):
        total += c[i, row_col[i]]
        match_row[i] = row_col[i]
    return total


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--epochs", type=int, default=100)
    a = p.parse_args()
    s = Scenario.load("diagrams/formation.yaml").replace(steps=a.epochs)
    env = SwarmEnv(s)
    ctl = resolve_controller("policies/formation", env)
    env.reset([0])
    ctl.reset(env)
    probs = []
    for t in range(a.epochs):
        y = s.task_obj.targets(env.seeds, t, s.space)
        probs.append((env.positions[0].numpy().copy(), y[0].numpy().copy()))
        env.step(ctl.act(env), need_reward=False)
    n = probs[0][0].shape[0]
    m = np.zeros(n, np.int64)
    assign(probs[0][0], probs[0][1], np.zeros(n), False, m)          # compile
    print(f"# exact W1 of {a.epochs} formation epochs (shipped policy, N = {n} vs {n} samples), ms per problem\n")
    print("| solver | ms | largest difference to POT |")
    print("|---|---|---|")
    t0 = time.perf_counter()
    ref = [w1_single(x, y) for x, y in probs]
    print(f"| POT network simplex | {1e3 * (time.perf_counter() - t0) / a.epochs:.2f} | 0 |")
    for warm in (False, True):
        u = np.zeros(n)
        t0 = time.perf_counter()
        vals = [assign(x, y, u, warm and k > 0, m) / n for k, (x, y) in enumerate(probs)]
        ms = 1e3 * (time.perf_counter() - t0) / a.epochs
        diff = max(abs(v - r) for v, r in zip(vals, ref))
        assert diff < 1e-9 and not math.isnan(diff)
        print(f"| Hungarian, {'warm (previous epoch)' if warm else 'cold'} | {ms:.2f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
