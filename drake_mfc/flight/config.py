"""Fleet and arena files (``flight/``), validated like scenario files.

The fleet file is Crazyswarm2's ``crazyflies.yaml`` as labs keep it::

    robots:
      cf01:
        enabled: true
        uri: radio://0/80/2M/E7E7E7E701      # or udp://127.0.0.1:19850 (emulator / SITL)
        initial_position: [0.0, 0.0, 0.0]   # metres, where the drone stands
        type: cf21
    robot_types: {cf21: {motion_capture: {enabled, marker, dynamics}, big_quad, battery: {...}}}
    all: {firmware_params: {...}, firmware_logging: {...}, broadcasts: {...}}

Disabled robots are skipped. What the flight reads of ``robot_types`` and
``all`` (and what it ignores) is in docs/flight.md. The arena file maps the swarm's box and clock to
metres and seconds and holds the flight limits (see ``flight/arena.yaml``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..common import settings
from ..core.errors import ConfigError, naming_file
from ..common.io import load_yaml
from ..common.settings import BOOL, choice, integer, number, section, setting, validate, vector

#: Crazyflie trajectory memory (bytes) and the size of one Poly4D piece
TRAJECTORY_MEMORY = 4096
PIECE_BYTES = 132
#: the trajectory formats a plan may use (auto: Poly4D when it fits, else compressed)
TRAJECTORY_FORMATS = ("auto", "poly4d", "compressed")
#: the highest derivative continuous at the pieces' joints (and zero at the start and end), by name
FIT_CONTINUITY = {"acceleration": 2, "jerk": 3, "snap": 4}


def _number(name: str, v, ok=lambda v: True, allowed="a finite number"):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not ok(v):
        raise ConfigError(name, v, allowed)
    return float(v)


def _vector(name: str, v, n: int):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ConfigError(name, v, f"a list of {n} numbers")
    return tuple(_number(f"{name}[{i}]", x) for i, x in enumerate(v))


# -- fleet -------------------------------------------------------------------
#: motion-capture systems the ``motioncapture`` package (libmotioncapture) connects to
MOCAP_TYPES = ("vicon", "optitrack", "optitrack_closed_source", "qualisys", "vrpn", "nokov", "motionanalysis",
               "fzmotion", "mock")


def _params_section(key: str, v) -> dict[str, float]:
    """A Crazyswarm2 ``firmware_params`` mapping ``{group: {name: value}}`` ->
    ``{"group.name": number}`` in file order. Numbers written as YAML strings
    (PyYAML reads ``1e-3`` as one) are accepted, as Crazyswarm2 accepts them."""
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise ConfigError(key, v, "a mapping {group: {name: value}} of firmware parameters")
    out: dict[str, float] = {}
    for g, names in v.items():
        if not isinstance(names, dict) or not names:
            raise ConfigError(f"{key}.{g}", names, "a mapping {name: value} of the group's parameters")
        for n, val in names.items():
            k = f"{key}.{g}.{n}"
            if isinstance(val, str):
                try:
                    val = float(val)
                except ValueError:
                    raise ConfigError(k, val, "a number") from None
            out[f"{g}.{n}"] = _number(k, val)
    return out


@dataclass(frozen=True)
class RobotType:
    """A Crazyswarm2 ``robot_types`` entry: what this tool reads of it."""

    name: str
    motion_capture: bool = False
    marker: str = ""
    big_quad: bool = False
    voltage_warning: float | None = None
    voltage_critical: float | None = None
    firmware_params: tuple[tuple[str, float], ...] = ()
    #: ``battery.monitored``: false for a robot without power management to watch (the firmware's
    #: software in the loop has no ``pm`` log group); then its battery is neither checked nor watched
    battery_monitored: bool = True

    @classmethod
    def from_dict(cls, name: str, d: Any) -> "RobotType":
        key = f"robot_types.{name}"
        if not isinstance(d, dict):
            raise ConfigError(key, d, "a mapping with motion_capture, big_quad, battery, firmware_params")
        mc = d.get("motion_capture") or {}
        if not isinstance(mc, dict):
            raise ConfigError(f"{key}.motion_capture", mc, "a mapping {enabled, marker, dynamics}")
        enabled = mc.get("enabled", bool(mc))
        if not isinstance(enabled, bool):
            raise ConfigError(f"{key}.motion_capture.enabled", enabled, "true or false")
        big = d.get("big_quad", False)
        if not isinstance(big, bool):
            raise ConfigError(f"{key}.big_quad", big, "true or false")
        bat = d.get("battery") or {}
        if not isinstance(bat, dict) or set(bat) - {"voltage_warning", "voltage_critical", "monitored"}:
            raise ConfigError(f"{key}.battery", bat, "a mapping with voltage_warning and voltage_critical (V), and "
                                                     "monitored: false for a robot without power management")
        monitored = bat.get("monitored", True)
        if not isinstance(monitored, bool):
            raise ConfigError(f"{key}.battery.monitored", monitored, "true or false")
        volts = lambda v: 2.5 <= v <= 4.4
        warn = bat.get("voltage_warning")
        crit = bat.get("voltage_critical")
        if warn is not None:
            warn = _number(f"{key}.battery.voltage_warning", warn, volts, "volts in [2.5, 4.4] (one LiPo cell)")
        if crit is not None:
            crit = _number(f"{key}.battery.voltage_critical", crit, volts, "volts in [2.5, 4.4] (one LiPo cell)")
        if warn is not None and crit is not None and not crit < warn:
            raise ConfigError(f"{key}.battery.voltage_critical", crit,
                              f"a voltage below voltage_warning = {warn:g} V")
        fp = _params_section(f"{key}.firmware_params", d.get("firmware_params"))
        return cls(str(name), bool(enabled), str(mc.get("marker", "") or ""), big, warn, crit, tuple(fp.items()),
                   monitored)


@dataclass(frozen=True)
class Robot:
    name: str
    uri: str
    initial_position: tuple[float, float, float]
    type: str = ""
    firmware_params: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class MocapSystem:
    """The lab's motion-capture system: a ``motioncapture`` type and its
    connection settings (``hostname`` and whatever else the backend reads)."""

    type: str
    settings: tuple[tuple[str, str], ...] = ()

    @property
    def hostname(self) -> str:
        return dict(self.settings).get("hostname", "")

    def describe(self) -> str:
        return f"{self.type}" + (f" at {self.hostname}" if self.hostname else "")

    @classmethod
    def from_dict(cls, d: Any, key: str = "motion_capture") -> "MocapSystem":
        if not isinstance(d, dict) or "type" not in d:
            raise ConfigError(key, d, "a mapping {type: one of " + ", ".join(MOCAP_TYPES) + ", hostname: ...}")
        t = d["type"]
        if t not in MOCAP_TYPES:
            raise ConfigError(f"{key}.type", t, "one of " + ", ".join(MOCAP_TYPES))
        settings = []
        for k, v in d.items():
            if k == "type":
                continue
            if isinstance(v, (dict, list)) or v is None:
                raise ConfigError(f"{key}.{k}", v, "a string or number (passed to the motioncapture backend)")
            settings.append((str(k), str(v).lower() if isinstance(v, bool) else str(v)))
        return cls(str(t), tuple(settings))

    @classmethod
    def parse(cls, text: str) -> "MocapSystem":
        """``TYPE`` or ``TYPE@HOSTNAME`` (the ``--mocap`` option)."""
        t, _, host = text.partition("@")
        return cls.from_dict({"type": t, **({"hostname": host} if host else {})}, "--mocap")


@dataclass(frozen=True)
class Broadcasts:
    num_repeats: int = 15
    delay_between_repeats_ms: float = 1.0


@dataclass(frozen=True)
class Fleet:
    """The enabled robots of a ``crazyflies.yaml``, in file order, with what this
    tool reads of ``robot_types`` and ``all`` (see docs/flight.md)."""

    robots: tuple[Robot, ...]
    source: str = ""
    robot_types: tuple[RobotType, ...] = ()
    firmware_params: tuple[tuple[str, float], ...] = ()
    broadcasts: Broadcasts = Broadcasts()
    motion_capture: MocapSystem | None = None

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

    def robot_type(self, name: str) -> RobotType:
        """The robot's ``robot_types`` entry (an empty one if the file has none for it)."""
        t = self.robot(name).type
        for rt in self.robot_types:
            if rt.name == t:
                return rt
        return RobotType(t)

    def uses_mocap(self, name: str) -> bool:
        return self.robot_type(name).motion_capture

    def params_for(self, name: str) -> list[tuple[str, float, str]]:
        """``(parameter, value, where)`` in Crazyswarm2's order: ``all``, then the
        robot's type, then the robot; a later entry for the same parameter wins
        but every one is applied in turn, as Crazyswarm2 does."""
        r = self.robot(name)
        return ([(k, v, "all") for k, v in self.firmware_params]
                + [(k, v, f"robot_types.{r.type}") for k, v in self.robot_type(name).firmware_params]
                + [(k, v, f"robots.{name}") for k, v in r.firmware_params])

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
        types_d = data.get("robot_types") or {}
        if not isinstance(types_d, dict):
            raise ConfigError("robot_types", types_d, "a mapping of type names to {motion_capture, battery, ...}")
        types = tuple(RobotType.from_dict(str(k), v) for k, v in types_d.items())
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
            typ = str(typ) if typ is not None else ""
            if types and typ and typ not in {t.name for t in types}:
                raise ConfigError(f"{key}.type", typ, "a type of robot_types: " + ", ".join(t.name for t in types))
            fp = _params_section(f"{key}.firmware_params", r.get("firmware_params"))
            robots.append(Robot(str(name), uri, pos, typ, tuple(fp.items())))
        if not robots:
            raise ConfigError("robots", sorted(robots_d), "at least one robot with enabled: true")
        all_d = data.get("all") or {}
        if not isinstance(all_d, dict):
            raise ConfigError("all", all_d, "a mapping with firmware_params, firmware_logging, broadcasts")
        fp = _params_section("all.firmware_params", all_d.get("firmware_params"))
        b = all_d.get("broadcasts") or {}
        if not isinstance(b, dict) or set(b) - {"num_repeats", "delay_between_repeats_ms"}:
            raise ConfigError("all.broadcasts", b, "a mapping with num_repeats and delay_between_repeats_ms")
        nrep = b.get("num_repeats", 15)
        if isinstance(nrep, bool) or not isinstance(nrep, int) or not 1 <= nrep <= 100:
            raise ConfigError("all.broadcasts.num_repeats", nrep, "an integer in [1, 100]")
        delay = _number("all.broadcasts.delay_between_repeats_ms", b.get("delay_between_repeats_ms", 1),
                        lambda v: 0 <= v <= 100, "milliseconds in [0, 100]")
        mocap = data.get("motion_capture")
        mocap = MocapSystem.from_dict(mocap) if mocap is not None else None
        return cls(tuple(robots), source, types, tuple(fp.items()), Broadcasts(nrep, delay), mocap)

    @classmethod
    def load(cls, path: str | Path) -> "Fleet":
        with naming_file(path):
            return cls.from_dict(load_yaml(path, "fleet"), str(path))


