"""The task-allocation rules controller's constants on a grid: every combination
of own-bin gain, own-bin variance and the other bins' variance, scored on
validation seeds (1000.. by default, never the report's 0..99). The grids
behind the constants in drake_mfc/env/controllers.py (RESULTS.md, slots) are runs
of it:

    python benchmarks/investigations/rules_grid.py diagrams/task_allocation_slots.yaml --episodes 150 \
        --own-variance 1e-6,0.005,0.007,0.01,0.015
    python benchmarks/investigations/rules_grid.py diagrams/task_allocation_slots.yaml --episodes 150 \
        --own-variance 0.007 --own-gain 0.3,0.4,0.5,0.6
    python benchmarks/investigations/rules_grid.py diagrams/task_allocation.yaml --episodes 100 \
        --own-variance 0.007,0.01,0.015 --other-variance 1e-6,0.01

Prints zero / oracle / the default rules, then one line per combination.
Omitted lists take the defaults of the scenario's rules.
"""
import argparse
import itertools

import torch

from drake_mfc.env.controllers import Rules
from drake_mfc.env.evaluate import evaluate
from drake_mfc.scenario import Scenario


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", help="a task_allocation scenario (with or without slots)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--own-gain", type=floats, default=[None])
    p.add_argument("--own-variance", type=floats, default=[None])
    p.add_argument("--other-variance", type=floats, default=[None])
    a = p.parse_args()
    torch.set_num_threads(1)
    s = Scenario.load(a.scenario).with_options(avoidance=False).replace(seed=a.seed)
    if s.task != "task_allocation":
        p.error(f"{a.scenario}: task {s.task}; this grid varies the task_allocation rules")

    def mean(policy="rules", **params):
        make = (lambda env: Rules(env, **params)) if params else None
        return evaluate(s.replace(policy=policy), episodes=a.episodes, progress=False, controller=make).returns.mean()

    z, o = mean("zero"), mean("oracle")
    score = lambda j: (j - z) / (o - z)                                   # noqa: E731
    print(f"{s.name or s.task}: {a.episodes} episodes from seed {a.seed}; zero {z:.2f}, oracle {o:.2f}")
    print(f"rules (defaults): {score(mean()):.3f}", flush=True)
    for g, vo, vr in itertools.product(a.own_gain, a.own_variance, a.other_variance):
        params = {k: v for k, v in (("own_gain", g), ("own_variance", vo), ("other_variance", vr)) if v is not None}
        if not params:                       # no grid given: the defaults, already printed
            continue
        shown = ", ".join(f"{k} {v:g}" for k, v in params.items())
        print(f"{shown}: {score(mean(**params)):.3f}", flush=True)


if __name__ == "__main__":
    main()
