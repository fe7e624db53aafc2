"""Environment throughput: swarm-steps per second of the batched SwarmEnv for
each task at N = 300 and B in {1, 16, 64, 256}, with and without collision
avoidance, against a straightforward per-swarm NumPy loop measured in the
same run; and potential-field pair interactions per second.

    python benchmarks/env_throughput.py            # full table (a few minutes)
    python benchmarks/env_throughput.py --quick    # fewer sizes, for a smoke run

A swarm-step is one decision epoch of one swarm: drawing every agent's move
from random decision rules, the task's reward and the move (with avoidance:
the 100 Euler substeps of the potential field).
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import time

import numba as nb
import numpy as np
import ot
import torch

from drake_mfc.core.avoidance import Avoidance, velocities
from drake_mfc.env.swarm import MFCView, SwarmEnv
from drake_mfc.scenario import Scenario
from drake_mfc.core.space import Space
from drake_mfc.core.tasks import task_names

N = 300


# ---------------------------------------------------------------- baseline
class NumpySwarm:
    """The straightforward version: one swarm at a time, NumPy, a Generator."""

    def __init__(self, task: str, seed: int, avoid: bool):
        self.task, self.g, self.avoid = task, np.random.default_rng(seed), avoid
        self.x = self.g.uniform(-2, 2, (N, 2))
        while avoid:                          # redraw agents closer than 0.1 to an earlier one
            d = np.linalg.norm(self.x[:, None] - self.x[None], axis=-1)
            bad = np.tril(d <= 0.1, -1).any(axis=1)
            if not bad.any():
                break
            self.x[bad] = self.g.uniform(-2, 2, (int(bad.sum()), 2))
        self.tasks = np.zeros((5, 4))

    def step(self, raw: np.ndarray) -> float:
        x, g = self.x, self.g
        hist, _, _ = np.histogram2d(x[:, 0], x[:, 1], bins=6, range=[[-2, 2], [-2, 2]])
        _ = hist.ravel() / N                                   # the observation
        a = np.clip(raw.reshape(36, 4), -1, 1)
        ix = np.clip(np.floor((x + 2) / (4 / 6)), 0, 5).astype(int)
        b = ix[:, 0] * 6 + ix[:, 1]
        mu, var = 0.2 * a[b, :2], np.maximum(0.125 * (a[b, 2:] + 1), 1e-6)
        u = mu + np.sqrt(var) * g.standard_normal((N, 2))
        n = np.linalg.norm(u, axis=1, keepdims=True)
        u = u * np.minimum(1, 0.2 / np.maximum(n, 1e-300))
        if self.task == "aggregation":
            r = -np.linalg.norm(x - x.mean(0), axis=1).mean() - 0.3 * np.linalg.norm(u, axis=1).mean()
        elif self.task in ("formation", "moving_gaussian"):
            if self.task == "formation":
                y = np.where(g.uniform(size=(N, 1)) < 0.5, 1.0, -1.0) * np.array([1.0, 0.0])
            else:
                y = np.zeros((N, 2))
            y = y + math.sqrt(0.05) * g.standard_normal((N, 2))
            r = -ot.emd2(np.full(N, 1 / N), np.full(N, 1 / N), ot.dist(x, y, metric="euclidean"))
        else:
            act = self.tasks[:, 3] > 0
            d = np.linalg.norm(self.tasks[:, None, :2] - x[None], axis=-1)
            dl = np.minimum(1, np.maximum(0, 1 - 2 * d).mean(1)) * act
            r = np.minimum(dl, self.tasks[:, 2]).sum()
            self.tasks[:, 2] -= dl
            self.tasks[self.tasks[:, 2] <= 0] = 0
            for _ in range(min(g.poisson(0.4), 5 - int((self.tasks[:, 3] > 0).sum()))):
                k = int(np.argmin(self.tasks[:, 3]))
                self.tasks[k] = [*g.uniform(-2, 2, 2), 10.0, 1.0]
        tgt = np.clip(x + u, -2, 2)
        if not self.avoid:
            self.x = tgt
        else:
            for _ in range(100):
                self.x = np.clip(self.x + 0.02 * numpy_velocity(self.x, tgt, 0.01), -2, 2)
        return r


def numpy_velocity(x, tgt, c_rep):
    """Dense per-swarm potential field (O(N^2) memory)."""
    diff = x[:, None, :] - x[None, :, :]
    d = np.linalg.norm(diff, axis=-1)
    np.fill_diagonal(d, np.inf)
    near = (d <= 1.0) & (d > 0)
    ds = np.where(near, d, 1.0)
    w = np.where(near, (1 / ds - 1) / ds ** 3, 0.0)
    return 1.5 * ((tgt - x) + c_rep * (w[..., None] * diff).sum(1))


def best_of(repeats: int, f, *args) -> float:
    """The best of a few runs: other tenants of the machine only ever slow a run down."""
    return max(f(*args) for _ in range(repeats))


def baseline_rate(task: str, avoid: bool, swarms: int, steps: int) -> float:
    sw = [NumpySwarm(task, s, avoid) for s in range(swarms)]
    raw = np.random.default_rng(0).uniform(-1, 1, (steps, 144))
    sw[0].step(raw[0])
    t0 = time.perf_counter()
    for k in range(steps):
        for s in sw:
            s.step(raw[k])
    return swarms * steps / (time.perf_counter() - t0)


# ---------------------------------------------------------------- ours
def env_rate(task: str, B: int, avoid: bool, steps: int, profile: dict | None = None) -> float:
    s = Scenario(task=task, agents=N, name=task)
    if avoid:
        s = s.with_options(c_rep=0.01)
    view = MFCView(SwarmEnv(s))
    view.reset(list(range(B)))
    g = torch.Generator().manual_seed(0)
    raws = [torch.rand((B, 144), generator=g, dtype=torch.float64) * 2 - 1 for _ in range(steps + 1)]
    view.step(raws[0])                       # warm-up (numba compilation, thread pools)
    t0 = time.perf_counter()
    for k in range(steps):
        view.step(raws[k + 1])
    return B * steps / (time.perf_counter() - t0)


def pair_rate(B: int, reps: int) -> tuple[float, float, float]:
    """Pairs/s of one avoidance substep's velocities: without and with the
    minimal-distance pass, and of the dense per-swarm NumPy version."""
    sp, av = Space(), Avoidance()
    x = sp.uniform(torch.rand((B, N, 2), dtype=torch.float64, generator=torch.Generator().manual_seed(1)))
    pairs = B * N * (N - 1)
    rates = []
    for want_min in (False, True):
        velocities(x, x, av, sp, want_min)
        t0 = time.perf_counter()
        for _ in range(reps):
            velocities(x, x, av, sp, want_min)
        rates.append(pairs * reps / (time.perf_counter() - t0))
    xn = x.numpy()
    t0 = time.perf_counter()
    for b in range(min(B, 8)):
        numpy_velocity(xn[b], xn[b], 0.01)
    base = min(B, 8) * N * (N - 1) / (time.perf_counter() - t0)
    return rates[0], rates[1], base


def formation_breakdown(B: int, steps: int) -> dict:
    """Where a formation step's time goes: exact W1 (POT) vs everything else."""
    from drake_mfc.core import transport
    s = Scenario(task="formation", agents=N, name="formation")
    env = SwarmEnv(s)
    view = MFCView(env)
    view.reset(list(range(B)))
    raw = torch.zeros((B, 144), dtype=torch.float64)
    view.step(raw)
    w1_time = 0.0
    orig = transport.w1

    def timed(x, y):
        nonlocal w1_time
        t = time.perf_counter()
        r = orig(x, y)
        w1_time += time.perf_counter() - t
        return r

    import drake_mfc.core.tasks.formation as fm
    fm.transport.w1 = timed
    try:
        t0 = time.perf_counter()
        for _ in range(steps):
            view.step(raw)
        total = time.perf_counter() - t0
    finally:
        fm.transport.w1 = orig
    return {"total_ms_per_step": 1e3 * total / steps, "w1_ms_per_step": 1e3 * w1_time / steps,
            "w1_ms_per_swarm": 1e3 * w1_time / steps / B}


