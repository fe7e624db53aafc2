"""Scenario files (``diagrams/*.yaml``): one typed, validated config per run.

Example (every key but ``task`` is optional; values shown are the defaults)::

    task: formation            # aggregation | formation | task_allocation | moving_gaussian
    agents: 300
    steps: 100                 # default: the task's episode length
    seed: 0
    policy: oracle             # a built-in controller name or a policy file
    control: closed_loop       # closed_loop | open_loop
    open_loop_agents: 10000    # swarm size of the rollout that fixes open-loop rules
    prior_agents: null         # closed loop: the mean-field observer's N0 (null: the policy's own; 0: none)
    avoidance:
      enabled: false
      c_rep: 0.001
      gain: 1.5
      range: 1.0
      substeps: 100
      dt: 2.0
      init_min_distance: 0.1
      max_speed: null          # speed limit before each Euler substep (null: the model's formula exactly)
      stable_fraction: 0.5     # a substep longer than this x min(range, neighbour distance) is unstable
    noise: {std: [0.0, 0.0]}
    space: {low: [-2, -2], high: [2, 2], u_max: 0.2, bins: 6}
    task_params: {}            # the task's own parameters (see drake_mfc.core.tasks)

Unknown keys, wrong types and out-of-range values raise :class:`ConfigError`
naming the field, the value and what is allowed.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


from .core.avoidance import Avoidance
from .core.errors import ConfigError
from .core.space import Space
from .core.tasks import Task, make_task, task_class, task_names

CONTROL_MODES = ("closed_loop", "open_loop")


@dataclass(frozen=True)
class Noise:
    """Optional i.i.d. Gaussian move noise, standard deviation per axis."""

    std: tuple[float, ...] = (0.0, 0.0)

    def __post_init__(self):
        if not (isinstance(self.std, (list, tuple)) and all(
                isinstance(s, (int, float)) and not isinstance(s, bool) and s >= 0 and math.isfinite(s)
                for s in self.std)):
            raise ConfigError("noise.std", self.std, "a list of numbers >= 0, one per axis")
        object.__setattr__(self, "std", tuple(float(s) for s in self.std))

    @property
    def enabled(self) -> bool:
        return any(s > 0 for s in self.std)


@dataclass(frozen=True)
class Scenario:
    task: str
    agents: int = 300
    steps: int | None = None
    seed: int = 0
    policy: str = "oracle"
    control: str = "closed_loop"
    open_loop_agents: int = 10_000
    #: the mean-field observer's weight of the prediction, in agents (N0 of
    #: drake_mfc.env.observer); None: the policy's own (its header's ``prior_agents``)
    prior_agents: float | None = None
    avoidance_enabled: bool = False
    avoidance: Avoidance = field(default_factory=Avoidance)
    noise: Noise = field(default_factory=Noise)
    space: Space = field(default_factory=Space)
    task_params: dict = field(default_factory=dict)
    name: str = ""

    def __post_init__(self):
        task_class(self.task)                 # a known name, module:Class or an entry point
        _int("agents", self.agents, 1)
        if self.steps is not None:
            _int("steps", self.steps, 1)
        _int("seed", self.seed, 0)
        _int("open_loop_agents", self.open_loop_agents, 1)
        if self.prior_agents is not None:
            if isinstance(self.prior_agents, bool) or not isinstance(self.prior_agents, (int, float)) \
                    or not self.prior_agents >= 0:
                raise ConfigError("prior_agents", self.prior_agents,
                                  "null (the policy's own), 0 (the histogram as measured), a number of agents > 0, "
                                  "or .inf (the open loop's prediction only)")
            object.__setattr__(self, "prior_agents", float(self.prior_agents))
        if not isinstance(self.policy, str) or not self.policy:
            raise ConfigError("policy", self.policy, "a built-in controller name or a policy file path")
        if self.control not in CONTROL_MODES:
            raise ConfigError("control", self.control, ", ".join(CONTROL_MODES))
        if not isinstance(self.avoidance_enabled, bool):
            raise ConfigError("avoidance.enabled", self.avoidance_enabled, "true or false")
        if len(self.noise.std) != self.space.dim:
            raise ConfigError("noise.std", list(self.noise.std), f"{self.space.dim} numbers (one per axis)")
        object.__setattr__(self, "_task", make_task(self.task, self.task_params))
        if self.control == "open_loop" and not self._task.deterministic_limit:
            raise ConfigError("control", self.control,
                              f"closed_loop for {self.task} (its mean-field limit is random, so open-loop "
                              "rules computed beforehand do not apply; docs/model.md)")

    @property
    def task_obj(self) -> Task:
        return self._task

    @property
    def horizon(self) -> int:
        """Number of decision epochs T of an episode."""
        return self.steps if self.steps is not None else self._task.default_steps

    @property
    def open_loop(self) -> bool:
        return self.control == "open_loop"

    @property
    def c_rep(self) -> float | None:
        """Repulsion coefficient when avoidance is on, else None."""
        return self.avoidance.c_rep if self.avoidance_enabled else None

    def replace(self, **changes) -> "Scenario":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_options(self, agents=None, seed=None, policy=None, c_rep=None,
                     open_loop=None, avoidance=None, max_speed=None, prior_agents=None) -> "Scenario":
        """Apply command-line overrides. ``c_rep`` switches avoidance on with that
        coefficient; ``avoidance=False`` switches it off; ``max_speed`` sets the
        avoidance speed limit."""
        s = self
        if agents is not None:
            s = s.replace(agents=agents)
        if seed is not None:
            s = s.replace(seed=seed)
        if policy is not None:
            s = s.replace(policy=policy)
        if c_rep is not None:
            s = s.replace(avoidance_enabled=True, avoidance=dataclasses.replace(s.avoidance, c_rep=c_rep))
        if max_speed is not None:
            s = s.replace(avoidance=dataclasses.replace(s.avoidance, max_speed=max_speed))
        if avoidance is not None:
            s = s.replace(avoidance_enabled=bool(avoidance))
        if open_loop is not None:
            s = s.replace(control="open_loop" if open_loop else "closed_loop")
        if prior_agents is not None:
            s = s.replace(prior_agents=prior_agents)
        return s

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario as plain data (what ``from_dict`` reads back)."""
        av = dataclasses.asdict(self.avoidance)
        return {
            "name": self.name, "task": self.task, "agents": self.agents, "steps": self.horizon,
            "seed": self.seed, "policy": self.policy, "control": self.control,
            "open_loop_agents": self.open_loop_agents,
            **({} if self.prior_agents is None else {"prior_agents": self.prior_agents}),
            "avoidance": {"enabled": self.avoidance_enabled, **av},
            "noise": {"std": list(self.noise.std)},
            "space": {"low": list(self.space.low), "high": list(self.space.high),
                      "u_max": self.space.u_max, "bins": self.space.bins},
            "task_params": _plain(dataclasses.asdict(self._task)),
        }

    @classmethod
    def from_dict(cls, data: Any, name: str = "") -> "Scenario":
        if not isinstance(data, dict):
            raise ConfigError("scenario", type(data).__name__, "a mapping of keys to values")
        data = dict(data)
        allowed = {"name", "task", "agents", "steps", "seed", "policy", "control", "open_loop_agents",
                   "prior_agents", "avoidance", "noise", "space", "task_params"}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ConfigError(unknown[0], data[unknown[0]], "one of the keys " + ", ".join(sorted(allowed)))
        if "task" not in data:
            raise ConfigError("task", None, ", ".join(task_names()))
        kw: dict[str, Any] = {k: data[k] for k in ("task", "agents", "steps", "seed", "policy", "control",
                                                   "open_loop_agents", "prior_agents") if k in data}
        kw["name"] = str(data.get("name") or name)
        av = _section(data, "avoidance", Avoidance, extra=("enabled",))
        kw["avoidance_enabled"] = av.pop("enabled", False)
        kw["avoidance"] = _build("avoidance", Avoidance, av)
        kw["noise"] = _build("noise", Noise, _section(data, "noise", Noise))
        kw["space"] = _build("space", Space, _section(data, "space", Space))
        tp = data.get("task_params") or {}
        if not isinstance(tp, dict):
            raise ConfigError("task_params", tp, "a mapping of the task's parameters")
        kw["task_params"] = tp
        out = cls(**kw)
        object.__setattr__(out, "policy_defaulted", "policy" not in data)
        return out

    @classmethod
    def load(cls, path: str | Path) -> "Scenario":
        """Read and validate a scenario YAML file."""
        from .core.errors import naming_file
        from .common.io import load_yaml

        with naming_file(path):
            return cls.from_dict(load_yaml(path, "scenario"), name=Path(path).stem)


def _int(name: str, v, low: int):
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ConfigError(name, v, f"an integer >= {low}")


def _section(data: dict, key: str, cls, extra=()) -> dict:
    sec = data.get(key) or {}
    if not isinstance(sec, dict):
        raise ConfigError(key, sec, "a mapping")
    allowed = {f.name for f in dataclasses.fields(cls)} | set(extra)
    unknown = sorted(set(sec) - allowed)
    if unknown:
        raise ConfigError(f"{key}.{unknown[0]}", sec[unknown[0]], "one of the keys " + ", ".join(sorted(allowed)))
    return dict(sec)


def _build(key: str, cls, kw: dict):
    for name in ("low", "high", "std"):
        if name in kw and isinstance(kw[name], list):
            kw[name] = tuple(kw[name])
    try:
        return cls(**kw)
    except TypeError as e:  # e.g. a list where a number belongs
        raise ConfigError(key, kw, str(e)) from None


def _plain(v):
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v
