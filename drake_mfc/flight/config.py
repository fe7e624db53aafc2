"""Fleet and arena files (``flight/``), validated like scenario files.

The fleet file is Crazyswarm2's ``crazyflies.yaml`` as labs keep it::

    robots:
      cf01:
        enabled: true
        uri: radio://0/80/2M/E7E7E7E701      # or udp://127.0.0.1:19850 (emulator / SITL)
        initial_position: [0.0, 0.0, 0.0]   # metres, where the drone stands
        type: cf21
    robot_types: {...}                      # accepted and ignored
    all: {...}                              # accepted and ignored

Disabled robots are skipped. The arena file maps the swarm's box and clock to
metres and seconds and holds the flight limits (see ``flight/arena.yaml``).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..io import load_yaml

#: Crazyflie trajectory memory (bytes) and the size of one Poly4D piece
TRAJECTORY_MEMORY = 4096
PIECE_BYTES = 132


def _number(name: str, v, ok=lambda v: True, allowed="a finite number"):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not ok(v):
        raise ConfigError(name, v, allowed)
    return float(v)


def _vector(name: str, v, n: int):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ConfigError(name, v, f"a list of {n} numbers")
    return tuple(_number(f"{name}[{i}]", x) for i, x in enumerate(v))


# -- fleet -------------------------------------------------------------------
@dataclass(frozen=True)
class Robot:
    name: str
    uri: str
    initial_position: tuple[float, float, float]
    type: str = ""


@dataclass(frozen=True)
class Fleet:
    """The enabled robots of a ``crazyflies.yaml``, in file order."""

    robots: tuple[Robot, ...]
    source: str = ""

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.robots]

    def __len__(self) -> int:
        return len(self.robots)

    def robot(self, name: str) -> Robot:
        for r in self.robots:
            if r.name == name:
                return r
        raise ConfigError("robot", name, "an enabled robot of the fleet file: " + ", ".join(self.names))

    @property
    def initial_positions(self) -> np.ndarray:
        return np.array([r.initial_position for r in self.robots], dtype=np.float64)

    def to_dict(self) -> dict:
        return {"robots": {r.name: {"enabled": True, "uri": r.uri, "initial_position": list(r.initial_position),
                                    "type": r.type} for r in self.robots}}

    @classmethod
    def from_dict(cls, data: Any, source: str = "") -> "Fleet":
        if not isinstance(data, dict) or "robots" not in data:
            raise ConfigError("fleet", type(data).__name__ if not isinstance(data, dict) else sorted(data),
                              "a Crazyswarm2 crazyflies.yaml mapping with a 'robots' section")
        robots_d = data["robots"]
        if not isinstance(robots_d, dict) or not robots_d:
            raise ConfigError("robots", robots_d, "a mapping of robot names to {enabled, uri, initial_position, type}")
        robots, uris = [], {}
        for name, r in robots_d.items():
            key = f"robots.{name}"
            if not isinstance(r, dict):
                raise ConfigError(key, r, "a mapping with enabled, uri, initial_position, type")
            enabled = r.get("enabled", True)
            if not isinstance(enabled, bool):
                raise ConfigError(f"{key}.enabled", enabled, "true or false")
            if not enabled:
                continue
            uri = r.get("uri")
            if not isinstance(uri, str) or "://" not in uri:
                raise ConfigError(f"{key}.uri", uri, "a cflib URI, e.g. radio://0/80/2M/E7E7E7E701 or "
                                                     "udp://127.0.0.1:19850")
            if uri in uris:
                raise ConfigError(f"{key}.uri", uri, f"a URI no other robot uses ({uris[uri]} has it)")
            uris[uri] = name
            pos = _vector(f"{key}.initial_position", r.get("initial_position"), 3)
            typ = r.get("type", "")
            robots.append(Robot(str(name), uri, pos, str(typ) if typ is not None else ""))
        if not robots:
            raise ConfigError("robots", sorted(robots_d), "at least one robot with enabled: true")
        return cls(tuple(robots), source)

    @classmethod
    def load(cls, path: str | Path) -> "Fleet":
        return cls.from_dict(load_yaml(path, "fleet"), str(path))


# -- arena -------------------------------------------------------------------
@dataclass(frozen=True)
class Arena:
    """How the swarm's box and clock map to the flight arena, and the flight limits.

    A swarm position ``p`` flies at ``origin + metres_per_unit * p`` (x, y) and
    ``altitude`` (z); swarm time ``t`` is ``seconds_per_unit * t`` seconds.
    """

    metres_per_unit: float = 1.0
    origin: tuple[float, float] = (0.0, 0.0)
    altitude: float = 1.0
    seconds_per_unit: float = 0.5
    bounds_low: tuple[float, float, float] = (-2.3, -2.3, 0.0)
    bounds_high: tuple[float, float, float] = (2.3, 2.3, 2.0)
    v_max: float = 1.0
    a_max: float = 2.0
    min_separation: float = 0.25
    takeoff_height: float = 1.0
    takeoff_duration: float = 3.0
    landing_height: float = 0.0
    landing_duration: float = 3.0
    epochs_per_piece: int = 2
    fit_tolerance: float = 0.08
    fit_smoothing: float = 1e-3
    speed_margin: float = 0.3
    check_rate: float = 100.0
    source: str = field(default="", compare=False)

    def __post_init__(self):
        pos = lambda v: v > 0
        _number("metres_per_unit", self.metres_per_unit, pos, "a number > 0 (metres per swarm unit)")
        _number("seconds_per_unit", self.seconds_per_unit, pos, "a number > 0 (seconds per unit of swarm time)")
        _number("altitude", self.altitude, pos, "a number > 0 (flight height, m)")
        for k in ("v_max", "a_max", "takeoff_duration", "landing_duration"):
            _number(k.replace("_", ".", 1) if k.startswith(("takeoff", "landing")) else k,
                    getattr(self, k), pos, "a number > 0")
        _number("min_separation", self.min_separation, lambda v: v >= 0.25,
                "a number >= 0.25 (m; Crazyflies disturb each other closer than that)")
        _number("takeoff.height", self.takeoff_height, lambda v: v == self.altitude,
                f"the flight altitude {self.altitude:g} (the trajectory starts there)")
        _number("landing.height", self.landing_height, lambda v: 0 <= v < self.altitude,
                f"a number in [0, altitude = {self.altitude:g})")
        if isinstance(self.epochs_per_piece, bool) or not isinstance(self.epochs_per_piece, int) \
                or self.epochs_per_piece < 1:
            raise ConfigError("epochs_per_piece", self.epochs_per_piece, "an integer >= 1")
        _number("fit_tolerance", self.fit_tolerance, pos, "a number > 0 (m)")
        _number("fit_smoothing", self.fit_smoothing, lambda v: v >= 0,
                "a number >= 0 (weight of the integrated squared acceleration in the fit)")
        _number("speed_margin", self.speed_margin, lambda v: 0 < v <= 1,
                "a number in (0, 1] (the avoidance speed limit as a fraction of v_max)")
        _number("check_rate", self.check_rate, lambda v: v >= 100, "a number >= 100 (Hz)")
        for i, (lo, hi) in enumerate(zip(self.bounds_low, self.bounds_high)):
            if not lo < hi:
                raise ConfigError(f"bounds.high[{i}]", hi, f"a number > bounds.low[{i}] = {lo}")
        if not self.bounds_low[2] <= self.altitude <= self.bounds_high[2]:
            raise ConfigError("altitude", self.altitude,
                              f"a height inside bounds z = [{self.bounds_low[2]}, {self.bounds_high[2]}]")

    # -- mapping ------------------------------------------------------------
    def to_arena(self, swarm_xy: np.ndarray) -> np.ndarray:
        """Swarm positions ``[..., 2]`` -> arena metres ``[..., 3]`` at the flight altitude."""
        xy = np.asarray(self.origin) + self.metres_per_unit * np.asarray(swarm_xy, dtype=np.float64)
        return np.concatenate([xy, np.full(xy.shape[:-1] + (1,), self.altitude)], axis=-1)

    def to_swarm(self, arena_xyz: np.ndarray) -> np.ndarray:
        """Arena positions ``[..., 3]`` (z ignored) -> swarm coordinates ``[..., 2]``."""
        a = np.asarray(arena_xyz, dtype=np.float64)
        return (a[..., :2] - np.asarray(self.origin)) / self.metres_per_unit

    def swarm_speed(self, metres_per_s: float) -> float:
        """A speed in m/s as swarm units per unit of swarm time."""
        return metres_per_s * self.seconds_per_unit / self.metres_per_unit

    @property
    def swarm_speed_limit(self) -> float:
        """The potential field's speed limit: ``speed_margin * v_max`` in swarm units."""
        return self.swarm_speed(self.speed_margin * self.v_max)

    @property
    def max_pieces(self) -> int:
        return TRAJECTORY_MEMORY // PIECE_BYTES

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("source")
        return {"metres_per_unit": d["metres_per_unit"], "origin": list(d["origin"]), "altitude": d["altitude"],
                "seconds_per_unit": d["seconds_per_unit"],
                "bounds": {"low": list(d["bounds_low"]), "high": list(d["bounds_high"])},
                "v_max": d["v_max"], "a_max": d["a_max"], "min_separation": d["min_separation"],
                "takeoff": {"height": d["takeoff_height"], "duration": d["takeoff_duration"]},
                "landing": {"height": d["landing_height"], "duration": d["landing_duration"]},
                "epochs_per_piece": d["epochs_per_piece"], "fit_tolerance": d["fit_tolerance"],
                "fit_smoothing": d["fit_smoothing"],
                "speed_margin": d["speed_margin"], "check_rate": d["check_rate"]}

    @classmethod
    def from_dict(cls, data: Any, source: str = "") -> "Arena":
        if not isinstance(data, dict):
            raise ConfigError("arena", type(data).__name__, "a mapping of keys to values")
        flat = {"metres_per_unit", "origin", "altitude", "seconds_per_unit", "v_max", "a_max", "min_separation",
                "epochs_per_piece", "fit_tolerance", "fit_smoothing", "speed_margin", "check_rate"}
        nested = {"bounds": ("low", "high"), "takeoff": ("height", "duration"), "landing": ("height", "duration")}
        unknown = sorted(set(data) - flat - set(nested))
        if unknown:
            raise ConfigError(unknown[0], data[unknown[0]], "one of the keys " + ", ".join(sorted(flat | set(nested))))
        kw: dict[str, Any] = {k: data[k] for k in flat if k in data}
        if "origin" in kw:
            kw["origin"] = _vector("origin", kw["origin"], 2)
        for sec, keys in nested.items():
            v = data.get(sec)
            if v is None:
                continue
            if not isinstance(v, dict) or set(v) - set(keys):
                raise ConfigError(sec, v, "a mapping with the keys " + ", ".join(keys))
            for k in keys:
                if k in v:
                    kw[f"{sec}_{k}" if sec != "bounds" else f"bounds_{k}"] = (
                        _vector(f"bounds.{k}", v[k], 3) if sec == "bounds" else v[k])
        if "takeoff_height" not in kw and "altitude" in kw:
            kw["takeoff_height"] = kw["altitude"]
        try:
            return cls(**kw, source=source)
        except TypeError as e:
            raise ConfigError("arena", data, str(e)) from None

    @classmethod
    def load(cls, path: str | Path) -> "Arena":
        return cls.from_dict(load_yaml(path, "arena"), str(path))
