"""The training-only reward against the exact one (docs/training.md, "Training formation fast").

    python benchmarks/training_reward_approximation.py [--swarms 8] [--states 10] [--samples 50]

Formation and moving Gaussian, N = 300: along oracle and random rollouts
(``--swarms`` swarms each, ``--states`` states per rollout, every third epoch),
the exact W1 against 300 target samples (what evaluation reports) and against
``--samples`` samples (what ``--train-target-samples`` trains on), both exact
optimal transport. Prints the mean error (approximate - exact), the mean
absolute error, the correlation and the range of the exact rewards, and writes
benchmarks/results/training_reward_approximation.md.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from drake_mfc.learn.ppo import training_reward_pairs

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--swarms", type=int, default=8)
    ap.add_argument("--states", type=int, default=10)
    ap.add_argument("--samples", type=int, default=50)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/training_reward_approximation.md"))
    a = ap.parse_args()
    lines = [f"`python benchmarks/training_reward_approximation.py --swarms {a.swarms} --states {a.states} "
             f"--samples {a.samples}` ({a.swarms} swarms x {a.states} states x 2 controllers per task)", "",
             "| task | mean error | mean absolute error | correlation | exact reward range |", "|---|---|---|---|---|"]
    for task in ("formation", "moving_gaussian"):
        ex, apx = training_reward_pairs(task, a.swarms, a.states, a.samples)
        d = apx - ex
        lines.append(f"| {task} | {d.mean():+.3f} | {np.abs(d).mean():.3f} | {np.corrcoef(ex, apx)[0, 1]:.4f} | "
                     f"{ex.min():.2f} .. {ex.max():.2f} |")
        print(lines[-1], flush=True)
    text = "# Training-only reward against the exact W1\n\n" + "\n".join(lines) + "\n"
    Path(a.out).write_text(text)
    print(text)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
