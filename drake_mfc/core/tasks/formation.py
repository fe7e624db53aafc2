"""Formation, task 2 of docs/model.md, 100 epochs: ``r_t = -W1(mu_t^N, mu*)`` with the exact
empirical W1 (Euclidean cost) against ``target_samples`` fresh samples of the
Gaussian mixture ``mu* = sum_k w_k N(m_k, variance I)`` drawn each epoch from
the episode's streams **[choice]**.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import rng, transport
from ..errors import ConfigError
from .base import StepResult, Task, positive_int, positive_number, register


@dataclass(frozen=True)
class GaussianMixture:
    """``sum_k weights[k] N(means[k], variance I)``."""

    means: tuple[tuple[float, ...], ...]
    weights: tuple[float, ...]
    variance: float

    def sample(self, seeds: torch.Tensor, t, count: int, dim: int, dtype=torch.float64) -> torch.Tensor:
        """``count`` samples per swarm ``[B, count, dim]`` from streams TARGET_COMPONENT/TARGET at step t."""
        means = torch.tensor(self.means, dtype=dtype, device=seeds.device)
        cdf = torch.cumsum(torch.tensor(self.weights, dtype=dtype, device=seeds.device), 0)
        cdf = cdf / cdf[-1]
        u = rng.uniform(seeds, rng.Stream.TARGET_COMPONENT, t, (count,), dtype=dtype)
        comp = torch.searchsorted(cdf, u.contiguous(), right=True).clamp(max=len(self.weights) - 1)
        z = rng.normal(seeds, rng.Stream.TARGET, t, (count, dim), dtype=dtype)
        return means[comp] + math.sqrt(self.variance) * z


def check_mixture(owner: str, means, weights, variance, dim: int = 2):
    if not (isinstance(means, (list, tuple)) and means and all(
            isinstance(m, (list, tuple)) and len(m) == dim for m in means)):
        raise ConfigError("task_params.means", means, f"a non-empty list of {dim}-vectors ({owner})")
    if not (isinstance(weights, (list, tuple)) and len(weights) == len(means)
            and all(isinstance(w, (int, float)) and w > 0 for w in weights)):
        raise ConfigError("task_params.weights", weights, f"{len(means)} positive numbers ({owner})")
    positive_number(owner, "variance", variance)


@register
@dataclass(frozen=True)
class Formation(Task):
    name = "formation"
    default_steps = 100
    record_key = "target_samples"
    measurement_params = ("target_samples",)

    target_samples: int = 300
    means: tuple = ((1.0, 0.0), (-1.0, 0.0))
    weights: tuple = (0.5, 0.5)
    variance: float = 0.05

    def __post_init__(self):
        positive_int(self.name, "target_samples", self.target_samples)
        check_mixture(self.name, self.means, self.weights, self.variance)
        object.__setattr__(self, "means", tuple(tuple(float(v) for v in m) for m in self.means))
        object.__setattr__(self, "weights", tuple(float(w) for w in self.weights))

    @property
    def mixture(self) -> GaussianMixture:
        return GaussianMixture(self.means, self.weights, self.variance)

    def targets(self, seeds, t, space, dtype=torch.float64) -> torch.Tensor:
        return self.mixture.sample(seeds, t, self.target_samples, space.dim, dtype)

    def step(self, positions, moves, t, seeds, state, space, need_reward=True):
        y = self.targets(seeds, t, space, positions.dtype)
        r = -transport.w1(positions, y) if need_reward else torch.zeros(positions.shape[0], dtype=positions.dtype)
        return StepResult(r.to(positions.dtype), state, {"target_samples": y})
