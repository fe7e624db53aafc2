"""Thin Gymnasium adapters over :class:`SwarmEnv` (MFC view).

    import gymnasium as gym, drake_mfc.env.gym  # registers the ids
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

from .swarm import MFCView, SwarmEnv
from ..scenario import Scenario

IDS = {"aggregation": "Aggregation", "formation": "Formation",
       "task_allocation": "TaskAllocation", "moving_gaussian": "MovingGaussian"}


def _scenario(task: str | None, scenario: Scenario | str | None, **overrides) -> Scenario:
    if task is None and scenario is None:
        raise TypeError("drake_mfc/Swarm-v0 needs scenario=: a scenario file or a drake_mfc.Scenario "
                        "(e.g. gym.make('drake_mfc/Swarm-v0', scenario='diagrams/formation.yaml'))")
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
    """One swarm of the MFC MDP as a ``gymnasium.Env``.

    ``info`` carries ``episode_seed`` (at reset), ``min_distance`` (the minimal
    inter-agent distance so far in the episode) and, with ``info_positions=True``,
    ``positions [N, D]``. ``render_mode="rgb_array"``: ``render()`` draws the swarm
    in its box (an ``[H, W, 3]`` uint8 array).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, task: str | None = "formation", scenario: Scenario | str | None = None,
                 agents: int | None = None, c_rep: float | None = None, render_mode: str | None = None,
                 info_positions: bool = False, **unknown):
        if unknown:
            raise TypeError(f"drake_mfc env: unknown keyword argument(s) {', '.join(sorted(unknown))}; allowed: "
                            "task, scenario, agents, c_rep, render_mode, info_positions")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: allowed None or 'rgb_array'")
        self.render_mode = render_mode
        self.info_positions = bool(info_positions)
        self.scenario = _scenario(task, scenario, agents=agents, c_rep=c_rep)
        self.view = MFCView(SwarmEnv(self.scenario, track_min_distance=True))
        self.observation_space, self.action_space = _spaces(self.view)
        self._next_seed: int | None = None

    def _info(self, **extra) -> dict:
        e = self.view.env
        info = {**extra, "min_distance": float(e.min_distance[0])}
        if self.info_positions:
            info["positions"] = e.positions[0].numpy().copy()
        return info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        e = self.view.env
        sp = e.space
        fig, ax = plt.subplots(figsize=(4, 4), dpi=80)
        x = e.positions[0].numpy()
        ax.scatter(x[:, 0], x[:, 1], s=6, color="C0")
        ax.set_xlim(sp.low[0], sp.high[0])
        ax.set_ylim(sp.low[1], sp.high[1])
        ax.set_aspect("equal")
        ax.set_title(f"{self.scenario.task}, t = {e.t}", fontsize=9)
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return img

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._next_seed = int(seed)
        elif self._next_seed is None:
            self._next_seed = int(self.np_random.integers(0, 2**31 - 1))
        s, self._next_seed = self._next_seed, self._next_seed + 1
        obs = self.view.reset([s])
        return obs[0].numpy().astype(np.float32), self._info(episode_seed=s)

    def step(self, action):
        a = torch.as_tensor(np.asarray(action, dtype=np.float64)).reshape(1, -1)
        obs, r, done, _ = self.view.step(a)
        return obs[0].numpy().astype(np.float32), float(r[0]), False, bool(done), self._info()


class MFCVectorEnv(VectorEnv):
    """``num_envs`` swarms stepped together by one batched :class:`SwarmEnv`.
    All episodes have the same length, so they end and reset together
    (same-step autoreset: the final observation is in ``info["final_obs"]``)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, task: str | None = "formation", scenario: Scenario | str | None = None,
                 agents: int | None = None, c_rep: float | None = None, **unknown):
        if unknown:
            raise TypeError(f"drake_mfc vector env: unknown keyword argument(s) {', '.join(sorted(unknown))}; "
                            "allowed: num_envs, task, scenario, agents, c_rep")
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
    from .. import register_gym_envs

    register_gym_envs()


register_all()
