"""Aggregation (rendezvous), task 1 of docs/model.md, 50 epochs::

    r_t = -(1/N) sum_i |x_t^i - xbar_t| - move_cost (1/N) sum_i |u_t^i|
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import _kernels
from .base import StepResult, Task, positive_number, register


@register
@dataclass(frozen=True)
class Aggregation(Task):
    name = "aggregation"
    default_steps = 50

    move_cost: float = 0.3

    def __post_init__(self):
        positive_number(self.name, "move_cost", self.move_cost, allow_zero=True)

    def step(self, positions, moves, t, seeds, state, space, need_reward=True):
        if positions.device.type == "cpu":
            out = torch.empty(positions.shape[0], dtype=torch.float64)
            _kernels.aggregation_reward(_kernels.as_array(positions), _kernels.as_array(moves), float(self.move_cost), out.numpy())
            return StepResult(out.to(positions.dtype), state)
        return StepResult(self.reward_reference(positions, moves), state)

    def reward_reference(self, positions, moves):
        """Plain torch reward (any device; the CPU kernel is tested against it)."""
        centroid = positions.mean(dim=1, keepdim=True)
        spread = torch.linalg.vector_norm(positions - centroid, dim=-1).mean(dim=1)
        effort = torch.linalg.vector_norm(moves, dim=-1).mean(dim=1)
        return -spread - self.move_cost * effort
