"""The closed-loop check's quadrotor flight: RotorPy's batched torch classes
against the compiled kernel that flies the same equations
(``drake_mfc/flight/planning/quadrotor.py``), in one run, on the flights the
check flies.

    python benchmarks/closed_loop_kernel.py [--drones 10 30]

For each fleet size: the default plan's pieces (the moving Gaussian's shipped
policy, 62 s; drones beyond the default ten fly copies of its pieces), cut into
the check's 2-s windows after 2-s warm-ups, so the batch is windows x drones;
each backend flies it once (the kernel after one call that loads or compiles
it). Prints and writes benchmarks/results/closed_loop_kernel.md: seconds of
each, their ratio, and the largest difference in position, motor command and
tilt between them (both in float64).
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def windows(polys, standing, arena, rate=100.0, window=2.0, warmup=2.0):
    """The reference and start state the check flies (as closedloop.fly builds them)."""
    import math

    from drake_mfc.flight.planning.closedloop import GRAVITY, reference
    from drake_mfc.flight.planning.quadrotor import crazyflie, rotmat_to_quat
    from drake_mfc.flight.timeline import flight_timeline

    _, qp = crazyflie()
    N, dt = len(polys), 1.0 / rate
    tl = flight_timeline(arena, max(p.duration for p in polys))
    G = int(math.ceil(tl["done"] * rate)) + 1
    wn, wu = int(round(window * rate)), int(round(warmup * rate))
    K = -(-G // wn)
    first = np.array([max(0, k * wn - wu) for k in range(K)])
    steps = wn + wu
    tt = np.minimum(first[:, None] + np.arange(steps)[None, :], G - 1) * dt
    ref = reference(polys, standing, arena, tt.reshape(-1)).reshape(3, K, steps, N, 3)
    ref = ref.transpose(0, 2, 1, 3, 4).reshape(3, steps, K * N, 3)
    f = ref[2, 0] + np.array([0.0, 0.0, GRAVITY])
    b3 = f / np.linalg.norm(f, axis=1, keepdims=True)
    b2 = np.cross(b3, np.array([1.0, 0.0, 0.0]))
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    s0 = np.zeros((K * N, 20))
    s0[:, 0:3], s0[:, 3:6] = ref[0, 0], ref[1, 0]
    s0[:, 6:10] = rotmat_to_quat(np.stack([np.cross(b2, b3), b2, b3], axis=-1))
    s0[:, 16:20] = np.sqrt(qp["mass"] * np.linalg.norm(f, axis=1) / 4 / qp["k_eta"])[:, None]
    return ref, s0, dt, K


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, nargs="+", default=[10, 30], help="fleet sizes (default: 10 30)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/closed_loop_kernel.md"))
    a = ap.parse_args(argv)
    import torch

    torch.set_default_dtype(torch.float64)            # RotorPy then keeps float64 throughout, as the kernel
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.flight.planning.quadrotor import crazyflie, fly_batch, fly_rotorpy
    from drake_mfc.scenario import Scenario

    arena, fleet = Arena.load(ROOT / "flight/arena.yaml"), Fleet.load(ROOT / "flight/crazyflies.yaml")
    plan = make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), arena, fleet, closed_loop=False)
    standing = np.array([fleet.robot(n).initial_position for n in fleet.names])
    model, qp = crazyflie()
    rows = []
    for n in a.drones:
        reps = -(-n // len(plan.polys))
        polys = (plan.polys * reps)[:n]
        stand = np.concatenate([standing + [0.0, 3.0 * k, 0.0] for k in range(reps)])[:n]
        ref, s0, dt, K = windows(polys, stand, arena)
        fly_batch(model, ref[:, :2], s0, dt)           # load (or compile) the kernel
        t0 = time.perf_counter()
        got = fly_batch(model, ref, s0, dt)
        t1 = time.perf_counter()
        torch.set_num_threads(1)
        want = fly_rotorpy(qp, ref, s0, dt)
        t2 = time.perf_counter()
        diff = [float(np.abs(x - y).max()) for x, y in zip(got, want)]
        rows.append((n, K * n, ref.shape[1], t2 - t1, t1 - t0, diff))
        print(f"{n} drones ({K} windows x {n} = {K * n} flights, {ref.shape[1]} steps): RotorPy {t2 - t1:.2f} s, "
              f"kernel {t1 - t0:.3f} s ({(t2 - t1) / (t1 - t0):.0f}x); largest difference: position {diff[0]:.1e} m, "
              f"motor {diff[2]:.1e} rad/s, tilt {diff[3]:.1e} deg", flush=True)
    lines = [f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
             f"{platform.python_version()}; torch {torch.__version__} (1 thread), numba kernel "
             f"(NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', 'all')})", "",
             "`python benchmarks/closed_loop_kernel.py`: the closed-loop check's windows of the default plan "
             "(2-s windows after 2-s warm-ups at 100 Hz), through RotorPy's BatchedMultirotor + BatchedSE3Control "
             "and through the kernel, float64 both", "",
             "| drones | flights (windows x drones) | steps | RotorPy (s) | kernel (s) | ratio | max position diff (m) "
             "| max motor diff (rad/s) |", "|---|---|---|---|---|---|---|---|"]
    for n, b, steps, tr, tk, d in rows:
        lines.append(f"| {n} | {b} | {steps} | {tr:.2f} | {tk:.3f} | {tr / tk:.0f}x | {d[0]:.1e} | {d[2]:.1e} |")
    Path(a.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
