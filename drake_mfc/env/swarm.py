"""The batched swarm environment: B swarms of N agents of one scenario, stepped
together, with an MFC view and a MARL view (docs/model.md,
"The MFC MDP and the MARL baseline").

All swarms of a batch share the epoch counter t (episodes have a fixed
length); each has its own seed, and every random number is drawn from the
counter-based streams keyed by that seed, so swarm b evolves exactly as it
would alone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..core import dynamics, rng
from ..core.avoidance import StepStats, min_distance
from ..core.rules import DecisionRules, draw_agent_moves, draw_moves
from ..scenario import Scenario
from ..core.tasks import TaskState


@dataclass
class Moves:
    """A controller's direct per-agent moves ``[B, N, D]`` (already inside U)."""

    moves: torch.Tensor


Action = DecisionRules | Moves


@dataclass
class StepOutput:
    reward: torch.Tensor                  # [B]
    done: bool
    moves: torch.Tensor                   # [B, N, D] the drawn u_t
    record: dict[str, torch.Tensor] = field(default_factory=dict)


class SwarmEnv:
    """B swarms of ``scenario.agents`` agents (or ``agents``), stepped together.

    ``track_min_distance`` keeps ``min_distance [B]``: the minimal inter-agent
    distance over the episode, at every epoch and, with avoidance, at the start
    of every Euler substep; with avoidance it also keeps ``step_stats``, the
    largest substep length and step ratio of each swarm (stability).
    """

    def __init__(self, scenario: Scenario, agents: int | None = None, device="cpu",
                 dtype=torch.float64, track_min_distance: bool = False, avoidance: bool | None = None):
        self.scenario = scenario
        self.task = scenario.task_obj
        self.space = scenario.space
        self.agents = int(agents or scenario.agents)
        self.device = torch.device(device)
        self.dtype = dtype
        self.horizon = scenario.horizon
        on = scenario.avoidance_enabled if avoidance is None else avoidance
        self.avoidance = scenario.avoidance if on else None
        self.track_min_distance = track_min_distance
        self.t = 0
        self.seeds = torch.zeros(0, dtype=torch.int64)
        self.positions = torch.zeros((0, self.agents, self.space.dim), dtype=dtype)
        self.task_state: TaskState = {}
        self.min_distance = torch.zeros(0, dtype=torch.float64)
        self.step_stats: StepStats | None = None
        self._bins: torch.Tensor | None = None
        self._hist: torch.Tensor | None = None
        #: ``[B, N]`` which agents are still in the swarm (None: all): a drone that has left (landed)
        #: keeps its position for the others' avoidance but is out of the histogram the policy sees
        self.flying: torch.Tensor | None = None
        #: the histogram the controllers observe in place of the measured one (the mean-field
        #: observer's estimate, :mod:`drake_mfc.env.observer`); None: the measured histogram
        self.observed_histogram: torch.Tensor | None = None

    # -- episode ---------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return int(self.seeds.shape[0])

    def reset(self, seeds) -> None:
        """Start one episode per seed (``[B]``)."""
        self.seeds = rng.as_seeds(seeds, self.device)
        self.t = 0
        self.positions = dynamics.initial_positions(self.seeds, self.agents, self.space, self.avoidance, self.dtype)
        self.task_state = self.task.reset(self.seeds, self.space, self.dtype)
        self._bins = self._hist = None
        self.flying = None
        self.min_distance = (min_distance(self.positions) if self.track_min_distance
                             else torch.full((self.batch_size,), math.inf, dtype=torch.float64))
        self.step_stats = (StepStats(self.batch_size) if self.track_min_distance and self.avoidance is not None
                           else None)

    def set_state(self, seeds, t: int, positions: torch.Tensor, task_state: TaskState,
                  histogram: torch.Tensor | None = None, flying: torch.Tensor | None = None) -> None:
        """Put the environment into a given state (the Drake systems use this to
        run the core's controllers on the diagram's values). ``histogram``, when
        given, is the histogram of ``positions`` (of the ``flying`` ones ``[B, N]``,
        where given) computed elsewhere."""
        self.seeds = rng.as_seeds(seeds, self.device)
        self.t = int(t)
        self.positions = positions
        self.task_state = task_state
        self.flying = None if flying is None or bool(flying.all()) else flying
        self._bins = None
        self._hist = histogram

    @property
    def bins(self) -> torch.Tensor:
        """Bin of every agent ``[B, N]`` at the current state (computed once per state)."""
        if self._bins is None:
            hist = self._hist
            self._bins, self._hist = self.space.bins_and_histogram(self.positions)
            if hist is not None:
                self._hist = hist
            elif self.flying is not None:
                self._hist = flying_histogram(self._bins, self.flying, self.space.num_bins, self.dtype)
        return self._bins

    def flying_count(self) -> torch.Tensor:
        """Agents still in each swarm ``[B]``."""
        if self.flying is None:
            return torch.full((self.batch_size,), self.agents, dtype=torch.int64)
        return self.flying.sum(dim=1)

    def moves_of(self, action: Action) -> torch.Tensor:
        """The moves ``u_t`` an action gives at the current state."""
        if isinstance(action, Moves):
            return action.moves.to(self.dtype)
        return draw_moves(action, self.positions, self.seeds, self.t, self.space, bins=self.bins)

    def step(self, action: Action, need_reward: bool = True) -> StepOutput:
        """Apply the moves of ``action``: reward of epoch t, then x_{t+1}."""
        if self.t >= self.horizon:
            raise RuntimeError("episode is over: call reset()")
        u = self.moves_of(action)
        res = self.task.step(self.positions, u, self.t, self.seeds, self.task_state, self.space, need_reward)
        x, dmin = dynamics.epoch(self.positions, u, self.seeds, self.t, self.space,
                                 self.scenario.noise.std, self.avoidance, self.track_min_distance,
                                 self.step_stats)
        if self.track_min_distance:
            self.min_distance = torch.minimum(self.min_distance, min_distance(x))
            if dmin is not None:
                self.min_distance = torch.minimum(self.min_distance, dmin)
        self.positions, self.task_state, self._bins, self._hist = x, res.state, None, None
        self.t += 1
        return StepOutput(res.reward, self.t >= self.horizon, u, res.record)

    # -- observations ----------------------------------------------------
    @property
    def obs_dim(self) -> int:
        """MFC observation size: M histogram bins + the task's extras."""
        return self.space.num_bins + self.task.extra_dim(self.space)

    def histogram(self) -> torch.Tensor:
        """Histogram of mu_t ``[B, M]`` (fractions of the agents still flying)."""
        if self._hist is None:
            self.bins
        return self._hist

    def observation(self) -> torch.Tensor:
        """MFC observation ``[B, obs_dim]``: histogram of mu_t (or the :attr:`observed_histogram`
        put in its place), then the task's extras."""
        ex = self.task.extras(self.task_state, self.t, self.space, self.batch_size, self.dtype)
        h = self.histogram() if self.observed_histogram is None else self.observed_histogram
        return torch.cat((h, ex.to(self.device)), dim=1)

    def agent_observation(self) -> torch.Tensor:
        """MARL observation ``[B, N, obs_dim + D]``: the MFC observation plus the own position."""
        o = self.observation()
        B, N = self.batch_size, self.agents
        return torch.cat((o[:, None, :].expand(B, N, o.shape[1]), self.positions), dim=2)


