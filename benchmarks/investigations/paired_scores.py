"""Scores of policies against the rules controller on fresh seeds, with the
paired difference (same episodes) and its 95% bootstrap interval: the check
that a policy's score is not an accident of the report's seeds 0..99.

    python benchmarks/investigations/paired_scores.py diagrams/task_allocation_slots.yaml \
        --seed 2000 --episodes 300 policies/task_allocation_slots [MORE ...]

Prints the rules' score, then per policy its score and (policy - rules) in
score units, each with a 95% paired-bootstrap interval (2000 resamples).
"""
import argparse

import numpy as np
import torch

from drake_mfc.env.evaluate import evaluate
from drake_mfc.scenario import Scenario


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenario")
    p.add_argument("policies", nargs="+", help="policy files or shipped names (policies/<task>)")
    p.add_argument("--seed", type=int, default=2000, help="first episode seed (default 2000: not 0..99)")
    p.add_argument("--episodes", type=int, default=300)
    a = p.parse_args()
    torch.set_num_threads(1)
    s = Scenario.load(a.scenario).with_options(avoidance=False).replace(seed=a.seed)
    run = lambda pol: evaluate(s.replace(policy=pol), episodes=a.episodes, progress=False).returns  # noqa: E731
    z, o, r = run("zero"), run("oracle"), run("rules")
    idx = np.random.default_rng(0).integers(0, a.episodes, (2000, a.episodes))
    span = o[idx].mean(1) - z[idx].mean(1)

    def score(j):
        boot = (j[idx].mean(1) - z[idx].mean(1)) / span
        return (j.mean() - z.mean()) / (o.mean() - z.mean()), *np.percentile(boot, [2.5, 97.5])

    print(f"{s.name or s.task}: {a.episodes} episodes, seeds {a.seed}..{a.seed + a.episodes - 1}")
    print("rules: score {:.4f} ({:.4f} .. {:.4f})".format(*score(r)))
    for pol in a.policies:
        j = run(pol)
        d = (j - r)[idx].mean(1) / span
        print("{}: score {:.4f} ({:.4f} .. {:.4f})".format(pol, *score(j))
              + "; minus rules {:+.4f} ({:+.4f} .. {:+.4f})".format((j - r).mean() / (o.mean() - z.mean()),
                                                                    *np.percentile(d, [2.5, 97.5])), flush=True)


if __name__ == "__main__":
    main()
