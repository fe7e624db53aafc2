"""Normalised scores (J - J_zero) / (J_oracle - J_zero) of the built-in
controllers (zero, random, rules, oracle) and the shipped policy of every
scenario over the same episodes (seeds 0..K-1, N = 300, closed loop, no
avoidance), with a 95% interval from a paired bootstrap over episodes.

    python benchmarks/policy_scores.py [--episodes 100] [--tasks ...] [--marl runs/curves]

``--tasks`` takes scenario names (``diagrams/<name>.yaml``, shipped policy
``policies/<name>``): aggregation, formation, moving_gaussian, task_allocation,
task_allocation_slots. ``rules`` is the action-class reference (observation
only, per-bin decision rules; drake_mfc/env/controllers.py), ``oracle`` the
full-information reference.

The policy acts with the mean of its Gaussian (deterministic decision rules;
the agents' moves are still drawn from them). Prints a Markdown table.

``--marl DIR`` also scores, on the same N = 300 episodes, every MARL policy
``DIR/<task>/marl_N<n>[_steps<S>]/policy.safetensors`` (written by scripts/train_curves.sh):
a MARL policy is one per-agent network, so it runs at any N, and this compares
MFC and MARL on the swarm size of interest rather than each on its own N.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from curve_runs import parse_run

from drake_mfc.env.evaluate import evaluate, shipped_policies
from drake_mfc.scenario import Scenario


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--bootstrap", type=int, default=2000)
    p.add_argument("--marl", default=None, metavar="DIR",
                   help="also score the MARL policies DIR/<task>/marl_N<n>/policy.safetensors")
    a = p.parse_args()
    have = {q.split("/")[1] for q in shipped_policies()}
    tasks = a.tasks or sorted(have)
    print(f"# Scores, N = 300, {a.episodes} episodes (seeds 0..{a.episodes - 1}), return mean +- 95% CI\n")
    print("| scenario | controller | return | score (95% CI) | wall time |")
    print("|---|---|---|---|---|")
    for task in tasks:
        s = Scenario.load(f"diagrams/{task}.yaml").with_options(avoidance=False)
        res = {}
        policies = [("random", "random"), ("rules", "rules"), ("oracle", "oracle"),
                    (f"policies/{task}", "shipped policy")]
        if a.marl:
            runs = [f for f in Path(a.marl, task).glob("marl_N*/policy.safetensors") if parse_run(f.parent.name)]
            for f in sorted(runs, key=lambda f: parse_run(f.parent.name)):
                n, steps = parse_run(f.parent.name)
                more = f", {steps / 1e6:g}M steps" if steps else ""
                policies.append((str(f), f"MARL (trained at N = {n}{more})"))
        for pol in ["zero"] + [q for q, _ in policies]:
            t0 = time.perf_counter()
            r = evaluate(s.replace(policy=pol, seed=0), episodes=a.episodes, progress=False)
            res[pol] = (r.returns, time.perf_counter() - t0, r.metrics()["return"]["ci95"])
        z, o = res["zero"][0], res["oracle"][0]
        rng = np.random.default_rng(0)         # per scenario: a row does not depend on --tasks
        fmt = lambda k: f"{res[k][0].mean():.2f} +- {res[k][2]:.2f}"          # noqa: E731
        print(f"| {task} | zero | {fmt('zero')} | 0 | {res['zero'][1]:.0f} s |")
        for pol, label in policies:
            j = res[pol][0]
            score = (j.mean() - z.mean()) / (o.mean() - z.mean())
            idx = rng.integers(0, len(j), (a.bootstrap, len(j)))
            boot = (j[idx].mean(1) - z[idx].mean(1)) / (o[idx].mean(1) - z[idx].mean(1))
            lo, hi = np.percentile(boot, [2.5, 97.5])
            print(f"| {task} | {label} | {fmt(pol)} | {score:.3f} ({lo:.3f} .. {hi:.3f}) | {res[pol][1]:.0f} s |",
                  flush=True)


if __name__ == "__main__":
    main()
