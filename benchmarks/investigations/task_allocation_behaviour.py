"""What the task-allocation controllers do (README "Task allocation does not reach the bar").

    python benchmarks/investigations/task_allocation_behaviour.py [--episodes 1]

Episodes seeds 0.. of the scenario file (N = 300): for the shipped policy,
``zero`` and ``oracle``, the fraction of agents within 0.5 of an active task
(averaged over the epochs that have one) and the mean distance of the agents to
their centroid (averaged over epochs), and the return. Writes
benchmarks/results/task_allocation_behaviour.md.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from drake_mfc.env.swarm import SwarmEnv
from drake_mfc.env.evaluate import resolve_controller
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]


def behaviour(s: Scenario, policy: str, seeds: list[int]) -> tuple[float, float, float]:
    env = SwarmEnv(s)
    ctl = resolve_controller(policy, env)
    env.reset(seeds)
    ctl.reset(env)
    near, spread, ret = [], [], torch.zeros(len(seeds), dtype=torch.float64)
    for _ in range(env.horizon):
        x = env.positions
        tasks = env.task_state["tasks"]
        active = tasks[..., 3] > 0                                       # [B, 5]
        d = torch.cdist(x, tasks[..., :2])                               # [B, N, 5]
        d = torch.where(active[:, None, :], d, torch.full_like(d, np.inf))
        has = active.any(dim=1)
        if bool(has.any()):
            near.append(((d.min(dim=2).values <= 0.5).double().mean(dim=1))[has])
        spread.append(torch.linalg.vector_norm(x - x.mean(dim=1, keepdim=True), dim=2).mean(dim=1))
        ret += env.step(ctl.act(env)).reward
    return float(torch.cat(near).mean()), float(torch.cat(spread).mean()), float(ret.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/task_allocation_behaviour.md"))
    a = ap.parse_args()
    s = Scenario.load(ROOT / "diagrams/task_allocation.yaml")
    seeds = list(range(a.episodes))
    rows = ["| controller | agents within 0.5 of an active task | mean distance to the centroid | return |",
            "|---|---|---|---|"]
    for pol in ("policies/task_allocation", "zero", "oracle"):
        n, sp, r = behaviour(s, pol, seeds)
        rows.append(f"| {pol} | {100 * n:.0f}% | {sp:.2f} | {r:.2f} |")
        print(rows[-1], flush=True)
    text = (f"# Task allocation: what the controllers do\n\n`python benchmarks/investigations/task_allocation_behaviour.py "
            f"--episodes {a.episodes}` (seeds {seeds[0]}..{seeds[-1]}, N = {s.agents})\n\n" + "\n".join(rows) + "\n")
    Path(a.out).write_text(text)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