# -- arena -------------------------------------------------------------------
pos = number(lambda v: v > 0, "a number > 0")


@dataclass(frozen=True)
class Bounds:
    """The box every plan stays inside (m)."""

    low: tuple[float, float, float] = setting((-2.3, -2.3, 0.0), vector(3))
    high: tuple[float, float, float] = setting((2.3, 2.3, 2.0), vector(3))


@dataclass(frozen=True)
class Separation:
    """The ellipsoid every pair stays outside of, planned and flown (m)."""

    horizontal: float = setting(0.3, number(lambda v: 0.1 <= v <= 5, "metres in [0.1, 5]: the ellipsoid's horizontal "
                                            "radius (Crazyswarm2 and the firmware use 0.3)"))
    vertical: float = setting(0.9, number(lambda v: 0.1 <= v <= 5, "metres in [0.1, 5]: the ellipsoid's vertical "
                                          "radius, >= the horizontal for downwash (Crazyswarm2 and the firmware use 0.9)"))


@dataclass(frozen=True)
class Takeoff:
    height: float = setting(1.0, number())          # = the altitude (checked by the arena)
    duration: float = setting(3.0, number(lambda v: v > 0, "a number > 0"))


@dataclass(frozen=True)
class Landing:
    height: float = setting(0.0, number())          # in [0, altitude) (checked by the arena)
    duration: float = setting(3.0, number(lambda v: v > 0, "a number > 0"))


