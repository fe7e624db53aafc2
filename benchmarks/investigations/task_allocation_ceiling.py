"""What per-bin decision rules can do on task allocation: a hand-written
controller that acts only through Gaussian decision rules (one mean and
variance per bin, the action class of the MFC policy), scored against the
per-agent oracle and the shipped policy on the same episodes.

    python benchmarks/investigations/task_allocation_ceiling.py [--episodes 100]

Why: the shipped task-allocation policy scores 0.15. The oracle collapses the
whole swarm onto one point per task, and all agents of a bin draw their move
from one Gaussian, so a bin translates its agents rigidly and cannot contract
them. A decision rule can still contract a swarm across bin edges: when every
bin around a grid vertex moves its own agents' centroid onto the vertex, each
bin's part lands centred on the vertex and the swarm's width halves per epoch
("folding"). Once tight, the cluster translates to the task as one block.

The controller (full state, decision rules only): each bin takes the active
task nearest to the centroid of its agents; a group of bins sharing a task
folds onto the grid vertex nearest that task while the group is wider than
``--tight``, and otherwise moves to the task; variances are the floor 1e-6.
It sees exact positions, so it bounds what the action class allows with full
information, not what a histogram observation allows. ``folding_rules_task_bins``
aims at the centre of each task's bin instead of the task: the MFC observation
locates a task only by its bin (the second histogram).
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from drake_mfc.env.controllers import Controller, register, towards
from drake_mfc.env.evaluate import evaluate
from drake_mfc.core.rules import V_MIN, DecisionRules
from drake_mfc.scenario import Scenario

TIGHT = 0.05


@register
class FoldingRules(Controller):
    name = "folding_rules"
    #: aim at the centre of each task's bin instead of the task (what the MFC observation tells)
    task_bins = False

    def act(self, env):
        sp = self.space
        x = env.positions                                                  # [B, N, 2]
        bins = env.bins                                                    # [B, N]
        B, M = x.shape[0], sp.num_bins
        tasks = env.task_state["tasks"]
        active = tasks[..., 3] > 0                                         # [B, K]
        one = torch.nn.functional.one_hot(bins, M).to(x.dtype)             # [B, N, M]
        count = one.sum(1)                                                 # [B, M]
        centres = sp.bin_centers(x.dtype).expand(B, M, 2)
        cen = torch.where(count[..., None] > 0,
                          torch.einsum("bnm,bnd->bmd", one, x) / count.clamp(min=1)[..., None], centres)
        d = torch.cdist(cen, tasks[..., :2]).masked_fill(~active[:, None, :], math.inf)
        task_of_bin = d.argmin(2)                                          # [B, M]
        where = tasks[..., :2]
        if self.task_bins:
            where = sp.bin_centers(x.dtype)[sp.bin_index(where)]
        goal = torch.gather(where, 1, task_of_bin[..., None].expand(-1, -1, 2))
        # the grid vertex nearest each goal (inner vertices only)
        w = torch.tensor(sp.widths, dtype=x.dtype)
        lo = torch.tensor(sp.low, dtype=x.dtype)
        k = torch.clamp(torch.round((goal - lo) / w), 1, sp.bins - 1)
        vertex = lo + k * w
        # width of each task group: largest distance of its agents from the group centroid
        group = torch.gather(task_of_bin, 1, bins)                         # [B, N] task of each agent
        K = tasks.shape[1]
        g1 = torch.nn.functional.one_hot(group, K).to(x.dtype)            # [B, N, K]
        gc = torch.einsum("bnk,bnd->bkd", g1, x) / g1.sum(1).clamp(min=1)[..., None]
        spread = ((x - torch.gather(gc, 1, group[..., None].expand(-1, -1, 2))).norm(dim=-1))
        width = torch.zeros(B, K, dtype=x.dtype).scatter_reduce(1, group, spread, "amax")
        loose = torch.gather(width, 1, task_of_bin) > TIGHT               # [B, M]
        target = torch.where(loose[..., None], vertex, goal)
        none = ~active.any(1)
        target = torch.where(none[:, None, None], cen, target)
        means = towards(cen, target, sp.u_max)
        return DecisionRules(means, torch.full_like(means, V_MIN))


@register
class FoldingRulesTaskBins(FoldingRules):
    name = "folding_rules_task_bins"
    task_bins = True


def main():
    global TIGHT
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--tight", type=float, default=TIGHT, help="group width below which it stops folding")
    p.add_argument("--bootstrap", type=int, default=2000)
    a = p.parse_args()
    TIGHT = a.tight
    s = Scenario.load("diagrams/task_allocation.yaml").with_options(avoidance=False)
    res = {}
    for pol in ("zero", "oracle", "folding_rules", "folding_rules_task_bins", "policies/task_allocation"):
        res[pol] = evaluate(s.replace(policy=pol, seed=0), episodes=a.episodes, progress=False).returns
    z, o = res["zero"], res["oracle"]
    g = np.random.default_rng(0)
    idx = g.integers(0, len(z), (a.bootstrap, len(z)))
    print(f"# Task allocation, N = 300, {a.episodes} episodes (seeds 0..{a.episodes - 1})\n")
    print("| controller | return | score (95% CI) |")
    print("|---|---|---|")
    for pol, j in res.items():
        score = (j.mean() - z.mean()) / (o.mean() - z.mean())
        boot = (j[idx].mean(1) - z[idx].mean(1)) / (o[idx].mean(1) - z[idx].mean(1))
        lo, hi = np.percentile(boot, [2.5, 97.5])
        print(f"| {pol} | {j.mean():.2f} +- {1.96 * j.std(ddof=1) / math.sqrt(len(j)):.2f} | "
              f"{score:.3f} ({lo:.3f} .. {hi:.3f}) |")


if __name__ == "__main__":
    main()
