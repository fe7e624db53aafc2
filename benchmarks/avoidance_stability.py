"""Collision avoidance over c_rep, with and without the speed limit.

    python benchmarks/avoidance_stability.py [--agents 100] [--episodes 3] [--max-speed 0.5]

Formation with the oracle (the issue's set-up: N = 100, seeds 3, 4, ...),
closed loop, the fast batched environment (``evaluate``). For each c_rep from
1e-4 to 1, without a speed limit and with ``--max-speed``: the return, the
minimal inter-agent distance, the largest Euler substep, its step ratio and
whether the run is stable (step ratio <= avoidance.stable_fraction). Prints a
Markdown table and writes it to benchmarks/results/avoidance_stability.md.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from drake_mfc.env.evaluate import evaluate
from drake_mfc.scenario import Scenario

C_REPS = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="diagrams/formation.yaml")
    ap.add_argument("--policy", default="oracle")
    ap.add_argument("--agents", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--max-speed", type=float, default=0.5)
    ap.add_argument("--out", default="benchmarks/results/avoidance_stability.md")
    a = ap.parse_args()
    base = Scenario.load(a.scenario).with_options(agents=a.agents, seed=a.seed, policy=a.policy)
    rows = []
    header = ("| c_rep | speed limit | return (mean +- 95% CI) | min distance (min over episodes) | "
              "largest substep | step ratio | stable |")
    print(header)
    print("|---|---|---|---|---|---|---|")
    for v in (None, a.max_speed):
        for c in C_REPS:
            s = base.with_options(c_rep=c, max_speed=v)
            t0 = time.perf_counter()
            m = evaluate(s, episodes=a.episodes, progress=False).metrics()
            av = m["avoidance"]
            ratio = av["max_step_ratio"]
            row = (f"| {c:g} | {'none' if v is None else f'{v:g}'} | {m['return']['mean']:.2f} +- "
                   f"{m['return']['ci95']:.2f} | {m['min_distance']['min']:.4f} | {av['max_step']:.3g} | "
                   f"{'inf' if ratio is None else f'{ratio:.3g}'} | {'yes' if av['stable'] else 'NO'} |")
            rows.append(row)
            print(row, f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    text = (f"# Collision avoidance over c_rep\n\n`python benchmarks/avoidance_stability.py --agents {a.agents} "
            f"--episodes {a.episodes} --max-speed {a.max_speed:g}`: {base.task}, policy {a.policy}, N = {a.agents}, "
            f"seeds {a.seed}..{a.seed + a.episodes - 1}, closed loop. Stable: every Euler substep moved each agent "
            f"at most {base.avoidance.stable_fraction:g} x min(range, its nearest-neighbour distance).\n\n"
            + header + "\n|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
