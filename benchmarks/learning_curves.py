"""Learning curves as the paper's figure shows them: mean +- std over seeds of
the episode return vs environment steps, MFC (PPO on the histogram MDP) and
MARL runs, from the committed progress logs.

    python benchmarks/learning_curves.py [--out benchmarks/results/learning_curves.png]

Reads ``benchmarks/results/curves/<task>/mfc_seed<k>.csv`` and
``benchmarks/results/curves/<task>/marl_N<n>_seed<k>.csv`` (copies of
``progress.csv`` of ``drake-mfc train`` runs; see scripts/train_curves.sh) and
prints, per run group, the final mean return (mean +- std over seeds).
"""
from __future__ import annotations

import argparse
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from drake_mfc.learn.run import read_progress

ROOT = Path(__file__).resolve().parents[1]


def smooth(y: np.ndarray, k: int = 5) -> np.ndarray:
    if len(y) < k:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = (c[k:] - c[:-k]) / k
    return np.concatenate((y[: k - 1], out))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--logs", default=str(ROOT / "benchmarks/results/curves"))
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/learning_curves.png"))
    a = p.parse_args()
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted(d.name for d in Path(a.logs).iterdir() if d.is_dir())
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
    print("| task | run | seeds | steps | final mean return (mean +- std over seeds) |")
    print("|---|---|---|---|---|")
    for ax, task in zip(axes[0], tasks):
        groups: dict[str, list] = defaultdict(list)
        for f in sorted(Path(a.logs, task).glob("*.csv")):
            m = re.match(r"(mfc|marl_N\d+)_seed(\d+)\.csv", f.name)
            if m:
                groups[m.group(1)].append(read_progress(f))
        for name in sorted(groups, key=lambda g: (g != "mfc", int(g[6:]) if g != "mfc" else 0)):
            runs = groups[name]
            steps = min(r[-1]["steps"] for r in runs)
            grid = np.linspace(0, steps, 200)
            ys = []
            for r in runs:
                x = np.array([row["steps"] for row in r if row["mean_return"] == row["mean_return"]])
                y = smooth(np.array([row["mean_return"] for row in r if row["mean_return"] == row["mean_return"]]))
                ys.append(np.interp(grid, x, y))
            ys = np.array(ys)
            mean, std = ys.mean(0), ys.std(0)
            label = "MFC (PPO)" if name == "mfc" else f"MARL N = {name[6:]}"
            ax.plot(grid, mean, lw=1.4 if name == "mfc" else 1.0, label=label)
            ax.fill_between(grid, mean - std, mean + std, alpha=0.2)
            print(f"| {task} | {label} | {len(runs)} | {steps:,} | {mean[-1]:.2f} +- {std[-1]:.2f} |")
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("episode return (training, sampled actions)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
