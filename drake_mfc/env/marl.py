"""The MARL view as a PettingZoo ``ParallelEnv`` (the paper's MARL baseline).

    from drake_mfc.env.marl import parallel_env
    env = parallel_env("formation", agents=10, c_rep=0.001)
    obs, infos = env.reset(seed=0)
    obs, rewards, terms, truncs, infos = env.step({a: env.action_space(a).sample() for a in env.agents})

Agents ``agent_0`` .. ``agent_{N-1}``; each observes what ``drake-mfc train --mode
marl`` gives it (the histogram, the task's extras, then its own position) as
float32 and acts with its own raw Gaussian parameters (4 numbers in [-1, 1]:
the mean and variance of its move, mapped like a decision rule); every agent
receives the common reward. Episodes end by truncation at the task's horizon.
``reset(seed=s)`` starts episode seed s (later resets without a seed use s+1, ...).
Needs the optional ``pettingzoo`` package (``pip install -c constraints.txt -e ".[marl]"``).
"""
from __future__ import annotations

import numpy as np
import torch

from .swarm import MARLView, SwarmEnv
from ..scenario import Scenario

try:
    from gymnasium import spaces
    from pettingzoo import ParallelEnv
except ImportError as e:           # pragma: no cover - exercised only without the extra
    raise ImportError("drake_mfc.env.marl needs PettingZoo: pip install -c constraints.txt -e \".[marl]\" "
                      f"(or pip install pettingzoo) ({e})") from None

SCENARIO_OPTIONS = ("seed", "policy", "c_rep", "max_speed", "steps")


class SwarmParallelEnv(ParallelEnv):
    metadata = {"name": "drake_mfc_swarm_v0", "render_modes": []}

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.view = MARLView(SwarmEnv(scenario))
        e = self.view.env
        n, sp = e.agents, e.space
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        m, extra = sp.num_bins, e.task.extra_dim(sp)
        lo = np.zeros(self.view.obs_dim, dtype=np.float32)
        hi = np.ones(self.view.obs_dim, dtype=np.float32)
        lo[m:m + extra], hi[m:m + extra] = e.task.extras_bounds(sp)
        lo[m + extra:], hi[m + extra:] = sp.low, sp.high
        self._obs_space = spaces.Box(lo, hi, dtype=np.float32)
        self._act_space = spaces.Box(-1.0, 1.0, (self.view.act_dim,), dtype=np.float32)
        self._next_seed: int | None = None

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _obs(self, o: torch.Tensor) -> dict:
        arr = np.clip(o[0].numpy().astype(np.float32), self._obs_space.low, self._obs_space.high)
        return {a: arr[i] for i, a in enumerate(self.possible_agents)}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._next_seed = int(seed)
        elif self._next_seed is None:
            self._next_seed = int(np.random.SeedSequence().entropy % (2 ** 31 - 1))
        s, self._next_seed = self._next_seed, self._next_seed + 1
        obs = self.view.reset([s])
        self.agents = list(self.possible_agents)
        return self._obs(obs), {a: {"episode_seed": s} for a in self.agents}

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("the episode is over: call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise KeyError(f"no action for {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
        raw = np.stack([np.asarray(actions[a], dtype=np.float64).reshape(-1) for a in self.possible_agents])
        obs, r, done, _ = self.view.step(torch.from_numpy(raw)[None])
        reward = float(r[0])
        out = self._obs(obs)
        agents = list(self.agents)
        rewards = {a: reward for a in agents}
        terms = {a: False for a in agents}
        truncs = {a: bool(done) for a in agents}
        infos = {a: {} for a in agents}
        if done:
            self.agents = []
        return out, rewards, terms, truncs, infos


def parallel_env(task: str = "formation", agents: int = 10, scenario: Scenario | str | None = None,
                 **scenario_options) -> SwarmParallelEnv:
    """A ``ParallelEnv`` of ``agents`` agents on ``task`` (or a scenario / scenario
    file); ``scenario_options``: seed, policy, c_rep, max_speed, steps."""
    unknown = sorted(set(scenario_options) - set(SCENARIO_OPTIONS))
    if unknown:
        raise TypeError(f"parallel_env: unknown option(s) {', '.join(unknown)}; allowed: agents, scenario, "
                        + ", ".join(SCENARIO_OPTIONS))
    from .gym import _scenario

    steps = scenario_options.pop("steps", None)
    s = _scenario(task, scenario, agents=agents, **scenario_options)
    if steps is not None:
        s = s.replace(steps=int(steps))
    return SwarmParallelEnv(s)