@dataclass(frozen=True)
class ClosedLoop:
    """The plan flown through the quadrotor model before any drone flies it."""

    enabled: bool = setting(True, BOOL)
    rate: float = setting(100.0, number(lambda v: 50 <= v <= 1000,
                                        "Hz in [50, 1000]: the controller and model step of the closed-loop check"))
    max_tracking_error: float = setting(0.05, number(lambda v: 0 < v <= 1, "metres in (0, 1]: the largest tracking "
                                                                            "error the model may show"))
    max_motor: float = setting(0.9, number(lambda v: 0 < v <= 1, "a fraction in (0, 1] of the motors' top speed that "
                                                                  "the commanded speeds may reach"))
    max_tilt: float = setting(35.0, number(lambda v: 0 < v < 90, "degrees in (0, 90) from upright"))
    max_motor_command: float = setting(1.0, number(lambda v: 0 < v <= 1, "a fraction in (0, 1] of the firmware's "
                                                                          "full-scale motor command (65535) that its "
                                                                          "Mellinger controller may ask for"))


@dataclass(frozen=True)
class Preflight:
    """Checked on board before any motor turns."""

    position_tolerance: float = setting(0.05, number(lambda v: 0 < v <= 0.5, "metres in (0, 0.5]: how far a drone's "
                                                                              "estimate may stand from its initial_position"))
    settle_timeout: float = setting(10.0, number(lambda v: 0 < v <= 120, "seconds in (0, 120] to wait for the "
                                                                          "estimator to settle after its reset"))
    settle_variance: float = setting(1e-3, number(lambda v: 0 < v <= 0.1, "m^2 in (0, 0.1]: the Kalman position "
                                                                           "variances must be below it and steady"))


