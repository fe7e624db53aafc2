"""Returns of the built-in controllers on every task: N = 300, 100 episodes
(seeds 0..99), closed loop, no avoidance; mean +- 95% interval, and the
oracle's normalised score (J - J_zero) / (J_oracle - J_zero) of ``random``.

    python benchmarks/controller_returns.py [--episodes 100]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from drake_mfc.env.evaluate import evaluate
from drake_mfc.scenario import Scenario
from drake_mfc.core.tasks import task_names

ROOT = Path(__file__).resolve().parent.parent


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args()
    print("| task | zero | random | oracle | oracle wall time |")
    print("|---|---|---|---|---|")
    for task in task_names():
        base = Scenario.load(ROOT / "diagrams" / f"{task}.yaml")
        cells, wall = [], 0.0
        for policy in ("zero", "random", "oracle"):
            t0 = time.perf_counter()
            m = evaluate(base.with_options(policy=policy), episodes=args.episodes, progress=False).metrics()
            wall = time.perf_counter() - t0
            cells.append(f"{m['return']['mean']:.2f} +- {m['return']['ci95']:.2f}")
        print(f"| {task} | " + " | ".join(cells) + f" | {wall:.0f} s |", flush=True)


if __name__ == "__main__":
    main()
