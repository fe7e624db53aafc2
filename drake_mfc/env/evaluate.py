"""Batched evaluation of a policy or built-in controller on a scenario.

Episode k uses seed ``seed + k``. Episodes run in batches on :class:`SwarmEnv`;
because every random number is keyed by the episode's seed, the results do not
depend on the batch size. Episode 0 is recorded as a rollout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from .swarm import SwarmEnv
from ..core.errors import PolicyError
from .memory import check_memory
# re-exported: policy resolution lives in resolve.py and shipped.py, below evaluation
from .resolve import OpenLoop, open_loop_rules, resolve_controller  # noqa: F401
from ..scenario import Scenario
from ..common.shipped import PACKAGE_DIR, policy_path, shipped_policies  # noqa: F401


@dataclass
class EvalResult:
    scenario: Scenario
    policy: str
    returns: np.ndarray                  # [K] undiscounted episode returns
    min_distances: np.ndarray            # [K] minimal inter-agent distance per episode
    rollout: dict[str, np.ndarray] = field(default_factory=dict)   # episode 0
    max_steps: np.ndarray | None = None  # [K] largest Euler substep length (avoidance on)
    max_ratios: np.ndarray | None = None  # [K] largest step / min(range, neighbour distance)

    @property
    def episodes(self) -> int:
        return int(self.returns.shape[0])

    def avoidance_report(self) -> dict:
        """The ``avoidance`` section of metrics.json: whether every Euler substep
        stayed within the safe fraction of min(range, nearest-neighbour distance)."""
        return avoidance_report(self.scenario, self.max_steps, self.max_ratios)

    def metrics(self) -> dict:
        """The metrics.json document (docs/architecture.md, "Files other people rely on").
        ``std`` is the sample standard
        deviation (ddof = 1; 0 for one episode), ``ci95 = 1.96 std / sqrt(K)``."""
        k = self.episodes
        std = float(np.std(self.returns, ddof=1)) if k > 1 else 0.0
        md = self.min_distances
        return {
            "scenario": self.scenario.name or self.scenario.task,
            "policy": self.policy,
            "agents": self.scenario.agents,
            "episodes": k,
            "seed": self.scenario.seed,
            "open_loop": self.scenario.open_loop,
            "c_rep": self.scenario.c_rep,
            "return": {"mean": float(np.mean(self.returns)), "ci95": 1.96 * std / math.sqrt(k),
                       "std": std, "per_episode": [float(r) for r in self.returns]},
            "min_distance": {"mean": float(np.mean(md)), "min": float(np.min(md))},
            "avoidance": self.avoidance_report(),
        }


def avoidance_report(scenario: Scenario, max_steps, max_ratios) -> dict:
    """``{"enabled", "c_rep", "max_speed", "stable", "max_step", "max_step_ratio",
    "stable_fraction", "unstable_episodes"}`` (just ``enabled: false, stable: true``
    when avoidance is off)."""
    if not scenario.avoidance_enabled:
        return {"enabled": False, "stable": True}
    av = scenario.avoidance
    rep = {"enabled": True, "c_rep": av.c_rep, "max_speed": av.max_speed, "stable_fraction": av.stable_fraction}
    if max_ratios is None or len(max_ratios) == 0:
        return {**rep, "stable": None}
    ratios, steps = np.asarray(max_ratios, float), np.asarray(max_steps, float)
    bad = ratios > av.stable_fraction
    return {**rep, "stable": bool(not bad.any()), "max_step": float(steps.max()),
            "max_step_ratio": float(ratios.max()), "unstable_episodes": int(bad.sum())}


def stability_warning(report: dict) -> str | None:
    """The stderr warning for an unstable run (None when stable or off)."""
    if report.get("stable") is not False:
        return None
    limit = ("no speed limit" if report["max_speed"] is None else f"max_speed = {report['max_speed']:g}")
    return (f"warning: collision avoidance is numerically unstable at c_rep = {report['c_rep']:g} ({limit}): "
            f"an Euler substep moved an agent {report['max_step']:.4g} swarm units, "
            f"{report['max_step_ratio']:.3g} times min(range, its nearest-neighbour distance) "
            f"(safe: <= {report['stable_fraction']:g}) in {report['unstable_episodes']} episode(s); "
            "agents may be thrown apart or onto the walls. Use a smaller --c-rep or a speed limit "
            "(--max-speed V, scenario key avoidance.max_speed)")


def evaluate(scenario: Scenario, episodes: int = 10, batch_size: int = 32,
             progress: bool = True, controller=None) -> EvalResult:
    """Run ``episodes`` episodes of ``scenario.policy`` (seeds ``scenario.seed + k``);
    ``controller(env)``, if given, makes the (closed-loop) controller instead."""
    check_memory(scenario.agents, min(batch_size, episodes), scenario.space.dim, scenario.avoidance_enabled)
    if scenario.open_loop:
        check_memory(scenario.open_loop_agents, 1, scenario.space.dim, False, "open-loop rollout")
    if controller is not None and scenario.open_loop:
        raise PolicyError("evaluate(controller=...) runs closed loop only")
    env = SwarmEnv(scenario, track_min_distance=True)
    rules = open_loop_rules(scenario, scenario.policy) if scenario.open_loop else None
    ctl = OpenLoop(env, rules) if rules is not None else (
        controller(env) if controller is not None else resolve_controller(scenario.policy, env))
    T = env.horizon
    returns, mins, steps, ratios = [], [], [], []
    rollout: dict[str, list] = {}
    bar = tqdm(total=episodes * T, desc=f"evaluate {scenario.name or scenario.task}", unit="epoch",
               disable=None if progress else True, leave=False, mininterval=1.0)
    try:
        for start in range(0, episodes, batch_size):
            seeds = [scenario.seed + k for k in range(start, min(episodes, start + batch_size))]
            env.reset(seeds)
            ctl.reset(env)
            total = torch.zeros(len(seeds), dtype=torch.float64)
            first = start == 0
            if first:
                rollout = {"positions": [env.positions[0].clone()], "moves": [], "rewards": []}
            for _ in range(T):
                out = env.step(ctl.act(env))
                total += out.reward
                if first:
                    rollout["positions"].append(env.positions[0].clone())
                    rollout["moves"].append(out.moves[0].clone())
                    rollout["rewards"].append(out.reward[0].clone())
                    for key, val in out.record.items():
                        rollout.setdefault(key, []).append(val[0].clone())
                bar.update(len(seeds))
            returns.append(total.numpy())
            mins.append(env.min_distance.numpy())
            if env.step_stats is not None:
                steps.append(env.step_stats.max_step.copy())
                ratios.append(env.step_stats.max_ratio.copy())
    finally:
        bar.close()
    arrays = {k: torch.stack(v).numpy() for k, v in rollout.items()}
    return EvalResult(scenario, scenario.policy, np.concatenate(returns), np.concatenate(mins), arrays,
                      np.concatenate(steps) if steps else None, np.concatenate(ratios) if ratios else None)
