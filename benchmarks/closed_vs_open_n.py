"""Closed loop against open loop at a lab's swarm sizes (issue 46's measurement).

    python benchmarks/closed_vs_open_n.py [--episodes 100] [--ns 5 10 20 50 300]

In the batched environment, per task (formation, the moving Gaussian, aggregation: their shipped
policies) and per N: the policy closed loop (it decides from the swarm's histogram every epoch)
and open loop (decision rules fixed by a 10,000-agent rollout, one set an epoch), on the same
seeds. The closed loop decides as the policy is shipped: from the mean-field observer's estimate
with the prior agents N0 its header carries (``drake-mfc calibrate``; the column N0), or give
``--prior-agents X`` to fly every task with that N0 (0: the histogram as measured, as before the
observer) (episodes seed 0, 1, ...: paired, so the difference's interval is the paired one); task
allocation's learned policy against its built-in rules at the same N. Writes
benchmarks/results/closed_vs_open_n.md. One thread: NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1.
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _returns(scenario, episodes: int) -> np.ndarray:
    from drake_mfc.env.evaluate import evaluate

    return np.asarray(evaluate(scenario, episodes=episodes, progress=False).returns, dtype=float)


def _ci(v: np.ndarray) -> float:
    return float(1.96 * v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--ns", type=int, nargs="+", default=[5, 10, 20, 50, 300])
    ap.add_argument("--tasks", nargs="+", default=["formation", "moving_gaussian", "aggregation", "task_allocation"])
    ap.add_argument("--prior-agents", type=float, default=None,
                    help="the observer's N0 for every closed loop (default: each policy's own)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/closed_vs_open_n.md"))
    a = ap.parse_args()

    from drake_mfc.env.observer import prior_agents_of
    from drake_mfc.env.resolve import resolve_controller
    from drake_mfc.env.swarm import SwarmEnv
    from drake_mfc.scenario import Scenario

    rows = []
    t_all = time.perf_counter()
    for task in a.tasks:
        base = Scenario.load(ROOT / "diagrams" / f"{task}.yaml")
        for n in a.ns:
            t0 = time.perf_counter()
            s = base.with_options(agents=n, prior_agents=a.prior_agents)
            n0 = prior_agents_of(s, resolve_controller(s.policy, SwarmEnv(s), observe=False))
            learned = _returns(s, a.episodes)
            if task == "task_allocation":          # no open loop (its limit is random): against its rules
                other, what = _returns(s.with_options(policy="rules"), a.episodes), "rules"
            else:
                other, what = _returns(s.replace(control="open_loop"), a.episodes), "open loop"
            d = learned - other
            rows.append((task, n, n0, what, learned, other, d))
            print(f"{task} N={n}: closed {learned.mean():.3f} ± {_ci(learned):.3f}, {what} {other.mean():.3f} ± "
                  f"{_ci(other):.3f}, paired difference {d.mean():+.3f} ± {_ci(d):.3f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    lines = ["# Closed loop against open loop at a lab's swarm sizes", "",
             f"`python benchmarks/closed_vs_open_n.py --episodes {a.episodes} --ns {' '.join(map(str, a.ns))}"
             f"{'' if a.prior_agents is None else f' --prior-agents {a.prior_agents:g}'}`; the "
             f"shipped policies (closed loop with the observer's N0 of the column), the batched environment, episodes seeded 0..{a.episodes - 1} for both columns (paired); "
             f"{time.strftime('%Y-%m-%d')}, {time.perf_counter() - t_all:.0f} s. Task allocation: the learned policy "
             "against the built-in rules controller.", "",
             "| task | N | N0 | closed loop | against | its return | closed minus it (paired 95 %) | closed at least as good |",
             "|---|---|---|---|---|---|---|---|"]
    for task, n, n0, what, lr, ot, d in rows:
        ok = d.mean() + _ci(d) >= 0
        lines.append(f"| {task} | {n} | {n0:g} | {lr.mean():.3f} ± {_ci(lr):.3f} | {what} | {ot.mean():.3f} ± {_ci(ot):.3f} | "
                     f"{d.mean():+.3f} ± {_ci(d):.3f} | {'yes' if ok else '**no**'} |")
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
