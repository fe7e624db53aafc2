"""Moving Gaussian, task 4 of docs/model.md (the flight experiment's variant), 100 epochs::

    r_t = -W1(mu_t^N, N(c_t, variance I)),   c_t = radius (cos 2 pi t / period, sin 2 pi t / period)

**[choice]** radius 1, variance 0.05, period 50 epochs; W1 against
``target_samples`` fresh samples each epoch; the observation adds the phase
``(cos, sin)(2 pi t / period)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import rng, transport
from .base import StepResult, Task, positive_int, positive_number, register


@register
@dataclass(frozen=True)
class MovingGaussian(Task):
    name = "moving_gaussian"
    default_steps = 100
    record_key = "target_samples"
    measurement_params = ("target_samples",)

    radius: float = 1.0
    variance: float = 0.05
    period: float = 50.0
    target_samples: int = 300

    def __post_init__(self):
        positive_number(self.name, "radius", self.radius, allow_zero=True)
        positive_number(self.name, "variance", self.variance)
        positive_number(self.name, "period", self.period)
        positive_int(self.name, "target_samples", self.target_samples)

    def center(self, t, dim: int = 2, dtype=torch.float64) -> torch.Tensor:
        """Centre ``c_t`` (``[dim]``; the circle lies in the first two axes)."""
        a = 2.0 * math.pi * float(t) / self.period
        c = torch.zeros(dim, dtype=dtype)
        c[0], c[1] = self.radius * math.cos(a), self.radius * math.sin(a)
        return c

    def extra_dim(self, space):
        return 2

    def extras_bounds(self, space):
        return (-1.0, 1.0)

    def extras(self, state, t, space, batch, dtype=torch.float64):
        a = 2.0 * math.pi * float(t) / self.period
        return torch.tensor([math.cos(a), math.sin(a)], dtype=dtype).expand(batch, 2).clone()

    def step(self, positions, moves, t, seeds, state, space, need_reward=True):
        B, N, D = positions.shape
        z = rng.normal(seeds, rng.Stream.TARGET, t, (self.target_samples, D), dtype=positions.dtype)
        y = self.center(t, D, positions.dtype).to(positions.device) + math.sqrt(self.variance) * z
        r = -transport.w1(positions, y) if need_reward else torch.zeros(B, dtype=positions.dtype)
        return StepResult(r.to(positions.dtype), state, {"target_samples": y})
