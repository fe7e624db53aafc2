"""SwarmPlant: all N positions as one discrete state vector."""
from __future__ import annotations

import math

import numpy as np
import torch
from pydrake.systems.framework import BasicVector, LeafSystem

from ...core import dynamics
from ...core.avoidance import euler_array
from ...scenario import Scenario
from ._common import PLANT_OFFSET, Seeded


class SwarmPlant(LeafSystem, Seeded):
    """The swarm's positions ``x`` (N*D, agent-major) as discrete state.

    With avoidance its periodic update (every ``avoidance.h`` = 0.02, offset
    0.01) is one explicit Euler substep ``x <- clip_X(x + h v)`` with the
    velocities from the ``velocities`` input, and it keeps the minimal
    inter-agent distance seen at the start of the substeps (input
    ``min_distance``) and the largest substep length and step ratio (input
    ``step_stats``, optional: a replacement avoidance system may lack it); without avoidance its update (every epoch, offset 0.01)
    moves every agent to its held target ``clip_X(x + u + eps)`` (input
    ``targets``), which is the finite-swarm epoch of docs/model.md.

    Outputs: ``positions`` (the state) and ``histogram`` (M bin fractions).
    The initial state is ``dynamics.initial_positions`` for the seed, set by
    :meth:`set_initial_state`.
    """

    def __init__(self, scenario: Scenario, avoidance: bool | None = None):
        LeafSystem.__init__(self)
        self.set_name("swarm_plant")
        self.scenario, self.space = scenario, scenario.space
        on = scenario.avoidance_enabled if avoidance is None else avoidance
        self.avoidance = scenario.avoidance if on else None
        self.N, self.D = scenario.agents, scenario.space.dim
        n = self.N * self.D
        self._declare_seed()
        self._x = self.DeclareDiscreteState(n)
        self._dmin = self.DeclareDiscreteState(1)       # running minimal distance (substeps)
        self._stats = self.DeclareDiscreteState(2)      # running max substep length and step ratio
        if self.avoidance is not None:
            self._vel = self.DeclareVectorInputPort("velocities", n)
            self._md = self.DeclareVectorInputPort("min_distance", 1)
            self._ss = self.DeclareVectorInputPort("step_stats", 2)
            self.DeclarePeriodicDiscreteUpdateEvent(self.avoidance.h, PLANT_OFFSET, self._substep)
        else:
            self._tgt = self.DeclareVectorInputPort("targets", n)
            self.DeclarePeriodicDiscreteUpdateEvent(scenario.avoidance.dt, PLANT_OFFSET, self._epoch)
        self.DeclareStateOutputPort("positions", self._x)
        self.DeclareVectorOutputPort("histogram", self.space.num_bins, self._histogram,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._x)})
        #: every agent is in the swarm (a plant of the lab's fleet says which drones left)
        self.DeclareVectorOutputPort("flying", self.N, lambda c, o: o.SetFromVector(np.ones(self.N)),
                                     prerequisites_of_calc={self.nothing_ticket()})

    # -- state -------------------------------------------------------------
    def positions(self, context) -> torch.Tensor:
        """``[1, N, D]`` view of the state (float64)."""
        return torch.from_numpy(context.get_discrete_state(self._x).value().reshape(1, self.N, self.D).copy())

    def set_initial_state(self, context, seed: int) -> None:
        self.set_seed(context, seed)
        x0 = dynamics.initial_positions(self.seed(context), self.N, self.space, self.avoidance)
        context.SetDiscreteState(int(self._x), x0.reshape(-1).numpy())
        context.SetDiscreteState(int(self._dmin), np.array([math.inf]))
        context.SetDiscreteState(int(self._stats), np.zeros(2))

    def set_positions(self, context, positions) -> None:
        """Replace the state with given positions ``[N, D]`` (e.g. where real drones stand)."""
        x = np.asarray(positions, dtype=np.float64).reshape(-1)
        if x.shape != (self.N * self.D,):
            raise ValueError(f"positions: {self.N} x {self.D} values expected, got {np.shape(positions)}")
        context.SetDiscreteState(int(self._x), x)

    def step_stats(self, context) -> tuple[float, float]:
        """Largest substep length and step ratio so far (0, 0 without avoidance or statistics)."""
        v = context.get_discrete_state(self._stats).value()
        return float(v[0]), float(v[1])
    def min_distance(self, context) -> float:
        """Minimal inter-agent distance at the start of every substep so far (+inf without avoidance)."""
        return float(context.get_discrete_state(self._dmin).GetAtIndex(0))

    # -- events ------------------------------------------------------------
    def _substep(self, context, discrete_state):
        # the next-state buffer starts as a copy of the state: update it in place
        x = discrete_state.get_mutable_value(int(self._x)).reshape(1, self.N, self.D)
        euler_array(x, self._vel.Eval(context).reshape(1, self.N, self.D), self.avoidance, self.space)
        d = self._md.Eval(context)[0]
        dm = discrete_state.get_mutable_value(int(self._dmin))
        if d < dm[0]:
            dm[0] = d
        if self._ss.HasValue(context):
            st = discrete_state.get_mutable_value(int(self._stats))
            np.maximum(st, self._ss.Eval(context), out=st)

    def _epoch(self, context, discrete_state):
        discrete_state.get_mutable_vector(int(self._x)).SetFromVector(self._tgt.Eval(context))

    def _histogram(self, context, output: BasicVector):
        output.SetFromVector(self.space.histogram(self.positions(context))[0].numpy())
