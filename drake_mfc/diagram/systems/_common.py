"""Shared pieces of the LeafSystems: event timing, the seed parameter, and
task-state vectors.

Event timing within decision epoch k (time ``2k``; all events at one time see
the values from before that time, see Drake's ``discrete_systems.h``)::

    2k + 0        controllers: decide u_k from x_k (and the task state s_k)
    2k + 0.005    zero-order hold samples the targets; task source: s_{k+1};
                  reward meter: r_k from (x_k, u_k, s_k)
    2k + 0.01     plant: first substep (then every 0.02 up to 2k + 1.99), or
                  the whole epoch without avoidance
    2(k+1)        loggers publish x_{k+1}, u_k, r_k (publish events run at the
                  end of the step reaching that time, before its updates)

The offsets make every consumer see the values decided earlier in the same
epoch: with all events at 2k the plant's first substep would still fly to the
previous epoch's targets (FACTS: off by 0.06 after one epoch).
"""
from __future__ import annotations

import numpy as np
import torch
from pydrake.systems.framework import BasicVector

from ...core.tasks import TaskState

HOLD_OFFSET = 0.005
PLANT_OFFSET = 0.01


def epoch_of(time: float, period: float, offset: float = 0.0) -> int:
    """Index k of the epoch whose event at ``k * period + offset`` is running."""
    return int(round((time - offset) / period))


class Seeded:
    """Mixin: a numeric parameter ``seed`` (held in the context) for the core's
    counter-based streams."""

    def _declare_seed(self):
        self._seed_index = self.DeclareNumericParameter(BasicVector([0.0]))

    def seed(self, context) -> torch.Tensor:
        return torch.tensor([int(context.get_numeric_parameter(self._seed_index).GetAtIndex(0))],
                            dtype=torch.int64)

    def set_seed(self, context, seed: int) -> None:
        if abs(int(seed)) >= 2 ** 53:
            raise ValueError(f"seed {seed} does not fit a double exactly (|seed| < 2**53)")
        context.get_mutable_numeric_parameter(self._seed_index).SetAtIndex(0, float(int(seed)))


class TaskStateLayout:
    """A task state (dict of ``[1, ...]`` tensors) <-> one flat vector, keys sorted."""

    def __init__(self, template: TaskState):
        self.keys = sorted(template)
        self.shapes = {k: tuple(template[k].shape[1:]) for k in self.keys}
        self.sizes = {k: int(np.prod(self.shapes[k])) if self.shapes[k] else 1 for k in self.keys}
        self.size = sum(self.sizes.values())

    def flatten(self, state: TaskState) -> np.ndarray:
        if not self.keys:
            return np.zeros(0)
        return np.concatenate([state[k].detach().cpu().to(torch.float64).reshape(-1).numpy() for k in self.keys])

    def unflatten(self, vec) -> TaskState:
        out, i = {}, 0
        v = torch.from_numpy(np.array(vec, dtype=np.float64))
        for k in self.keys:
            n = self.sizes[k]
            out[k] = v[i:i + n].reshape((1, *self.shapes[k])).clone()
            i += n
        return out
