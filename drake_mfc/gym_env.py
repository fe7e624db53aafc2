"""Thin Gymnasium adapters over :class:`SwarmEnv` (MFC view).

    import gymnasium as gym, drake_mfc.gym_env  # registers the ids
    env = gym.make("drake_mfc/Formation-v0", agents=300)
    envs = gym.make_vec("drake_mfc/Formation-v0", num_envs=16, vectorization_mode="vector_entry_point")

Observations are float32 ``[obs_dim]`` (histogram, then the task's extras),
actions the raw decision-rule vector in [-1, 1]^(M*2D). Episodes end by
truncation at the task's horizon. ``reset(seed=s)`` starts the episode with
seed s; later resets without a seed use s+1, s+2, ... (so ``make_vec`` with
``seed=s`` gives env i the episode seeds of a batched evaluation with s+i,
then s+num_envs+i, ...).
"""
from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from .env import MFCView, SwarmEnv
from .scenario import Scenario

DIAGRAMS = Path(__file__).resolve().parent.parent / "diagrams"
IDS = {"aggregation": "Aggregation", "formation": "Formation",
       "task_allocation": "TaskAllocation", "moving_gaussian": "MovingGaussian"}


def _scenario(task: str, scenario: Scenario | str | None, **overrides) -> Scenario:
    if isinstance(scenario, Scenario):
        s = scenario
    elif scenario is not None:
        s = Scenario.load(scenario)
    else:
        s = Scenario(task=task, name=task)
    return s.with_options(**{k: v for k, v in overrides.items() if v is not None})


def _spaces(view: MFCView):
    sp, task = view.env.space, view.env.task
    lo = np.zeros(view.obs_dim, dtype=np.float32)
    hi = np.ones(view.obs_dim, dtype=np.float32)
    m = sp.num_bins
    lo[m:], hi[m:] = task.extras_bounds(sp)
    obs = gym.spaces.Box(lo, hi, dtype=np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (view.act_dim,), dtype=np.float32)
    return obs, act


class MFCEnv(gym.Env):
    """One swarm of the MFC MDP as a ``gymnasium.Env``."""

    metadata = {"render_modes": []}

    def __init__(self, task: str = "formation", scenario: Scenario | str | None = None,
                 agents: int | None = None, c_rep: float | None = None):
        self.scenario = _scenario(task, scenario, agents=agents, c_rep=c_rep)
        self.view = MFCView(SwarmEnv(self.scenario))
        self.observation_space, self.action_space = _spaces(self.view)
        self._next_seed: int | None = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._next_seed = int(seed)
        elif self._next_seed is None:
            self._next_seed = int(self.np_random.integers(0, 2**31 - 1))
        s, self._next_seed = self._next_seed, self._next_seed + 1
        obs = self.view.reset([s])
        return obs[0].numpy().astype(np.float32), {"episode_seed": s}

    def step(self, action):
        a = torch.as_tensor(np.asarray(action, dtype=np.float64)).reshape(1, -1)
        obs, r, done, _ = self.view.step(a)
        return obs[0].numpy().astype(np.float32), float(r[0]), False, bool(done), {}


class MFCVectorEnv(VectorEnv):
    """``num_envs`` swarms stepped together by one batched :class:`SwarmEnv`.
    All episodes have the same length, so they end and reset together
    (same-step autoreset: the final observation is in ``info["final_obs"]``)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, task: str = "formation", scenario: Scenario | str | None = None,
                 agents: int | None = None, c_rep: float | None = None, **_ignored):
        self.num_envs = int(num_envs)
        self.scenario = _scenario(task, scenario, agents=agents, c_rep=c_rep)
        self.view = MFCView(SwarmEnv(self.scenario))
        self.single_observation_space, self.single_action_space = _spaces(self.view)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._base: int | None = None

    def _seeds(self):
        s = [self._base + i for i in range(self.num_envs)]
        self._base += self.num_envs
        return s

    def reset(self, *, seed=None, options=None):
        if isinstance(seed, (list, tuple)):
            seed = seed[0]
        super().reset(seed=seed)
        if seed is not None:
            self._base = int(seed)
        elif self._base is None:
            self._base = int(self.np_random.integers(0, 2**31 - 1))
        seeds = self._seeds()
        obs = self.view.reset(seeds)
        return obs.numpy().astype(np.float32), {"episode_seed": np.asarray(seeds)}

    def step(self, actions):
        a = torch.as_tensor(np.asarray(actions, dtype=np.float64)).reshape(self.num_envs, -1)
        obs, r, done, _ = self.view.step(a)
        obs = obs.numpy().astype(np.float32)
        trunc = np.full(self.num_envs, bool(done))
        info = {}
        if done:
            info = {"final_obs": obs, "_final_obs": trunc.copy()}
            obs = self.view.reset(self._seeds()).numpy().astype(np.float32)
        return obs, r.numpy().astype(np.float64), np.zeros(self.num_envs, bool), trunc, info


def register_all() -> None:
    for task, camel in IDS.items():
        env_id = f"drake_mfc/{camel}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=MFCEnv, vector_entry_point=MFCVectorEnv,
                         kwargs={"task": task}, disable_env_checker=True)


register_all()
