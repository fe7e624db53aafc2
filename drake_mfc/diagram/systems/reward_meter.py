"""RewardMeter: the per-epoch reward of the task."""
from __future__ import annotations

import math

import numpy as np
import torch
from pydrake.systems.framework import LeafSystem

from ...scenario import Scenario
from ._common import HOLD_OFFSET, Seeded, TaskStateLayout, epoch_of


class RewardMeter(LeafSystem, Seeded):
    """At every epoch (offset 0.005) computes r_t from ``positions`` x_t,
    ``moves`` u_t and (tasks with a state) ``task_state`` s_t with the task's
    reward (:meth:`drake_mfc.core.tasks.Task.step`), and holds it, with the return so
    far and the epoch's record (formation / moving Gaussian: the target samples
    ``S*D``; task allocation: the tasks ``K*4`` before processing), as discrete
    state. Outputs ``reward``, ``return`` and ``record``.
    """

    def __init__(self, scenario: Scenario, task_layout: TaskStateLayout | None = None):
        LeafSystem.__init__(self)
        self.set_name("reward_meter")
        self.scenario, self.space, self.task = scenario, scenario.space, scenario.task_obj
        self.N, self.D = scenario.agents, scenario.space.dim
        self._declare_seed()
        n = self.N * self.D
        self._pos = self.DeclareVectorInputPort("positions", n)
        self._moves = self.DeclareVectorInputPort("moves", n)
        self.layout = task_layout
        self._task = self.DeclareVectorInputPort("task_state", task_layout.size) if task_layout else None
        probe = self.task.step(torch.zeros(1, self.N, self.D, dtype=torch.float64),
                               torch.zeros(1, self.N, self.D, dtype=torch.float64), 0,
                               torch.zeros(1, dtype=torch.int64),
                               self.task.reset(torch.zeros(1, dtype=torch.int64), self.space), self.space,
                               need_reward=False)
        self.record_shape = {k: tuple(v.shape[1:]) for k, v in probe.record.items()}
        self.record_size = sum(int(np.prod(s)) for s in self.record_shape.values())
        self._state = self.DeclareDiscreteState(2 + self.record_size)
        self.DeclarePeriodicDiscreteUpdateEvent(scenario.avoidance.dt, HOLD_OFFSET, self._measure)
        tk = {self.discrete_state_ticket(self._state)}
        self.DeclareVectorOutputPort("reward", 1, lambda c, o: o.SetAtIndex(0, self._vec(c)[0]),
                                     prerequisites_of_calc=tk)
        self.DeclareVectorOutputPort("return", 1, lambda c, o: o.SetAtIndex(0, self._vec(c)[1]),
                                     prerequisites_of_calc=tk)
        self.DeclareVectorOutputPort("record", self.record_size, lambda c, o: o.SetFromVector(self._vec(c)[2:]),
                                     prerequisites_of_calc=tk)

    def _vec(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state).value()

    def set_initial_state(self, context, seed: int) -> None:
        self.set_seed(context, seed)
        v = np.zeros(2 + self.record_size)
        v[0] = math.nan
        context.SetDiscreteState(int(self._state), v)

    def _measure(self, context, discrete_state):
        k = epoch_of(context.get_time(), self.scenario.avoidance.dt, HOLD_OFFSET)
        x = torch.from_numpy(self._pos.Eval(context).reshape(1, self.N, self.D).copy())
        u = torch.from_numpy(self._moves.Eval(context).reshape(1, self.N, self.D).copy())
        state = self.layout.unflatten(self._task.Eval(context)) if self._task is not None else {}
        res = self.task.step(x, u, k, self.seed(context), state, self.space, need_reward=True)
        r = float(res.reward[0])
        rec = [res.record[key][0].reshape(-1).numpy() for key in self.record_shape]
        prev = self._vec(context)
        discrete_state.get_mutable_vector(int(self._state)).SetFromVector(
            np.concatenate(([r, prev[1] + r], *rec)))
