"""Wall time of the Drake diagram (``simulate``) against the batched environment
at B = 1 for the same episodes (same scenario, controller and seeds; the two give
the same positions, see tests/diagram/test_diagram.py).

    python benchmarks/diagram_overhead.py [--steps 5] [--repeats 3] [--agents 10 100 300 1000]

Prints a Markdown table: per episode, the environment's time, the diagram's
time and the overhead (diagram / environment - 1); best of ``--repeats``.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import platform
import time
import warnings

import torch

from drake_mfc.diagram.builder import build_diagram
from drake_mfc.env.swarm import SwarmEnv
from drake_mfc.env.evaluate import resolve_controller
from drake_mfc.scenario import Scenario

warnings.filterwarnings("ignore")


def env_episode(scn: Scenario, seed: int) -> float:
    env = SwarmEnv(scn, track_min_distance=True)
    ctl = resolve_controller(scn.policy, env)
    t0 = time.perf_counter()
    env.reset([seed])
    ctl.reset(env)
    for _ in range(env.horizon):
        env.step(ctl.act(env))
    return time.perf_counter() - t0


def diagram_episode(sd, seed: int) -> float:
    t0 = time.perf_counter()
    sd.simulate(seed)
    return time.perf_counter() - t0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="aggregation")
    p.add_argument("--policy", default="random")
    p.add_argument("--steps", type=int, default=5, help="epochs per episode")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--agents", type=int, nargs="+", default=[10, 100, 300, 1000])
    a = p.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    print(f"# Drake diagram vs environment, B = 1 ({a.task}, policy {a.policy}, {a.steps} epochs, "
          f"best of {a.repeats}; {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)\n")
    print("| N | avoidance | environment s/episode | diagram s/episode | overhead |")
    print("|---|---|---|---|---|")
    for n in a.agents:
        for avoid in (False, True):
            scn = Scenario.load(f"diagrams/{a.task}.yaml").replace(agents=n, steps=a.steps, policy=a.policy)
            scn = scn.with_options(c_rep=0.01) if avoid else scn.with_options(avoidance=False)
            if n * 0.1 ** 2 > 0.2 * math.prod(h - l for l, h in zip(scn.space.low, scn.space.high)):
                # random sequential placement cannot reach 0.1 apart this densely: halve it
                scn = scn.replace(avoidance=dataclasses.replace(scn.avoidance, init_min_distance=0.05))
            sd = build_diagram(scn)
            env_episode(scn, 0), diagram_episode(sd, 0)            # warm-up (numba, caches)
            te, td = [], []
            for r in range(a.repeats):                              # interleaved: same machine state
                te.append(env_episode(scn, 1 + r))
                td.append(diagram_episode(sd, 1 + r))
            e, d = min(te), min(td)
            print(f"| {n} | {'on' if avoid else 'off'} | {e:.4f} | {d:.4f} | {100 * (d / e - 1):+.1f}% |", flush=True)


if __name__ == "__main__":
    main()
