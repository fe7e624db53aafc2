"""TaskSource: the task's own state over the episode (task allocation's
arrivals, processing and removal; the moving Gaussian's phase)."""
from __future__ import annotations

import numpy as np
import torch
from pydrake.systems.framework import LeafSystem

from ...scenario import Scenario
from ._common import HOLD_OFFSET, Seeded, TaskStateLayout, epoch_of


class TaskSource(LeafSystem, Seeded):
    """Discrete state: the task state s_t (flattened, see :class:`TaskStateLayout`).

    At every epoch (offset 0.005, after the controllers decided) it advances
    ``s_t -> s_{t+1}`` with the task's own step (:meth:`drake_mfc.core.tasks.Task.step`)
    on ``positions`` x_t and ``moves`` u_t. Outputs ``task_state`` and
    ``extras`` (what the MFC observation appends to the histogram: task
    allocation's weighted task histogram, the moving Gaussian's (cos, sin)
    phase), both for the current epoch.
    """

    def __init__(self, scenario: Scenario):
        LeafSystem.__init__(self)
        self.set_name("task_source")
        self.scenario, self.space, self.task = scenario, scenario.space, scenario.task_obj
        self.N, self.D = scenario.agents, scenario.space.dim
        self._declare_seed()
        self.layout = TaskStateLayout(self.task.reset(torch.zeros(1, dtype=torch.int64), self.space))
        n = self.N * self.D
        self._pos = self.DeclareVectorInputPort("positions", n)
        self._moves = self.DeclareVectorInputPort("moves", n)
        self._state = self.DeclareDiscreteState(max(1, self.layout.size))
        self.DeclarePeriodicDiscreteUpdateEvent(scenario.avoidance.dt, HOLD_OFFSET, self._advance)
        self.DeclareVectorOutputPort("task_state", self.layout.size,
                                     lambda c, o: o.SetFromVector(self._vec(c)),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._state)})
        self.DeclareVectorOutputPort("extras", self.task.extra_dim(self.space), self._extras,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._state),
                                                            self.time_ticket()})

    def _vec(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state).value()[: self.layout.size]

    def state(self, context):
        return self.layout.unflatten(self._vec(context))

    def set_initial_state(self, context, seed: int) -> None:
        self.set_seed(context, seed)
        s = self.task.reset(self.seed(context), self.space)
        v = self.layout.flatten(s)
        context.SetDiscreteState(int(self._state), v if v.size else np.zeros(1))

    def _advance(self, context, discrete_state):
        k = epoch_of(context.get_time(), self.scenario.avoidance.dt, HOLD_OFFSET)
        x = torch.from_numpy(self._pos.Eval(context).reshape(1, self.N, self.D).copy())
        u = torch.from_numpy(self._moves.Eval(context).reshape(1, self.N, self.D).copy())
        res = self.task.step(x, u, k, self.seed(context), self.state(context), self.space, need_reward=False)
        v = self.layout.flatten(res.state)
        if v.size:
            discrete_state.get_mutable_vector(int(self._state)).SetFromVector(v)

    def _extras(self, context, output):
        k = epoch_of(context.get_time(), self.scenario.avoidance.dt)
        output.SetFromVector(self.task.extras(self.state(context), k, self.space, 1)[0].numpy())