@dataclass(frozen=True)
class FlightWatch:
    """Watched in flight."""

    tracking_tolerance: float = setting(0.3, number(lambda v: 0 < v <= 2, "metres in (0, 2]: a drone whose estimate "
                                                                           "leaves its plan by more lands everyone"))
    log_rate: float = setting(20.0, number(lambda v: 10 <= v <= 100, "Hz in [10, 100] at which every drone's pose and "
                                                                      "battery are logged in flight"))
    link_timeout: float = setting(1.0, number(lambda v: 0 < v <= 10, "seconds in (0, 10]: a drone whose log stream is "
                                                                      "older than this has lost its link"))
    max_start_spread: float = setting(0.1, number(lambda v: 0 <= v <= 1, "seconds in [0, 1]: the largest spread of the "
                                                                          "start packets the plan may meet"))
    #: closed loop: a drone that must leave (its battery below voltage_critical) lands alone while at
    #: least this fraction of the fleet (rounded up) still flies after it; below, everyone lands
    fleet_minimum: float = setting(0.5, number(lambda v: 0 < v <= 1, "a fraction in (0, 1]: the closed loop flies on "
                                                                      "without a drone that must leave while at least "
                                                                      "this fraction of the fleet still flies (1: any "
                                                                      "drone that leaves lands everyone)"))


