"""PolicyController and OpenLoopController: decide every agent's move once per epoch."""
from __future__ import annotations

import numpy as np
import torch
from pydrake.systems.framework import LeafSystem

from ...core import dynamics
from ...env.controllers import Controller
from ...env.swarm import SwarmEnv
from ...core.rules import DecisionRules
from ...scenario import Scenario
from ._common import Seeded, TaskStateLayout, epoch_of


class _EpochController(LeafSystem, Seeded):
    """Common shell: state ``[moves (N*D), targets (N*D)]`` updated at every epoch
    (period ``dt``, offset 0); outputs ``moves`` (u_t) and ``targets``
    ``clip_X(x_t + u_t + eps_t)`` from :func:`drake_mfc.core.dynamics.targets`."""

    def __init__(self, scenario: Scenario, name: str):
        LeafSystem.__init__(self)
        self.set_name(name)
        self.scenario, self.space = scenario, scenario.space
        self.N, self.D = scenario.agents, scenario.space.dim
        n = self.N * self.D
        self._declare_seed()
        self._env = SwarmEnv(scenario, avoidance=False)
        self._pos = self.DeclareVectorInputPort("positions", n)
        self._state = self.DeclareDiscreteState(2 * n)
        self.DeclarePeriodicDiscreteUpdateEvent(scenario.avoidance.dt, 0.0, self._decide)
        self.DeclareVectorOutputPort("moves", n, lambda c, o: o.SetFromVector(self._vec(c)[:n]),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._state)})
        self.DeclareVectorOutputPort("targets", n, lambda c, o: o.SetFromVector(self._vec(c)[n:]),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._state)})

    def _vec(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state).value()

    def _positions(self, context) -> torch.Tensor:
        return torch.from_numpy(self._pos.Eval(context).reshape(1, self.N, self.D).copy())

    def moves(self, context, k: int) -> torch.Tensor:
        """Moves ``[1, N, D]`` of epoch k (after putting the inputs into ``self._env``)."""
        raise NotImplementedError

    def _decide(self, context, discrete_state):
        k = epoch_of(context.get_time(), self.scenario.avoidance.dt)
        u = self.moves(context, k)
        x = self._env.positions
        xhat = dynamics.targets(x, u, self._env.seeds, k, self.space, self.scenario.noise.std)
        discrete_state.get_mutable_vector(int(self._state)).SetFromVector(
            np.concatenate((u.reshape(-1).numpy(), xhat.reshape(-1).numpy())))


class PolicyController(_EpochController):
    """Closed loop: reads ``positions``, ``histogram``, (for tasks with a
    state) ``task_state`` and, where the plant has it, ``flying``; evaluates the policy or built-in controller once per
    epoch on that information and draws every agent's move from its decision
    rule (stream MOVE, the same numbers as the environment).

    ``controller_factory(env)`` builds the controller (see
    :func:`drake_mfc.env.evaluate.resolve_controller`); controllers with memory
    (the oracles' assignments) keep it in this system, so simulate one context
    at a time.
    """

    def __init__(self, scenario: Scenario, controller_factory, task_layout: TaskStateLayout | None = None):
        super().__init__(scenario, "policy_controller")
        self._hist = self.DeclareVectorInputPort("histogram", self.space.num_bins)
        #: optional: 1 for an agent still in the swarm, 0 for one that left (a plant of the lab's fleet
        #: has it); unconnected, every agent counts
        self._flying = self.DeclareVectorInputPort("flying", self.N)
        self.layout = task_layout
        self._task = self.DeclareVectorInputPort("task_state", task_layout.size) if task_layout else None
        self.controller: Controller = controller_factory(self._env)

    def moves(self, context, k: int) -> torch.Tensor:
        env = self._env
        state = self.layout.unflatten(self._task.Eval(context)) if self._task is not None else {}
        hist = torch.from_numpy(self._hist.Eval(context)[None, :].copy())
        flying = (torch.from_numpy(self._flying.Eval(context)[None, :] > 0.5)
                  if self._flying.HasValue(context) else None)
        env.set_state(self.seed(context), k, self._positions(context), state, histogram=hist, flying=flying)
        if k == 0:
            self.controller.reset(env)
        return env.moves_of(self.controller.act(env))


class OpenLoopController(_EpochController):
    """Decentralised open loop (docs/model.md): holds the decision rules h_0 .. h_{T-1}
    computed beforehand (by one rollout of the policy on a large swarm, see
    :func:`drake_mfc.env.evaluate.open_loop_rules`) and makes every agent draw from
    h_t at its own position only; its one input is ``positions``."""

    def __init__(self, scenario: Scenario, rules: list[DecisionRules]):
        super().__init__(scenario, "open_loop_controller")
        self.rules = rules

    def moves(self, context, k: int) -> torch.Tensor:
        if k >= len(self.rules):
            return torch.zeros((1, self.N, self.D), dtype=torch.float64)
        env = self._env
        env.set_state(self.seed(context), k, self._positions(context), {})
        return env.moves_of(self.rules[k])
