"""The task interface and its registry.

A task is a stateless description (its parameters); everything that changes
during an episode lives in a ``TaskState`` (a dict of tensors with a leading
batch axis), so the environment, the Drake diagram and the controllers can hold
and copy it. The engine never imports a task module by name: tasks register
themselves with :func:`register`.

A scenario's ``task`` is a registered name (the four of docs/model.md), a task of the
user's own code as ``package.module:Class`` or ``path/to/file.py:Class`` (a
:class:`Task` subclass; imported on first use, the current folder on the import
path), or the name of an installed package's entry point in the group
``drake_mfc.tasks`` (docs/extending.md).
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
#: tasks named by ``module:Class`` or an entry point, resolved once
_LOADED: dict[str, type["Task"]] = {}
ENTRY_POINT_GROUP = "drake_mfc.tasks"


def register(cls: type["Task"]) -> type["Task"]:
    _REGISTRY[cls.name] = cls
    return cls


def task_names() -> list[str]:
    return sorted(_REGISTRY)


def load_object(spec: str, what: str):
    """The object ``module:attr`` (an importable module, or a ``.py`` file path)
    names; ``what`` names the setting in errors."""
    import importlib
    import importlib.util
    import os
    import sys
    from pathlib import Path

    mod_name, _, attr = spec.rpartition(":")
    if not mod_name or not attr:
        raise ConfigError(what, spec, "module:Name or path/to/file.py:Name")
    try:
        if mod_name.endswith(".py"):
            path = Path(mod_name).expanduser().resolve()
            if not path.is_file():
                raise ConfigError(what, spec, f"an existing Python file ({path} does not exist)")
            key = f"drake_mfc_user_{abs(hash(str(path)))}"
            module = sys.modules.get(key)
            if module is None:
                module_spec = importlib.util.spec_from_file_location(key, path)
                module = importlib.util.module_from_spec(module_spec)
                sys.modules[key] = module
                try:
                    module_spec.loader.exec_module(module)
                except BaseException:
                    del sys.modules[key]
                    raise
        else:
            if os.getcwd() not in sys.path and "" not in sys.path:
                sys.path.insert(0, os.getcwd())       # the console script does not put "." on the path
            module = importlib.import_module(mod_name)
    except ConfigError:
        raise
    except ImportError as e:
        raise ConfigError(what, spec, f"an importable module ({type(e).__name__}: {e})") from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ConfigError(what, spec, f"a name defined in {mod_name}") from None


def task_class(name: str) -> type["Task"]:
    """The task class a scenario's ``task`` names (module docstring)."""
    if name in _REGISTRY:
        return _REGISTRY[name]
    if name in _LOADED:
        return _LOADED[name]
    allowed = ", ".join(task_names()) + ", module:Class or file.py:Class of your own code, or an entry point " \
        f"of the group {ENTRY_POINT_GROUP}"
    if not isinstance(name, str) or not name:
        raise ConfigError("task", name, allowed)
    if ":" in name:
        cls = load_object(name, "task")
    else:
        from importlib.metadata import entry_points

        eps = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
        if not eps:
            raise ConfigError("task", name, allowed)
        cls = eps[0].load()
    if not (isinstance(cls, type) and issubclass(cls, Task) and dataclasses.is_dataclass(cls) and cls.name):
        raise ConfigError("task", name, "a frozen dataclass subclass of drake_mfc.core.tasks.Task with a name")
    _LOADED[name] = cls
    return cls


def make_task(name: str, params: dict[str, Any] | None = None) -> "Task":
    """Task ``name`` with ``params`` (unknown keys and bad values are a ConfigError)."""
    cls = task_class(name)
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
    #: open-loop control needs a deterministic mean-field limit (docs/model.md, "Decentralised open-loop control")
    deterministic_limit: ClassVar[bool] = True
    #: key of the per-epoch record in rollout.npz
    record_key: ClassVar[str | None] = None
    #: task parameters that set how the reward is measured, not the task (a policy
    #: trained with other values of these is not warned about)
    measurement_params: ClassVar[tuple[str, ...]] = ()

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


def episode_rewards(task: "Task", space: Space, positions, moves, seed: int) -> torch.Tensor:
    """Rewards ``[T]`` of one swarm's episode ``x_0 .. x_{T-1}`` (``positions [T(+1), N, D]``)
    with moves ``[T, N, D]``, the task's state run forward from its reset for ``seed``: the
    reward meter's r_t = r(x_t, u_t, s_t), e.g. of positions measured in flight."""
    x = torch.as_tensor(positions, dtype=torch.float64)
    u = torch.as_tensor(moves, dtype=torch.float64)
    seeds = torch.tensor([int(seed)], dtype=torch.int64)
    state = task.reset(seeds, space)
    out = []
    for t in range(u.shape[0]):
        res = task.step(x[t][None], u[t][None], t, seeds, state, space, need_reward=True)
        out.append(res.reward[0])
        state = res.state
    return torch.stack(out) if out else torch.zeros(0, dtype=torch.float64)

