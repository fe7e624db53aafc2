"""The task interface and its registry.

A task is a stateless description (its parameters); everything that changes
during an episode lives in a ``TaskState`` (a dict of tensors with a leading
batch axis), so the environment, the Drake diagram and the controllers can hold
and copy it. The engine never imports a task module by name: tasks register
themselves with :func:`register`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from ..errors import ConfigError
from ..space import Space

TaskState = dict[str, torch.Tensor]

_REGISTRY: dict[str, type["Task"]] = {}


def register(cls: type["Task"]) -> type["Task"]:
    _REGISTRY[cls.name] = cls
    return cls


def task_names() -> list[str]:
    return sorted(_REGISTRY)


def make_task(name: str, params: dict[str, Any] | None = None) -> "Task":
    """Task ``name`` with ``params`` (unknown keys and bad values are a ConfigError)."""
    if name not in _REGISTRY:
        raise ConfigError("task", name, ", ".join(task_names()))
    cls = _REGISTRY[name]
    params = dict(params or {})
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(params) - known)
    if unknown:
        raise ConfigError(f"task_params.{unknown[0]}", params[unknown[0]],
                          f"parameters of task {name!r}: {', '.join(sorted(known)) or 'none'}")
    return cls(**params)


@dataclass
class StepResult:
    """What a task returns for one epoch: ``reward [B]``, the new state and what
    the rollout records (``target_samples [B, S, D]`` or ``tasks [B, K, 4]``)."""

    reward: torch.Tensor
    state: TaskState
    record: dict[str, torch.Tensor] = field(default_factory=dict)


@dataclass(frozen=True)
class Task:
    """Base class. Subclasses set the class attributes and implement the methods."""

    name: ClassVar[str] = ""
    default_steps: ClassVar[int] = 0
    #: open-loop control needs a deterministic mean-field limit (SPEC)
    deterministic_limit: ClassVar[bool] = True
    #: key of the per-epoch record in rollout.npz
    record_key: ClassVar[str | None] = None

    def extra_dim(self, space: Space) -> int:
        """Size of the observation extras appended to the histogram."""
        return 0

    def reset(self, seeds: torch.Tensor, space: Space, dtype=torch.float64) -> TaskState:
        return {}

    def extras(self, state: TaskState, t: int, space: Space, batch: int,
               dtype=torch.float64) -> torch.Tensor:
        """Observation extras ``[B, extra_dim]`` at epoch t."""
        return torch.zeros((batch, 0), dtype=dtype)

    def step(self, positions: torch.Tensor, moves: torch.Tensor, t: int, seeds: torch.Tensor,
             state: TaskState, space: Space, need_reward: bool = True) -> StepResult:
        """Reward of epoch t from ``x_t [B, N, D]`` and ``u_t [B, N, D]``, then the state for t+1."""
        raise NotImplementedError

    def extras_bounds(self, space: Space) -> tuple[float, float]:
        """Bounds of the extras (for observation spaces)."""
        return (0.0, 1.0)

    def point_slots(self, space: Space) -> tuple[int, int] | None:
        """Where the extras list points (``(x_1..x_D, remaining, active)`` each):
        ``(offset in the extras, count)``, or None (what ``--network binwise`` reads)."""
        return None


def positive_number(owner: str, name: str, value, allow_zero: bool = False):
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ConfigError(f"task_params.{name}", value, f"a number {'>=' if allow_zero else '>'} 0 ({owner})")


def positive_int(owner: str, name: str, value):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"task_params.{name}", value, f"an integer >= 1 ({owner})")