def flying_histogram(bins: torch.Tensor, flying: torch.Tensor, num_bins: int, dtype=torch.float64) -> torch.Tensor:
    """Histogram ``[B, M]`` of the agents with ``flying [B, N]`` (fractions of those; zeros where none)."""
    from ..core.space import histogram_of_bins

    h = histogram_of_bins(bins, num_bins, flying.to(dtype), normalise=False, dtype=dtype)
    return h / flying.sum(dim=1, keepdim=True).clamp(min=1).to(dtype)


class MFCView:
    """Single-agent view of the MFC MDP: observe histograms (+ extras), act with the
    raw decision-rule vector ``[B, M * 2D]`` (144 for the paper)."""

    def __init__(self, env: SwarmEnv):
        self.env = env
        self.obs_dim = env.obs_dim
        self.act_dim = DecisionRules.raw_size(env.space)

    def reset(self, seeds) -> torch.Tensor:
        self.env.reset(seeds)
        return self.env.observation()

    def step(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool, StepOutput]:
        out = self.env.step(DecisionRules.from_raw(raw.to(self.env.dtype), self.env.space))
        return self.env.observation(), out.reward, out.done, out


class MARLView:
    """N-agent view with parameter sharing: agent i observes the MFC observation
    plus its own position and emits its own raw Gaussian parameters ``[B, N, 2D]``;
    all agents get the common reward."""

    def __init__(self, env: SwarmEnv):
        self.env = env
        self.obs_dim = env.obs_dim + env.space.dim
        self.act_dim = 2 * env.space.dim

    def reset(self, seeds) -> torch.Tensor:
        self.env.reset(seeds)
        return self.env.agent_observation()

    def step(self, raw_agents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool, StepOutput]:
        e = self.env
        u = draw_agent_moves(raw_agents.to(e.dtype), e.seeds, e.t, e.space)
        out = e.step(Moves(u))
        return e.agent_observation(), out.reward, out.done, out