@nb.njit(fastmath={"reassoc", "contract", "arcp"}, error_model="numpy")
def _sqrt_div_row(x, c):
    acc = 0.0
    for j in range(x.shape[0]):
        acc += 1.0 / math.sqrt(x[j] + c)
    return acc


@nb.njit(parallel=True)
def _sqrt_div_peak(x, reps, out):
    for t in nb.prange(out.shape[0]):
        acc = 0.0
        for r in range(reps):
            acc += _sqrt_div_row(x, 1.0 + r * 1e-9 + t)
        out[t] = acc


def machine_bound() -> float:
    """Measured limit of this pair loop: a pair needs one square root and one
    division (the ~15 other flops hide behind them), so time a vectorised loop
    of nothing but ``1 / sqrt(.)`` on L1-resident data on every core."""
    x = np.random.default_rng(0).uniform(0.1, 1.0, N)
    threads = nb.get_num_threads()
    out = np.empty(threads)
    _sqrt_div_peak(x, 10, out)
    reps = 20000
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        _sqrt_div_peak(x, reps, out)
        best = max(best, threads * reps * x.shape[0] / (time.perf_counter() - t0))
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="B in {1, 16} only and fewer steps")
    ap.add_argument("--tasks", nargs="*", default=task_names())
    args = ap.parse_args()
    sizes = [1, 16] if args.quick else [1, 16, 64, 256]
    print(f"# drake_mfc env throughput, N = {N}, torch {torch.__version__}, {platform.processor() or platform.machine()}, "
          f"{torch.get_num_threads()} torch threads")
    bound = machine_bound()
    print(f"# machine limit for the pair loop (one sqrt + one division per pair, vectorised, "
          f"{nb.get_num_threads()} threads): {bound / 1e9:.2f} G pairs/s")
    print()
    print("| task | avoidance | per-swarm NumPy loop | " + " | ".join(f"B = {b}" for b in sizes) + " | best / loop |")
    print("|---|---|---|" + "---|" * len(sizes) + "---|")
    for task in args.tasks:
        for avoid in (False, True):
            reps = 1 if avoid else 3
            base = best_of(reps, baseline_rate, task, avoid, 2 if avoid else 8, 1 if avoid else 10)
            rates = []
            for B in sizes:
                work = B * (100 if avoid else 1) * (5 if task in ("formation", "moving_gaussian") else 1)
                steps = max(1, min(20, int(2000 / work)))
                rates.append(best_of(reps, env_rate, task, B, avoid, steps))
            fmt = lambda r: f"{r:,.0f}" if r >= 100 else f"{r:.2f}"  # noqa: E731
            print(f"| {task} | {'on' if avoid else 'off'} | {fmt(base)} | "
                  + " | ".join(fmt(r) for r in rates) + f" | {max(rates) / base:.1f}x |", flush=True)
    print()
    fast, with_min, base = pair_rate(64, 3 if args.quick else 20)
    share = f", {100 * fast / bound:.0f}% of the bound" if bound else ""
    print(f"potential-field pairs/s, one substep, B = 64, N = {N}: drake_mfc {fast / 1e9:.3f} G/s{share} "
          f"({with_min / 1e9:.3f} G/s with the minimal-distance pass that evaluation adds); "
          f"dense per-swarm NumPy {base / 1e9:.3f} G/s ({fast / base:.0f}x)")
    Bf = 16 if args.quick else 64
    runs = [formation_breakdown(Bf, 3) for _ in range(3)]
    fb = min(runs, key=lambda r: r["total_ms_per_step"])            # best of 3, like the table
    print(f"formation step, B = {Bf} (best of 3, its own run; zero decision rules, W1 timed): "
          f"{fb['total_ms_per_step']:.1f} ms per step = {1e3 * Bf / fb['total_ms_per_step']:,.0f} swarm-steps/s, "
          f"of which exact W1 {fb['w1_ms_per_step']:.1f} ms ({100 * fb['w1_ms_per_step'] / fb['total_ms_per_step']:.0f}%), "
          f"{fb['w1_ms_per_swarm']:.2f} ms per swarm (POT network simplex, thread pool over swarms); the spread of "
          f"the 3 runs: {min(r['total_ms_per_step'] for r in runs):.1f} .. {max(r['total_ms_per_step'] for r in runs):.1f} ms")


if __name__ == "__main__":
    main()
