"""Where a task-allocation controller loses: travel or spread. Per epoch with
an active task, over validation episodes (seeds 1000.. by default):

- the agents' mean processing weight max(0, 1 - |x - nearest task| / radius),
- the fraction of agents within the radius of an active task and their mean
  distance to it,
- for the tasks that hold at least 5 agents within the radius, those agents'
  mean distance by the task's offset from its bin's centre (the larger and
  the smaller of |offset_x|, |offset_y|).

    python benchmarks/investigations/task_allocation_spread.py diagrams/task_allocation_slots.yaml rules oracle \
        [policies/task_allocation_slots] [--episodes 20] [--rules-own-variance 1e-6]

The numbers of RESULTS.md ("the agents lose value mostly by spreading") are
its output.
"""
import argparse
import math

import torch

from drake_mfc.env.swarm import SwarmEnv
from drake_mfc.env.evaluate import resolve_controller
from drake_mfc.scenario import Scenario

EDGES = (0.0, 0.08, 0.16, 0.25, 0.34)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenario")
    p.add_argument("policies", nargs="+")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--rules-own-variance", type=float, default=None,
                   help="run 'rules' with this own-bin variance (1e-6: the slots rules before it jittered)")
    a = p.parse_args()
    torch.set_num_threads(1)
    s = Scenario.load(a.scenario).with_options(avoidance=False)
    if s.task != "task_allocation":
        p.error(f"{a.scenario}: task {s.task}; this measures task allocation")
    radius = s.task_obj.radius
    for name in a.policies:
        env = SwarmEnv(s)
        if name == "rules" and a.rules_own_variance is not None:
            from drake_mfc.env.controllers import Rules
            ctl = Rules(env, own_variance=a.rules_own_variance)
            name = f"rules (own variance {a.rules_own_variance:g})"
        else:
            ctl = resolve_controller(name, env)
        env.reset(list(range(a.seed, a.seed + a.episodes)))
        ctl.reset(env)
        sp, centres = env.space, env.space.bin_centers(torch.float64)
        weight, within, dist, per_task = [], [], [], []
        total = torch.zeros(a.episodes, dtype=torch.float64)
        for _ in range(env.horizon):
            tasks = env.task_state["tasks"]
            active = tasks[..., 3] > 0                                       # [B, K]
            if active.any():
                d = torch.cdist(env.positions, tasks[..., :2]).masked_fill(~active[:, None, :], math.inf)
                near, which = d.min(-1)                                      # [B, N]
                has = active.any(1)
                dn = near[has]
                weight.append(float(torch.clamp(1 - dn / radius, min=0).mean()))
                within.append(float((dn < radius).double().mean()))
                dist.append(float(dn[dn < radius].mean()) if (dn < radius).any() else math.nan)
                offset = (tasks[..., :2] - centres[sp.bin_index(tasks[..., :2])]).abs()   # [B, K, 2]
                for b, k in active.nonzero().tolist():
                    mine = (which[b] == k) & (d[b, :, k] < radius)
                    if int(mine.sum()) >= 5:
                        per_task.append((float(offset[b, k].max()), float(offset[b, k].min()),
                                         float(d[b, mine, k].mean())))
            total += env.step(ctl.act(env)).reward
        rows = torch.tensor(per_task)
        print(f"{name}: return {float(total.mean()):.1f}; mean weight {sum(weight) / len(weight):.3f}; "
              f"within {radius:g}: {sum(within) / len(within):.3f} of the agents, "
              f"mean distance {torch.tensor(dist).nanmean():.3f}")
        for col, label in ((0, "larger"), (1, "smaller")):
            parts = []
            for lo, hi in zip(EDGES[:-1], EDGES[1:]):
                m = (rows[:, col] >= lo) & (rows[:, col] < hi)
                if m.any():
                    parts.append(f"[{lo:g}, {hi:g}): {rows[m, 2].mean():.3f} ({int(m.sum())})")
            print(f"  mean distance by the {label} |offset|: " + ", ".join(parts))


if __name__ == "__main__":
    main()
