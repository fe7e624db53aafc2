"""Time of one exact W1 (uniform weights, Euclidean cost) in the two ways
drake_mfc can call POT: ``ot.emd2`` and the direct call to its C++ network
simplex that ``transport.w1_single`` makes (same value bit for bit).

    python benchmarks/investigations/w1_solver.py [--repeats 300]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import ot

from drake_mfc.core import transport


def _emd2(x, y):
    n, s = len(x), len(y)
    return ot.emd2(np.full(n, 1 / n), np.full(s, 1 / s), ot.dist(x, y, metric="euclidean"),
                   numItermax=transport.NUM_ITER_MAX)


def _time(fn, pairs) -> float:
    t = time.perf_counter()
    for x, y in pairs:
        fn(x, y)
    return (time.perf_counter() - t) / len(pairs) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=300, help="problems per size (default 300)")
    args = ap.parse_args()
    g = np.random.default_rng(0)
    print("| agents x samples | ot.emd2 ms | w1_single ms | speed-up | same value |")
    print("|---|---|---|---|---|")
    for n, s in [(300, 50), (300, 300), (50, 50), (1000, 50)]:
        pairs = [(g.uniform(-2, 2, (n, 2)), g.normal(0, 0.5, (s, 2))) for _ in range(args.repeats)]
        same = all(_emd2(x, y) == transport.w1_single(x, y) for x, y in pairs[:50])
        # interleave the two so that load changes on a shared machine hit both
        a = b = 0.0
        for half in (pairs[::2], pairs[1::2]):
            a += _time(_emd2, half) / 2
            b += _time(transport.w1_single, half) / 2
        print(f"| {n} x {s} | {a:.3f} | {b:.3f} | {a / b:.2f}x | {same} |")


if __name__ == "__main__":
    main()
