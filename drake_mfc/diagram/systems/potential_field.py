"""PotentialFieldAvoidance: the artificial-potential-field velocities of docs/model.md."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from ...core.avoidance import Avoidance, StepStats, velocities_array
from ...core.space import Space


class PotentialFieldAvoidance(LeafSystem):
    """Velocities from ``positions`` and held ``targets`` (both N*D)::

        v^i = gain [ (xhat^i - x^i) + c_rep sum_{j != i, d_ij <= range} (1/d_ij - 1/range) (x^i - x^j) / d_ij^3 ]

    computed by :func:`drake_mfc.core.avoidance.velocities`. ``c_rep``, ``gain`` and
    ``range`` are numeric parameters (in the context, so a user can change them
    per simulation); outputs ``velocities`` (N*D, saturated at the scenario's
    ``max_speed``), ``min_distance`` (the minimal inter-agent distance at these
    positions) and ``step_stats`` (this substep's largest step ``h |v|`` and step
    ratio ``h |v^i| / min(range, d_i)``, for the stability check), computed
    together once per substep in one cache entry.
    """

    def __init__(self, agents: int, space: Space, avoidance: Avoidance):
        LeafSystem.__init__(self)
        self.set_name("potential_field_avoidance")
        self.N, self.D, self.space, self.avoidance = agents, space.dim, space, avoidance
        n = agents * space.dim
        self._pos = self.DeclareVectorInputPort("positions", n)
        self._tgt = self.DeclareVectorInputPort("targets", n)
        self._params = self.DeclareNumericParameter(BasicVector([avoidance.c_rep, avoidance.gain, avoidance.range]))
        self._cache = self.DeclareCacheEntry(
            "velocities and minimal distance",
            ValueProducer(allocate=AbstractValue.Make((np.zeros(n), math.inf, np.zeros(2))).Clone, calc=self._calc),
            prerequisites_of_calc={self.all_input_ports_ticket(), self.all_parameters_ticket()})
        self.DeclareVectorOutputPort("velocities", n, self._velocities,
                                     prerequisites_of_calc={self._cache.ticket()})
        self.DeclareVectorOutputPort("min_distance", 1, self._min_distance,
                                     prerequisites_of_calc={self._cache.ticket()})
        self.DeclareVectorOutputPort("step_stats", 2, self._step_stats,
                                     prerequisites_of_calc={self._cache.ticket()})

    def parameters(self, context) -> Avoidance:
        c, g, r = (float(v) for v in context.get_numeric_parameter(self._params).value())
        last = getattr(self, "_last", None)
        if last is None or last[0] != (c, g, r):          # validated once per parameter change
            self._last = last = ((c, g, r), dataclasses.replace(self.avoidance, c_rep=c, gain=g, range=r))
        return last[1]

    def set_parameters(self, context, c_rep=None, gain=None, range=None) -> None:
        """Change the potential field in ``context`` (validated like a scenario's)."""
        av = self.parameters(context)
        av = dataclasses.replace(av, **{k: v for k, v in (("c_rep", c_rep), ("gain", gain), ("range", range))
                                        if v is not None})
        context.get_mutable_numeric_parameter(self._params).SetFromVector([av.c_rep, av.gain, av.range])

    def _calc(self, context, value):
        x = self._pos.Eval(context).reshape(1, self.N, self.D)
        t = self._tgt.Eval(context).reshape(1, self.N, self.D)
        st = StepStats(1)
        v, dmin2 = velocities_array(x, t, self.parameters(context), self.space, want_min=True, stats=st)
        value.set_value((v.reshape(-1), math.sqrt(float(dmin2[0])), np.array([st.max_step[0], st.max_ratio[0]])))

    def _velocities(self, context, output):
        output.SetFromVector(self._cache.Eval(context)[0])

    def _min_distance(self, context, output):
        output.SetAtIndex(0, self._cache.Eval(context)[1])

    def _step_stats(self, context, output):
        output.SetFromVector(self._cache.Eval(context)[2])
