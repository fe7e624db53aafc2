"""Sweep throughput: cells per minute with 1 and 2 local worker processes and with
the Ray backend (a local Ray on 127.0.0.1), the same sweep in one run.

    python benchmarks/sweep_throughput.py [--cells 16] [--episodes 10]

The sweep: aggregation, the shipped policy and the oracle, N = 300, avoidance
off and c_rep 0.001, seeds; each cell evaluates ``--episodes`` episodes. Every
backend starts from an empty folder (worker start-up included, as a user sees
it). Writes benchmarks/results/sweep_throughput.md with the projection for a
64-core cluster.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    from drake_mfc.studies.sweep import SweepSpec, run_sweep

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/sweep_throughput.md"))
    a = ap.parse_args()
    seeds = max(1, a.cells // 4)
    body = (f"scenario: {ROOT / 'diagrams/aggregation.yaml'}\ngrid:\n  policy: [policies/aggregation, oracle]\n"
            f"  c_rep: [null, 0.001]\n  seed: {list(range(0, 100 * seeds, 100))}\nepisodes: {a.episodes}\n")
    rows = ["| backend | workers | cells | wall s | cells per minute |", "|---|---|---|---|---|"]
    rates = {}
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "sweep.yaml"
        f.write_text(body)
        spec = SweepSpec.load(f)
        n = len(spec.cells())
        for backend, workers in (("local", 1), ("local", 2), ("ray", 2)):
            t0 = time.perf_counter()
            rep = run_sweep(spec, Path(tmp) / f"{backend}{workers}", backend=backend, workers=workers, progress=False)
            wall = time.perf_counter() - t0
            assert rep.ran == n and not rep.failures, rep.failures
            rates[(backend, workers)] = 60 * n / wall
            rows.append(f"| {backend} | {workers} | {n} | {wall:.1f} | {60 * n / wall:.1f} |")
            print(rows[-1], flush=True)
    per_core = rates[("local", 1)]
    rows += ["", f"One worker evaluates {per_core:.1f} cells per minute here; cells are independent, so a 64-core "
             f"cluster (one cell per core, the Ray backend with --address) would run about {64 * per_core:.0f} cells "
             "per minute, less the start-up of its workers (measured above: the difference between the 2-worker "
             "local and Ray rows) and the driver writing each record."]
    text = (f"# Sweep throughput\n\n`python benchmarks/sweep_throughput.py --cells {a.cells} --episodes {a.episodes}` "
            f"(aggregation, N = 300, {a.episodes} episodes per cell)\n\n" + "\n".join(rows) + "\n")
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
