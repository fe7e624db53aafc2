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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, nargs="+", default=[10, 30], help="fleet sizes (default: 10 30)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/closed_loop_kernel.md"))
    a = ap.parse_args(argv)
    import torch

    torch.set_default_dtype(torch.float64)            # RotorPy then keeps float64 throughout, as the kernel
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.closedloop import windows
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
        w = windows(polys, stand, arena, qp)
        ref, s0, dt, K = w.ref, w.state0, float(w.tg[1]), w.K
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
