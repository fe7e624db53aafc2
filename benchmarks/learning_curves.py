"""Learning curves as the paper's figure shows them: mean +- std over seeds of
the episode return vs environment steps, MFC (PPO on the histogram MDP) and
MARL runs, from the committed progress logs.

    python benchmarks/learning_curves.py [--out benchmarks/results/learning_curves.png]

Reads ``benchmarks/results/curves/<task>/mfc_seed<k>.csv`` and
``benchmarks/results/curves/<task>/marl_N<n>_seed<k>.csv`` (copies of
``progress.csv`` of ``drake-mfc train`` runs; see scripts/train_curves.sh) and
prints, per run group, the final mean return (mean +- std over seeds).
``marl_N<n>_steps<S>_seed<k>.csv`` are longer MARL runs (e.g. as many steps as
the MFC runs: the same-budget comparison); they are drawn in the top row and
the bottom row shows the first steps of the short (200k-step) MARL runs.
"""
from __future__ import annotations

import argparse
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from curve_runs import RUN, parse_run, run_label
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
    # top row: the whole runs; bottom row: the first steps, where the MARL runs live
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.2 * len(tasks), 6.4), squeeze=False)
    print("| task | run | seeds | steps | final mean return (mean +- std over seeds) |")
    print("|---|---|---|---|---|")
    logs = {task: defaultdict(list) for task in tasks}
    for task in tasks:
        for f in sorted(Path(a.logs, task).glob("*.csv")):
            m = re.fullmatch(rf"({RUN})_seed\d+\.csv", f.name)
            if m:
                logs[task][m.group(1)].append(read_progress(f))
    order = parse_run            # MFC first, then MARL by N, a longer run after the short one
    longer = lambda g: parse_run(g)[1] > 0                                  # noqa: E731
    names = sorted({g for groups in logs.values() for g in groups}, key=order)
    # one colour per N (MFC, MARL N = n); a longer run of the same N is drawn dashed in its colour
    ns = list(dict.fromkeys(parse_run(g)[0] for g in names))
    colour = {g: f"C{ns.index(parse_run(g)[0])}" for g in names}
    for col, task in enumerate(tasks):
        ax, zoom = axes[0][col], axes[1][col]
        groups = logs[task]
        short = max((min(r[-1]["steps"] for r in runs) for g, runs in groups.items()
                     if g != "mfc" and not longer(g)), default=0)
        for name in sorted(groups, key=order):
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
            lw = 1.4 if name == "mfc" else 1.0
            ls = "--" if longer(name) else "-"
            ax.plot(grid, mean, lw=lw, ls=ls, label=run_label(name), color=colour[name])
            ax.fill_between(grid, mean - std, mean + std, alpha=0.2, color=colour[name])
            if short:      # the bottom row shows every run over the MARL runs' length
                zgrid = np.linspace(0, min(short, steps), 200)
                zm, zs = np.interp(zgrid, grid, mean), np.interp(zgrid, grid, std)
                zoom.plot(zgrid, zm, lw=lw, ls=ls, label=run_label(name), color=colour[name])
                zoom.fill_between(zgrid, zm - zs, zm + zs, alpha=0.2, color=colour[name])
            spread = f"+- {std[-1]:.2f}" if len(runs) > 1 else "(one seed)"
            print(f"| {task} | {run_label(name)} | {len(runs)} | {steps:,} | {mean[-1]:.2f} {spread} |")
        ax.set_title(f"{task} (mean +- std over seeds)", fontsize=10)
        if short:
            zoom.set_title(f"{task}: first {short:,} steps", fontsize=9)
            zoom.set_xlim(0, short)
            zoom.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        else:
            zoom.set_title(f"{task}: no MARL runs yet", fontsize=9)
            zoom.axis("off")
        zoom.set_xlabel("environment steps")
        for a_ in (ax, zoom):
            a_.grid(alpha=0.3)
        ax.set_xlabel("environment steps")
    for row in axes:
        row[0].set_ylabel("training return (sampled actions)")
    handles = {}
    for a_ in axes.ravel():
        for h, lab in zip(*a_.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=len(handles), fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(a.out, dpi=110)
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