@dataclass(frozen=True)
class Arena:
    """How the swarm's box and clock map to the flight arena, and the flight limits.

    A swarm position ``p`` flies at ``origin + metres_per_unit * p`` (x, y) and
    ``altitude`` (z); swarm time ``t`` is ``seconds_per_unit * t`` seconds. The
    fields and sections are the file's keys (``flight/arena.yaml``), in the order
    ``to_dict`` writes them into a plan; each carries its check, so a new setting
    is one field.
    """

    metres_per_unit: float = setting(1.0, number(lambda v: v > 0, "a number > 0 (metres per swarm unit)"))
    origin: tuple[float, float] = setting((0.0, 0.0), vector(2))
    altitude: float = setting(1.0, number(lambda v: v > 0, "a number > 0 (flight height, m)"))
    seconds_per_unit: float = setting(0.5, number(lambda v: v > 0, "a number > 0 (seconds per unit of swarm time)"))
    bounds: Bounds = section(Bounds)
    v_max: float = setting(1.0, pos)
    a_max: float = setting(2.0, pos)
    j_max: float = setting(5.0, number(lambda v: v > 0, "a number > 0 (m/s^3, largest jerk of the pieces)"))
    separation: Separation = section(Separation)
    takeoff: Takeoff = section(Takeoff)
    landing: Landing = section(Landing)
    epochs_per_piece: int = setting(2, integer(1))
    fit_tolerance: float = setting(0.08, number(lambda v: v > 0, "a number > 0 (m)"))
    fit_smoothing: float = setting(1e-3, number(lambda v: v >= 0, "a number >= 0 (weight of the integrated squared "
                                                                   "acceleration in the fit)"))
    fit_continuity: str = setting("auto", choice(("auto",) + tuple(FIT_CONTINUITY), "auto or one of "
                                                 + ", ".join(FIT_CONTINUITY) + " (the highest derivative continuous "
                                                 "at every joint; auto: jerk, else acceleration where only that "
                                                 "passes every check)"))
    speed_margin: float = setting(0.3, number(lambda v: 0 < v <= 1, "a number in (0, 1] (the avoidance speed limit as "
                                                                     "a fraction of v_max)"))
    check_rate: float = setting(100.0, number(lambda v: v >= 100, "a number >= 100 (Hz)"))
    ramp_duration: float = setting(2.0, number(lambda v: 0 <= v <= 30, "seconds in [0, 30]: the smooth departure from "
                                                                        "hover and arrival into it (0: none)"))
    c_rep_min: float = setting(0.03, number(lambda v: v >= 0, "a number >= 0 (the smallest potential-field repulsion "
                                                               "a plan simulates with)"))
    trajectory_format: str = setting("auto", choice(TRAJECTORY_FORMATS, "one of " + ", ".join(TRAJECTORY_FORMATS)))
    closed_loop: ClosedLoop = section(ClosedLoop)
    preflight: Preflight = section(Preflight)
    flight: FlightWatch = section(FlightWatch)
    source: str = field(default="", compare=False)

    def __post_init__(self):
        validate(self)
        # what one section's values mean for another's
        sep, fl = self.separation, self.flight
        if sep.vertical < sep.horizontal:
            raise ConfigError("separation.vertical", sep.vertical,
                              f"at least separation.horizontal = {sep.horizontal:g} m (a drone's "
                              "downwash reaches further below it than beside it)")
        if self.takeoff.height != self.altitude:
            raise ConfigError("takeoff.height", self.takeoff.height,
                              f"the flight altitude {self.altitude:g} (the trajectory starts there)")
        if not 0 <= self.landing.height < self.altitude:
            raise ConfigError("landing.height", self.landing.height, f"a number in [0, altitude = {self.altitude:g})")
        if fl.link_timeout < 2.0 / fl.log_rate:
            raise ConfigError("flight.link_timeout", fl.link_timeout,
                              f"at least two log periods (>= {2.0 / fl.log_rate:g} s at log_rate "
                              f"{fl.log_rate:g} Hz)")
        for i, (lo, hi) in enumerate(zip(self.bounds.low, self.bounds.high)):
            if not lo < hi:
                raise ConfigError(f"bounds.high[{i}]", hi, f"a number > bounds.low[{i}] = {lo}")
        if not self.bounds.low[2] <= self.altitude <= self.bounds.high[2]:
            raise ConfigError("altitude", self.altitude,
                              f"a height inside bounds z = [{self.bounds.low[2]}, {self.bounds.high[2]}]")
        if self.closed_loop.max_tracking_error >= fl.tracking_tolerance:
            raise ConfigError("closed_loop.max_tracking_error", self.closed_loop.max_tracking_error,
                              f"less than flight.tracking_tolerance = {fl.tracking_tolerance:g} m (a plan "
                              "the check passes would otherwise be landed in flight)")
        if self.preflight.position_tolerance >= sep.horizontal:
            raise ConfigError("preflight.position_tolerance", self.preflight.position_tolerance,
                              f"less than separation.horizontal = {sep.horizontal:g} m (a drone on "
                              "its neighbour's spot would pass)")

    def __getattr__(self, name: str):
        """The 0.1 flat names (``arena.closed_loop_max_motor``) read the nested
        setting (``arena.closed_loop.max_motor``), with a DeprecationWarning."""
        for f in dataclasses.fields(Arena):
            if "section" in f.metadata and name.startswith(f.name + "_"):
                leaf = name[len(f.name) + 1:]
                if leaf in {g.name for g in dataclasses.fields(f.metadata["section"])}:
                    import warnings

                    warnings.warn(f"Arena.{name} is now Arena.{f.name}.{leaf}", DeprecationWarning, stacklevel=2)
                    return getattr(object.__getattribute__(self, f.name), leaf)
        raise AttributeError(f"'Arena' object has no attribute {name!r}")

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
    def radii(self) -> np.ndarray:
        """The separation ellipsoid's radii (x, y, z) in metres."""
        return np.array([self.separation.horizontal, self.separation.horizontal, self.separation.vertical])

    def ellipsoid_distance(self, d: np.ndarray) -> np.ndarray:
        """Pair offsets ``d [..., 3]`` (m) as distances in horizontal metres on the
        separation ellipsoid: ``r_h * |d / radii|``; at least ``separation.horizontal``
        means apart."""
        return self.separation.horizontal * np.linalg.norm(np.asarray(d) / self.radii, axis=-1)

    @property
    def max_pieces(self) -> int:
        return TRAJECTORY_MEMORY // PIECE_BYTES

    def to_dict(self) -> dict:
        return settings.to_dict(self)

    def merged(self, changes: dict) -> "Arena":
        """A copy with ``changes`` applied, a nested mapping as in the file:
        ``arena.merged({"takeoff": {"duration": 1.0}})``."""
        return settings.merged(self, changes, source=self.source)

    @classmethod
    def from_dict(cls, data: Any, source: str = "") -> "Arena":
        if not isinstance(data, dict):
            raise ConfigError("arena", type(data).__name__, "a mapping of keys to values")
        if "min_separation" in data:
            raise ConfigError("min_separation", data["min_separation"],
                              "no longer a key: separation is an ellipsoid, separation: {horizontal: 0.3, "
                              "vertical: 0.9} (m)")
        take = data.get("takeoff")
        if "altitude" in data and (take is None or isinstance(take, dict) and "height" not in take):
            data = {**data, "takeoff": {**(take or {}), "height": data["altitude"]}}   # take-off to the altitude
        return settings.from_dict(cls, data, source=source)

    @classmethod
    def load(cls, path: str | Path) -> "Arena":
        with naming_file(path):
            return cls.from_dict(load_yaml(path, "arena"), str(path))
