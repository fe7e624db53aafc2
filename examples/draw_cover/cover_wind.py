"""A system of your own in the diagram (docs/extending.md): a steady wind that
every drone's velocity gets on top of what the avoidance commands, placed on
the ``velocities`` wire between the potential field and the swarm plant."""
from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem


class Wind(LeafSystem):
    """``velocities`` (N * D) -> ``velocities`` + the wind (the same for every drone)."""

    def __init__(self, agents: int, wind=(0.02, 0.0)):
        super().__init__()
        self.wind = np.tile(np.asarray(wind, float), agents)
        n = self.wind.size
        self.DeclareVectorInputPort("velocities", n)
        self.DeclareVectorOutputPort("velocities", n, self._out)
        self.set_name("wind")

    def _out(self, context, output: BasicVector):
        output.SetFromVector(self.get_input_port(0).Eval(context) + self.wind)
