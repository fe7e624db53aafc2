"""The flight's phases, shared by both loops (arm, take off, watch, land, abort, finish;
:class:`Flight`, :class:`FlightLog`, :func:`fault_of`), and :func:`fly_plan`, the open loop:
fly an uploaded plan: arm, take off together, start every trajectory at once,
watch every drone, land everyone on any fault, and keep the flown log.

- Arming: the supervisor's arming request to every drone; each must answer
  success and report can-fly (firmware that requires arming refuses every
  high-level command with EBUSY until then). Arming happens last, since the
  firmware disarms 30 s after arming without a take-off.
- Take-off and start: where every link is a Crazyradio's, one broadcast
  (group mask) a radio, every radio's copies sent together and repeated as the
  fleet's ``broadcasts`` say (the backend's :class:`radio.Broadcast`,
  Crazyswarm2's way; :func:`.radio.broadcast_together`); otherwise one packet
  per link back to back, whose spread is measured and held to the arena's
  ``flight.max_start_spread`` (the take-off, sent the same way, is measured
  first, so a fleet that cannot start together lands before its trajectories
  start).
- Watch, at the log rate: a lost link (cflib's event or a log stream older
  than ``flight.link_timeout``), a drone whose estimate leaves its plan by more
  than ``flight.tracking_tolerance``, a supervisor fault (tumbled, crashed,
  locked, no longer able to fly), an error reply of the high-level commander,
  a battery below its robot type's ``battery.voltage_critical`` in flight for
  :data:`BATTERY_CRITICAL_S` (the open loop: its plans were checked against
  each other, so a drone that leaves its plan lands everyone; the closed loop
  lands that drone alone, :mod:`.closedloop`), or Ctrl-C: then every drone is
  told to land, then stop, and the report says which drone and why.
- Rehearsal (``rehearse``): the same sequence with the motors held off by the
  firmware's own override, set before arming and undone after the disarm, also
  on a fault or Ctrl-C: ``motorPowerSet.m1``..``m4`` = 0, then
  ``motorPowerSet.enable`` = 1 (motors.c: ``motorsSetRatio`` then hands those
  outputs to the motors in place of the controller's). The supervisor sees no
  motor above idle thrust, so it never counts the drone as flying and keeps it
  armed only for ``supervisor.prefltTimeout`` (ms, a uint16: at most 65.5 s)
  before it disarms it and blocks the high-level commander; the rehearsal sets
  that timeout to cover the sequence and, where the sequence is longer, lands
  early enough to finish inside it (:func:`rehearsal_window`). The drones stay
  on the floor, so the tracking and altitude checks are skipped; every other
  check holds as in flight.
"""
from __future__ import annotations

import math

from dataclasses import dataclass, field

import numpy as np

from ...core.errors import UploadError
from ..config import Arena, Fleet
from ..formats.planfile import PlanFile
from ..timeline import LANDING_SETTLE, flight_timeline
from .link import CflibBackend
from .radio import (Backend, DroneLink, broadcast_groups, broadcast_radio, broadcast_together,  # noqa: F401
                    broadcast_uri, close_links, common_protocol, hl_start_trajectory, hl_takeoff, radio_of,
                    CLOCK_RATE_NOTE)
from .setup import FLIGHT_GROUP, SV_CAN_FLY, SV_CRASHED, SV_IS_FLYING, SV_LOCKED, SV_TUMBLED

TRAJECTORY_ID = 1
#: seconds each drone has to answer the arming request, and then to report can-fly
ARM_REPLY_S, CAN_FLY_S = 2.0, 3.0
#: the firmware's motor override (motors.c) and the supervisor's preflight timeout (supervisor.c, uint16 ms)
MOTOR_OUTPUTS = ("motorPowerSet.m1", "motorPowerSet.m2", "motorPowerSet.m3", "motorPowerSet.m4")
MOTOR_OVERRIDE, PREFLIGHT_TIMEOUT = "motorPowerSet.enable", "supervisor.prefltTimeout"
PREFLIGHT_TIMEOUT_MAX_S = 65.535
#: seconds the rehearsal's timeout keeps beyond its sequence (arming and the disarm's round trips)
REHEARSAL_MARGIN_S = 2.0
#: seconds each override write has to be confirmed
OVERRIDE_WRITE_S = 2.0
#: the parameters a rehearsal needs on board
REHEARSAL_PARAMS = MOTOR_OUTPUTS + (MOTOR_OVERRIDE, PREFLIGHT_TIMEOUT)


@dataclass
class FlightLog:
    """What was flown: per drone ``[K, 5]`` samples (t s from its own trajectory
    start, x, y, z, vbat; vbat NaN where the battery is not watched), the start spread and every fault."""

    samples: dict[str, np.ndarray] = field(default_factory=dict)
    takeoff_spread: float = 0.0
    start_spread: float = 0.0
    #: the largest spread of one start copy over the radios (first radio's send to the last's), s
    start_radio_spread: float = 0.0
    #: the last copy's spread over the radios (a drone acts on the last copy it hears: the drones' start), s
    start_last_radio_spread: float = 0.0
    start_method: str = ""
    #: the host's own stalls while it watched: ``{"t": s from the first start (or the arming), "s":
    #: seconds late, "phase": ...}``; no drone is judged on time the host did not listen
    host_stalls: list = field(default_factory=list)
    faults: dict[str, str] = field(default_factory=dict)
    #: every drone was told to land, then to stop (the procedure ran to its end, or the abort did)
    told_to_land: bool = False
    #: per drone, what was seen after the landing: True (on the ground by its estimate and its
    #: supervisor), False (seen, but not landed: why in ``landed_why``) or "unknown" (not heard)
    landed_state: dict[str, object] = field(default_factory=dict)
    landed_why: dict[str, str] = field(default_factory=dict)
    #: the last stage the flight reached (:data:`STAGES`) and how it ended: "done", "aborted", "interrupted"
    stage: str = "arming"
    outcome: str = ""
    #: per drone, s from its trajectory start when the flight was aborted (absent: it was not)
    aborted_at: dict[str, float] = field(default_factory=dict)
    #: a rehearsal's window (:func:`rehearsal_window`) and ``released`` / ``not_released``: the drones
    #: whose motor override was undone, and those where it could not be (None: a flight)
    rehearsal: dict | None = None
    #: per drone whose clock runs more than :data:`.radio.CLOCK_RATE_NOTE` off the host's: its
    #: fitted rate (drone seconds per host second), named once when found; its samples are timed
    #: by the fit, so no lost link or tracking fault comes of it
    clock_rates: dict[str, float] = field(default_factory=dict)
    #: the drones that left the flight and landed alone (closed loop): name -> why
    left: dict[str, str] = field(default_factory=dict)

    @property
    def landed(self) -> bool | str:
        """True only when every drone was seen on the ground; "unknown" where none was seen
        off it but some were not heard; else False."""
        states = list(self.landed_state.values())
        if states and all(v is True for v in states):
            return True
        if states and all(v is True or v == "unknown" for v in states):
            return "unknown"
        return False

    @property
    def ok(self) -> bool:
        return self.landed is True and not self.faults


class _Fault(Exception):
    def __init__(self, faults: dict[str, str]):
        self.faults = faults
        super().__init__("; ".join(f"{k}: {v}" for k, v in faults.items()))


@dataclass
class Flight:
    """What the phases share: the drones flying, their links, the plan and the
    limits, the backend's clock, and the log being written."""

    plan: PlanFile
    links: dict[str, DroneLink]
    fleet: Fleet
    arena: Arena
    backend: Backend
    log: object = print
    sleep: object = None
    rehearse: bool = False
    fl: FlightLog = field(default_factory=FlightLog)
    starts: dict[str, float] = field(default_factory=dict)
    #: when the host last came back from a stall (None: none yet), and where each drone's samples
    #: were last read up to for the status lines' worst tracking
    resumed: float | None = None
    status_from: dict[str, int] = field(default_factory=dict)
    #: what the drones fly while the host does not listen (the host-stall line says it)
    meanwhile: str = "they fly their uploaded plans meanwhile"
    #: the radios whose drones speak different protocols, named once (:func:`radio_protocol`)
    mixed_radios: set = field(default_factory=set)
    #: per drone, the host time its battery first read below voltage_critical in this stretch
    low_since: dict = field(default_factory=dict)

    def __post_init__(self):
        self.names = [n for n in self.plan.names if n in self.links]
        self.polys = {n: self.plan.polys[n] for n in self.names}
        self.duration = max(p.duration for p in self.polys.values())
        self.stand = {n: np.asarray(self.fleet.robot(n).initial_position, dtype=float) for n in self.names}
        self.end = {n: self.polys[n].evaluate(np.array([self.polys[n].duration]))[0, :3] for n in self.names}
        self.clock = self.backend.clock
        self.sleep = self.sleep or self.clock.sleep

    def tracking_fault(self, n: str, phase: str, off: float, est, want) -> str | None:
        """The tracking rule of :func:`fault_of`: off its plan by more than ``flight.tracking_tolerance``
        (the open loop's: the drones fly uploaded plans nothing re-aims)."""
        tol = self.arena.flight.tracking_tolerance
        if off > tol:
            return (f"left its plan by {off:.2f} m during the {phase} (tolerance {tol:g} m): estimate "
                    f"({est[0]:.2f}, {est[1]:.2f}, {est[2]:.2f}), plan ({want[0]:.2f}, {want[1]:.2f}, {want[2]:.2f})")
        return None

    def battery_fault(self, n: str, phase: str, why: str) -> str | None:
        """A battery that has read below its type's voltage_critical for :data:`BATTERY_CRITICAL_S`
        (``why``): the open loop lands everyone (another drone's plan may cross where this one
        would land). :class:`.closedloop.ClosedFlight` lands it alone instead."""
        return why

    def send_all(self, what: str, command, names: list[str] | None = None) -> dict[str, float]:
        """``command(link)`` to every drone (or those of ``names``) back to back; when each went out."""
        t = {}
        names = self.names if names is None else names
        for n in names:
            command(self.links[n])
            t[n] = self.clock.monotonic()
        self.log(f"{what}: {names_text(names)}")
        return t

    @property
    def left(self) -> dict[str, str]:
        """The drones that left the flight and landed alone (closed loop; the flight log's): the watch
        judges them no more, the landing observes them with the others."""
        return self.fl.left

    @property
    def airborne(self) -> list[str]:
        """The drones to land: all but those that left and landed alone (a land command to a drone
        stopped on the floor would lift it to the landing height)."""
        return [n for n in self.names if n not in self.left]

    def expected(self, n: str, phase: str, now: float):
        """(position the drone should be near, horizontal only?)"""
        if phase == "takeoff":
            return self.stand[n], True
        if phase == "trajectory":
            tt = min(max(now - self.starts[n], 0.0), self.polys[n].duration)
            return self.polys[n].at(tt)[:3], False
        return self.end[n], True

    def expected_many(self, n: str, phase: str, times: np.ndarray):
        """:meth:`expected` at many times at once: ``([K, 3] places, horizontal only?)``."""
        times = np.asarray(times, dtype=float)
        if phase == "trajectory":
            tt = np.clip(times - self.starts[n], 0.0, self.polys[n].duration)
            return self.polys[n].evaluate(tt)[:, :3], False
        want, horizontal = self.expected(n, phase, float(times[0]) if len(times) else 0.0)
        return np.broadcast_to(want, (len(times), 3)), horizontal


def names_text(names: list[str], most: int = 12) -> str:
    """The drones a log line is about: named up to ``most``, else counted."""
    return ", ".join(names) if len(names) <= most else f"all {len(names)} ({names[0]} .. {names[-1]})"


def fault_of(f: Flight, n: str, phase: str) -> str | None:
    """Why drone ``n`` must end the flight now, or None: a lost link or stale
    telemetry, a refused high-level command, the supervisor's tumbled / crashed /
    locked / cannot fly, or an estimate off its plan."""
    link, arena = f.links[n], f.arena
    if n in f.left:
        return None                                  # landed alone (closed loop): not judged any more
    tel = link.telemetry["pose"]
    lost = link_lost(f, n)
    if lost:
        return lost
    if link.hl_errors:
        return f"the high-level commander answered: {link.hl_errors[0]}"
    s = tel.get()
    bits = int(s["supervisor.info"])
    why = None
    for bit, what in ((SV_TUMBLED, "tumbled"), (SV_CRASHED, "crashed"), (SV_LOCKED, "locked")):
        if bits >> bit & 1:
            why = f"the supervisor reports it {what}"
    if why:
        return why
    if not bits >> SV_CAN_FLY & 1:
        return f"the supervisor no longer lets it fly (state bits 0x{bits:04x}: disarmed?)"
    low = battery_critical(f, n, phase, s)
    if low:
        why = f.battery_fault(n, phase, low)
        if why:
            return why
    if f.rehearse:
        return None                                  # on the floor: no tracking, no altitude
    off, est, want = offset_of(f, n, phase, s, tel.t_latest)
    return f.tracking_fault(n, phase, off, est, want)


def battery_critical(f: Flight, n: str, phase: str, s: dict) -> str | None:
    """Why drone ``n``'s battery says it must leave, or None: ``pm.vbat`` below its robot type's
    ``battery.voltage_critical`` in every sample for :data:`BATTERY_CRITICAL_S` (in the air: not
    during the landing, not in a rehearsal, where the motors draw nothing)."""
    vbat = s.get("pm.vbat")
    crit = f.fleet.robot_type(n).voltage_critical
    if vbat is None or crit is None or f.rehearse or phase == "landing" or not vbat < crit:
        f.low_since.pop(n, None)
        return None
    now = f.clock.monotonic()
    since = f.low_since.setdefault(n, now)
    if now - since < BATTERY_CRITICAL_S:
        return None
    return (f"battery {vbat:.2f} V below robot_types.{f.fleet.robot_type(n).name}.battery.voltage_critical "
            f"{crit:g} V for {now - since:.1f} s in flight")


def link_lost(f: Flight, n: str) -> str | None:
    """Why drone ``n``'s link counts as lost (cflib's event, or no telemetry for longer than
    ``flight.link_timeout``), or None."""
    link = f.links[n]
    if link.lost.is_set():
        return f"lost the link ({link.lost_why or 'link lost'})"
    age = heard_age(f, link.telemetry["pose"])
    if age > f.arena.flight.link_timeout:
        return f"lost the link (no telemetry for {age:.1f} s)"
    return None


def heard_age(f: Flight, tel) -> float:
    """How long a drone has been silent while the host was listening: since its latest
    sample was measured (on its own clock), or since the host came back from its last
    stall, whichever is later (a host that did not read is no drone that did not send)."""
    return min(tel.age(), f.clock.monotonic() - f.resumed) if f.resumed is not None else tel.age()


def _offsets(f: Flight, est: np.ndarray, want: np.ndarray, horizontal: bool) -> np.ndarray:
    """Distances ``[K]`` of estimates ``est [K, 3]`` from places ``want [K, 3]``: horizontal, and
    outside the take-off band, while hovering or climbing; else in 3-D (m)."""
    if not horizontal:
        return np.linalg.norm(est - want, axis=1)
    tol, h = f.arena.flight.tracking_tolerance, f.arena.takeoff.height
    off = np.hypot(est[:, 0] - want[:, 0], est[:, 1] - want[:, 1])
    return np.maximum(off, np.maximum(est[:, 2] - (h + tol), -tol - est[:, 2]))


def _estimates(samples) -> np.ndarray:
    return np.array([[s["stateEstimate.x"], s["stateEstimate.y"], s["stateEstimate.z"]] for s in samples],
                    dtype=float).reshape(-1, 3)


def offsets_of(f: Flight, n: str, phase: str, samples: list) -> np.ndarray:
    """:func:`offset_of` of many samples ``[(t, s), ...]`` of drone ``n`` at once (the status lines')."""
    if not samples:
        return np.zeros(0)
    want, horizontal = f.expected_many(n, phase, np.array([t for t, _ in samples]))
    return _offsets(f, _estimates([s for _, s in samples]), np.asarray(want), horizontal)


def offset_of(f: Flight, n: str, phase: str, s: dict, t: float) -> tuple[float, np.ndarray, np.ndarray]:
    """How far drone ``n``'s estimate (log sample ``s`` at ``t``) is from where it
    should be in ``phase`` (m; horizontal, and outside the take-off band, while
    hovering or climbing), with the estimate and that place."""
    est = _estimates([s])[0]
    want, horizontal = f.expected(n, phase, t)
    return float(_offsets(f, est[None], np.asarray(want, dtype=float)[None], horizontal)[0]), est, want


#: the stages of a flight, in order (:attr:`FlightLog.stage`: the last one reached)
STAGES = ("rehearsal override", "arming", "takeoff", "start", "trajectory", "landing", "stopped")
#: a drone counts as on the ground below this height (m; the estimate's)
GROUND_Z = 0.1
#: seconds after the stop to see every drone's supervisor report it not flying: supervisor.c's
#: isFlyingCheck holds "flying" for supervisor.landedTimeout (3 s by default) after the motors idle
LANDED_WAIT_S = 4.0

#: seconds between the watch's status lines (one a radio)
STATUS_S = 5.0
#: seconds the watcher may wake late before it reports the host stalled (and at least four of its periods)
HOST_STALL_S = 0.25
#: a drone counts as up above this height (m)
UP_HEIGHT = 0.2
#: seconds a battery must read below its type's voltage_critical in flight before the drone must
#: leave (one sample is a sag under a burst of thrust; the firmware's own low-power state waits too)
BATTERY_CRITICAL_S = 1.0


def status_lines(f: Flight, phase: str) -> list[str]:
    """One line a radio: drones up, the worst tracking error, the lowest battery
    (a 100-drone flight reads as 7 lines, not 100)."""
    groups: dict[tuple, list[str]] = {}
    for n in f.names:
        groups.setdefault(radio_of(f.fleet.robot(n).uri), []).append(n)
    out = []
    for key, names in groups.items():
        up, worst, low = 0, (-1.0, ""), (math.inf, "")
        for n in names:
            tel = f.links[n].telemetry["pose"]
            s = tel.get()
            if not s:
                continue
            up += s["stateEstimate.z"] > UP_HEIGHT
            if not f.rehearse:
                # the worst of every sample since the last line, each at the time its drone measured it
                # (as the flown log has them), not only the latest one
                start = f.status_from.get(n, 0)
                hist = tel.timed_history(start)
                f.status_from[n] = start + len(hist)
                offs = offsets_of(f, n, phase, hist or [(tel.t_latest, s)])
                worst = max(worst, (float(offs.max()), n))
            if "pm.vbat" in s:                           # (a firmware without power management: unwatched)
                low = min(low, (float(s["pm.vbat"]), n))
        where = "/".join(str(k) for k in key[1:] if k)
        track = f", worst tracking {worst[0]:.3f} m ({worst[1]})" if worst[1] else ""
        bat = f", lowest battery {low[0]:.2f} V ({low[1]})" if low[1] else ""
        out.append(f"  {phase} {where}: {up}/{len(names)} up{track}{bat}")
    return out


def note_clocks(f: Flight) -> None:
    """Name, once each, a drone whose clock runs more than 1 % off the host's (the fit of its
    telemetry's stamps: :class:`.radio.Telemetry`); its rate goes into the flown log."""
    for n in f.names:
        tel = f.links[n].telemetry.get("pose")
        if tel is None or n in f.fl.clock_rates or abs(tel.rate - 1.0) <= CLOCK_RATE_NOTE:
            continue
        f.fl.clock_rates[n] = round(tel.rate, 4)
        f.log(f"note: {n}'s clock runs at {tel.rate:.3f} of the host's ({abs(tel.rate - 1) * 100:.1f} % "
              f"{'slow' if tel.rate < 1 else 'fast'}); its samples are timed by the fitted rate")


def watch(f: Flight, seconds: float, phase: str) -> None:
    """Check every drone at twice the log rate for ``seconds``; :class:`_Fault`
    naming each faulted one; every ``STATUS_S`` a status line a radio."""
    t_end = f.clock.monotonic() + seconds
    t_status = f.clock.monotonic() + STATUS_S
    period = 0.5 / f.arena.flight.log_rate
    due = f.clock.monotonic()
    for n in f.names:                                  # the status lines judge this phase's samples only
        tel = f.links[n].telemetry["pose"]
        with tel.lock:
            f.status_from[n] = len(tel.history)
    while f.clock.monotonic() < t_end:
        late = f.clock.monotonic() - due
        if late > max(HOST_STALL_S, 4 * period):
            host_stall(f, late, phase)
        faults = {n: why for n in f.names if (why := fault_of(f, n, phase))}
        if faults:
            raise _Fault({**faults, **silent_neighbours(f, faults)})
        if f.clock.monotonic() >= t_status:
            note_clocks(f)
            for line in status_lines(f, phase):
                f.log(line)
            t_status += STATUS_S
        wait = min(period, max(0.0, t_end - f.clock.monotonic()))
        due = f.clock.monotonic() + wait
        f.sleep(wait)


def host_stall(f: Flight, late: float, phase: str) -> None:
    """The watcher woke ``late`` seconds after it should have: the host stalled (paused,
    swapped, starved), not the drones, which fly their uploaded plans meanwhile. Logged
    and recorded; the links are judged on their silence only from now on
    (:func:`heard_age`). A drone positioned by motion capture went without its poses
    for as long (the forwarder is this process's): past ``flight.link_timeout`` that
    ends the flight, since its estimate has been drifting on the IMU alone."""
    now = f.clock.monotonic()
    f.resumed = now
    t0 = min(f.starts.values()) if f.starts else now
    f.fl.host_stalls.append({"t": now - t0, "s": late, "phase": phase})
    f.log(f"host stall: the watcher ran {late:.2f} s late during the {phase} (this computer, not the drones: "
          f"{f.meanwhile}; no drone is judged on the time it was not heard)")
    tracked = [n for n in f.names if f.fleet.uses_mocap(n)]
    if tracked and late > f.arena.flight.link_timeout:
        raise _Fault({n: f"went {late:.1f} s without motion-capture poses: this computer stalled (more than "
                         f"flight.link_timeout {f.arena.flight.link_timeout:g} s)" for n in tracked})


def silent_neighbours(f: Flight, faults: dict[str, str]) -> dict[str, str]:
    """The drones on a faulted drone's radio that have been silent for more than
    half the link timeout as well: a radio that went away shows as all of its
    drones, not only the first whose telemetry passed the timeout."""
    radios = {radio_of(f.fleet.robot(n).uri): n for n in faults if n in f.links}
    out = {}
    for n in f.names:
        key = radio_of(f.fleet.robot(n).uri)
        if n in faults or key not in radios:
            continue
        age = heard_age(f, f.links[n].telemetry["pose"])
        if age > 0.5 * f.arena.flight.link_timeout:
            out[n] = f"lost the link too (no telemetry for {age:.1f} s; the radio of {radios[key]})"
    return out


def rehearsal_window(arena: Arena, duration: float) -> dict:
    """How a rehearsal fits the firmware's preflight timeout: ``sequence_s`` (from
    arming to settled after the landing, flown in full), the ``timeout_ms`` to
    set, and the ``trajectory_s`` watched before landing and ``land_s`` (from
    arming) at which the landing starts: the whole trajectory where the sequence
    fits 65.5 s, else as much as lands inside it."""
    tl = flight_timeline(arena, duration)
    sequence = tl["done"] + LANDING_SETTLE
    if sequence + REHEARSAL_MARGIN_S <= PREFLIGHT_TIMEOUT_MAX_S:
        return {"sequence_s": sequence, "timeout_ms": int(math.ceil((sequence + REHEARSAL_MARGIN_S) * 1000)),
                "trajectory_s": tl["land"] - tl["start"], "land_s": tl["land"], "shortened": False}
    land = PREFLIGHT_TIMEOUT_MAX_S - REHEARSAL_MARGIN_S - arena.landing.duration - LANDING_SETTLE
    if land <= tl["start"]:
        raise UploadError("cannot rehearse: the take-off and landing alone outlast the firmware's preflight "
                          f"timeout ({PREFLIGHT_TIMEOUT_MAX_S:g} s at most)",
                          {"arena": f"takeoff.duration {arena.takeoff.duration:g} s + landing.duration "
                                    f"{arena.landing.duration:g} s"})
    return {"sequence_s": sequence, "timeout_ms": 65535, "trajectory_s": land - tl["start"], "land_s": land,
            "shortened": True}


def hold_motors(f: Flight, window: dict) -> None:
    """The rehearsal's override on every drone before arming: outputs zero first, then the
    override, then the preflight timeout that covers the sequence; each write confirmed."""
    f.fl.rehearsal = {**window, "released": [], "not_released": {}, "timeout_before_ms": {}}
    failed = {}
    for n in f.names:
        link = f.links[n]
        try:
            f.fl.rehearsal["timeout_before_ms"][n] = int(link.get_param(PREFLIGHT_TIMEOUT, OVERRIDE_WRITE_S))
            for name in MOTOR_OUTPUTS:
                link.set_param(name, 0, OVERRIDE_WRITE_S)
            if link.set_param(MOTOR_OVERRIDE, 1, OVERRIDE_WRITE_S) != 1:
                raise UploadError(f"{MOTOR_OVERRIDE} did not take")
            link.set_param(PREFLIGHT_TIMEOUT, window["timeout_ms"], OVERRIDE_WRITE_S)
        except Exception as e:                         # noqa: BLE001 -- any failure: nobody arms
            failed[n] = f"could not hold its motors off for the rehearsal ({e})"
    if failed:
        raise _Fault(failed)
    what = (f"the whole trajectory ({window['trajectory_s']:.1f} s)" if not window["shortened"] else
            f"lands after {window['trajectory_s']:.1f} s of its {f.duration:.1f}-s trajectory: the firmware "
            f"disarms a drone armed but not flying after supervisor.prefltTimeout, at most "
            f"{PREFLIGHT_TIMEOUT_MAX_S:g} s, and this sequence lasts {window['sequence_s']:.1f} s")
    f.log(f"rehearsal: motors held off on every drone ({MOTOR_OVERRIDE} = 1, m1..m4 = 0; "
          f"{PREFLIGHT_TIMEOUT} = {window['timeout_ms']} ms); {what}; tracking and altitude checks are skipped "
          "(the drones stay on the floor), every other check holds")


def release_motors(f: Flight) -> None:
    """Undo the override (after the disarm) on every drone, whatever failed before; a
    drone that cannot be reached keeps it until it is power-cycled (it is not persistent)."""
    reh = f.fl.rehearsal
    for n in f.names:
        link = f.links[n]
        if link.lost.is_set():
            reh["not_released"][n] = link.lost_why or "link lost"
            continue
        try:
            link.set_param(MOTOR_OVERRIDE, 0, OVERRIDE_WRITE_S)
            before = reh["timeout_before_ms"].get(n)
            if before is not None:
                link.set_param(PREFLIGHT_TIMEOUT, before, OVERRIDE_WRITE_S)
            reh["released"].append(n)
        except Exception as e:                         # noqa: BLE001 -- keep undoing the others
            reh["not_released"][n] = str(e)
    if reh["not_released"]:
        f.log("rehearsal: could not undo the motor override on " + ", ".join(reh["not_released"])
              + f" ({MOTOR_OVERRIDE} may still be 1: power-cycle each before flying it)")
    else:
        f.log(f"rehearsal: motor override undone on every drone ({MOTOR_OVERRIDE} = 0)")


def arm(f: Flight) -> None:
    """The supervisor's arming request to every drone; each must succeed and report can-fly."""
    refused = {}
    for n in f.names:
        reply = f.links[n].request_arming(True, ARM_REPLY_S)
        if reply is not None and not reply[0]:
            refused[n] = "refused to arm (the supervisor's arming request failed)"
    if refused:
        raise _Fault(refused)
    t_end = f.clock.monotonic() + CAN_FLY_S
    while True:
        not_yet = [n for n in f.names
                   if not int(f.links[n].telemetry["pose"].get()["supervisor.info"]) >> SV_CAN_FLY & 1]
        if not not_yet:
            break
        lost = {n: f"{why} while arming" for n in not_yet if (why := link_lost(f, n))}
        if lost:                                         # not the supervisor's doing: nothing is heard of it
            raise _Fault({**lost, **silent_neighbours(f, lost)})
        if f.clock.monotonic() > t_end:
            raise _Fault({n: f"armed, but the supervisor does not report can-fly within {CAN_FLY_S:g} s"
                          for n in not_yet})
        f.sleep(0.02)
    f.log(f"armed: {names_text(f.names)}")


def radio_protocol(f: Flight, names: list[str]) -> int:
    """The protocol every drone of a radio understands (the lowest they reported at connect):
    a broadcast's packets take its form. A radio whose drones differ is named once."""
    versions = {n: f.links[n].protocol_version for n in names if n in f.links}
    common = common_protocol(versions.values())
    if len(set(versions.values())) > 1:
        key = tuple(sorted(names))
        if key not in f.mixed_radios:
            f.mixed_radios.add(key)
            by = ", ".join(f"{v}: {names_text(sorted(n for n, w in versions.items() if w == v))}"
                           for v in sorted(set(versions.values())))
            f.log(f"note: the drones of radio {broadcast_uri(f.fleet, names)} speak CRTP protocols {by}; its "
                  f"broadcasts take protocol {common}'s form, which all of them understand")
    return common


def broadcast(f: Flight, groups: dict, payload, rounds: list | None = None) -> tuple[float, float]:
    """``payload`` broadcast on every radio of ``groups`` at the same moment
    (:func:`.radio.broadcast_together`, the fleet's repeats); every radio closed after.
    ``payload`` is the packet, or a function of a protocol version giving it: then each
    radio's copy takes the form its drones all understand (:func:`radio_protocol`)."""
    b = f.fleet.broadcasts
    bcs, payloads = [], []
    try:
        for names in groups.values():
            bcs.append(f.backend.broadcaster(broadcast_uri(f.fleet, names), b.num_repeats, b.delay_between_repeats_ms))
            payloads.append(payload(radio_protocol(f, names)) if callable(payload) else payload)
        return broadcast_together(bcs, payloads, b.num_repeats, b.delay_between_repeats_ms, f.clock, rounds)
    finally:
        for bc in bcs:
            bc.close()


def _radios(groups: dict) -> str:
    return ", ".join(f"{'/'.join(k[1:])} ({len(v)})" for k, v in groups.items())


def take_off(f: Flight) -> None:
    """Every drone takes off at once: one broadcast a radio where every link is a
    Crazyradio's, else packets one by one, whose spread predicts the start's."""
    a = f.arena
    groups = broadcast_groups(f.fleet, f.names, udp=f.backend.udp_broadcasts)
    if groups is not None:
        t0, t1 = broadcast(f, groups, hl_takeoff(a.takeoff.height, a.takeoff.duration, FLIGHT_GROUP))
        f.fl.takeoff_spread = t1 - t0
        f.log(f"take off: one broadcast on each radio, {_radios(groups)}")
        return
    t = f.send_all("take off", lambda link: link.takeoff(a.takeoff.height, a.takeoff.duration))
    f.fl.takeoff_spread = max(t.values()) - min(t.values())
    if f.fl.takeoff_spread > a.flight.max_start_spread:
        raise _Fault({"fleet": f"the take-off packets spread over {f.fl.takeoff_spread * 1000:.0f} ms, more than "
                               f"flight.max_start_spread {a.flight.max_start_spread * 1000:.0f} ms"})


def start(f: Flight) -> None:
    """Every trajectory at once: one broadcast a radio, all radios together, where
    every link is a Crazyradio's; else one packet per link, back to back."""
    fl, b = f.fl, f.fleet.broadcasts
    groups = broadcast_groups(f.fleet, f.names, udp=f.backend.udp_broadcasts)
    if groups is not None:
        rounds: list = []
        t0, t1 = broadcast(f, groups, lambda protocol: hl_start_trajectory(TRAJECTORY_ID, FLIGHT_GROUP, protocol),
                           rounds)
        fl.start_spread = t1 - t0
        fl.start_radio_spread = max(b - a for a, b in rounds) if rounds else 0.0
        fl.start_last_radio_spread = rounds[-1][1] - rounds[-1][0] if rounds else 0.0
        f.starts = {n: t0 for n in f.names}
        first = next(iter(groups.values()))[0]
        where = (f"on {f.fleet.robot(first).uri.rsplit('/', 1)[0]}/" if len(groups) == 1
                 else f"on each of {len(groups)} radios at once ({_radios(groups)})")
        extra = len(rounds) - b.num_repeats
        fl.start_method = f"one broadcast {where} (group mask 0x{FLIGHT_GROUP:02x}, " \
                          f"{b.num_repeats} repeats over {fl.start_spread * 1000:.1f} ms" + \
                          (f", each on every radio within {fl.start_radio_spread * 1000:.1f} ms, the last within "
                           f"{fl.start_last_radio_spread * 1000:.1f} ms"
                           + (f" after {extra} more to close it" if extra > 0 else "") + ")"
                           if len(groups) > 1 else ")")
    else:
        f.starts = f.send_all("start trajectory", lambda link: link.start_trajectory(TRAJECTORY_ID))
        fl.start_spread = max(f.starts.values()) - min(f.starts.values())
        fl.start_method = f"one packet per link (no shared radio to broadcast on), spread " \
                          f"{fl.start_spread * 1000:.1f} ms"
    f.log(f"started: {fl.start_method}")
    if fl.start_spread > f.arena.flight.max_start_spread:
        raise _Fault({"fleet": f"the start packets spread over {fl.start_spread * 1000:.0f} ms, more than "
                               f"flight.max_start_spread {f.arena.flight.max_start_spread * 1000:.0f} ms"})


def land(f: Flight) -> None:
    """Land everyone, watched, then stop the motors."""
    a = f.arena
    f.send_all("land", lambda link: link.land(a.landing.height, a.landing.duration), f.airborne)
    watch(f, a.landing.duration + LANDING_SETTLE, "landing")
    f.send_all("stop", lambda link: link.stop())
    f.fl.told_to_land = True
    f.fl.stage = "stopped"


def ground_state(f: Flight, n: str) -> tuple[object, str]:
    """Whether drone ``n`` is seen on the ground now: ``(True, "")``, ``(False, why)`` or
    ``("unknown", why)`` (its link lost or its telemetry stale: nothing seen of it)."""
    lost = link_lost(f, n)
    if lost:
        return "unknown", f"{lost}: not seen after the landing"
    s = f.links[n].telemetry["pose"].get()
    z, bits = float(s["stateEstimate.z"]), int(s["supervisor.info"])
    for bit, what in ((SV_CRASHED, "crashed"), (SV_TUMBLED, "tumbled"), (SV_LOCKED, "locked (emergency stop)")):
        if bits >> bit & 1:
            return False, f"at z = {z:.2f} m, not landed: the supervisor reports it {what}"
    if z > GROUND_Z:
        return False, f"its estimate is at z = {z:.2f} m (on the ground below {GROUND_Z:g} m)"
    if bits >> SV_IS_FLYING & 1:
        return False, "on the floor by its estimate, but its supervisor still reports it flying"
    return True, ""


def observe_landing(f: Flight) -> None:
    """After the stop: each drone's :func:`ground_state`, waited for (bounded by
    :data:`LANDED_WAIT_S`) while its supervisor still counts it as flying."""
    t_end = f.clock.monotonic() + LANDED_WAIT_S
    while True:
        seen = {n: ground_state(f, n) for n in f.names}
        waiting = [n for n, (v, _) in seen.items() if v is False]
        if not waiting or f.clock.monotonic() >= t_end:
            break
        f.sleep(0.5 / f.arena.flight.log_rate)
    f.fl.landed_state = {n: v for n, (v, _) in seen.items()}
    f.fl.landed_why = {n: why for n, (v, why) in seen.items() if v is not True}
    if f.fl.landed_why:
        f.log("not seen landed: " + "; ".join(f"{n}: {w}" for n, w in f.fl.landed_why.items()))


def abort(f: Flight, faults: dict[str, str]) -> None:
    """Land, then stop, every drone whatever fails on the way (and through a second Ctrl-C)."""
    a = f.arena
    f.fl.faults = faults
    now = f.clock.monotonic()
    f.fl.aborted_at = {n: now - f.starts[n] if n in f.starts else -1.0 for n in f.names}   # -1: before the start
    f.log("aborting the flight: land, then stop, every drone (" + "; ".join(f"{k}: {v}" for k, v in faults.items())
          + ")")
    _each(f, lambda link: link.land(a.landing.height, a.landing.duration), f.airborne)
    try:
        f.clock.sleep(a.landing.duration + LANDING_SETTLE)
    except KeyboardInterrupt:
        pass
    _each(f, lambda link: link.stop())
    f.fl.told_to_land = True
    # a radio that went away shows its drones' links lost one by one: by now (the landing's wait
    # later) every drone not heard from is named, not only the first that passed the timeout
    also = {n: f"{why} (found after the abort)" for n in f.names if n not in f.fl.faults and (why := link_lost(f, n))}
    if also:
        f.fl.faults = {**f.fl.faults, **also}
        f.log(f"lost the link as well: {names_text(sorted(also))}")


def finish(f: Flight) -> None:
    """See where every drone is (:func:`observe_landing`), disarm every drone, undo a
    rehearsal's override, keep what each logged (t from its own start), close every link."""
    try:
        observe_landing(f)
    except KeyboardInterrupt:
        f.fl.landed_state = {n: f.fl.landed_state.get(n, "unknown") for n in f.names}
        f.fl.landed_why = {n: "not observed: interrupted" for n in f.names if f.fl.landed_state[n] is not True}
    _each(f, lambda link: link.request_arming(False, 0.0))
    f.clock.sleep(0.1)
    if f.fl.rehearsal is not None:
        release_motors(f)
    for n in f.names:
        tel = f.links[n].telemetry["pose"]
        with tel.lock:
            tel.recording = False
        hist = tel.timed_history()                    # each sample at the time the drone measured it
        t0 = f.starts.get(n, hist[0][0] if hist else 0.0)
        f.fl.samples[n] = np.array([(t - t0, s["stateEstimate.x"], s["stateEstimate.y"], s["stateEstimate.z"],
                                     s.get("pm.vbat", math.nan)) for t, s in hist], dtype=float).reshape(-1, 5)
    close_links([f.links[n] for n in f.names], f.backend.concurrent)


def start_recording(f: Flight) -> None:
    """Every drone's pose samples kept from now on (the flown log), none from before."""
    for n in f.names:
        tel = f.links[n].telemetry["pose"]
        with tel.lock:
            tel.history.clear()
            tel.recording = True


def _each(f: Flight, command, names: list[str] | None = None) -> None:
    for n in f.names if names is None else names:
        try:
            command(f.links[n])
        except Exception:
            pass


def fly_plan(plan: PlanFile, links: dict[str, DroneLink], fleet: Fleet, arena: Arena, log=print, sleep=None,
        backend: Backend | None = None, rehearse: bool = False) -> FlightLog:
    """Arm, take off, start, watch, land, stop. Raises :class:`UploadError` naming
    every faulted drone (after landing everyone); returns the :class:`FlightLog`
    (also attached to the error as ``flight``). ``backend``: what the links came
    from (its clock and broadcasts; default stock cflib). ``rehearse``: the same
    with the motors held off (the module's docstring)."""
    f = Flight(plan, links, fleet, arena, backend or CflibBackend(), log, sleep, rehearse)
    tl = flight_timeline(arena, f.duration)
    window = rehearsal_window(arena, f.duration) if rehearse else None
    start_recording(f)
    fl = f.fl
    try:
        if window is not None:
            fl.stage = "rehearsal override"
            hold_motors(f, window)
        t_arm = f.clock.monotonic()
        fl.stage = "arming"
        arm(f)
        fl.stage = "takeoff"
        take_off(f)
        watch(f, tl["start"] - tl["takeoff"], "takeoff")
        fl.stage = "start"
        start(f)
        trajectory = tl["land"] - tl["start"]
        if window is not None:                         # land by land_s from arming, whatever arming took
            trajectory = max(0.0, min(window["trajectory_s"], t_arm + window["land_s"] - f.clock.monotonic()))
        fl.stage = "trajectory"
        watch(f, trajectory, "trajectory")
        fl.stage = "landing"
        land(f)
        fl.outcome = "done"
    except (_Fault, KeyboardInterrupt) as e:
        fl.outcome = "aborted" if isinstance(e, _Fault) else "interrupted"
        abort(f, e.faults if isinstance(e, _Fault) else {"operator": "Ctrl-C"})
    finally:
        finish(f)
    if f.fl.faults:
        err = UploadError("flight aborted, every drone told to land and stop", f.fl.faults)
        err.flight = f.fl
        raise err
    return f.fl


def tracking_error(plan: PlanFile, fl: FlightLog) -> dict[str, np.ndarray]:
    """Per drone ``[K, 2]``: (t, distance of the flown estimate from the plan) over the
    trajectory, or over the part flown before an abort (the landing after it is no
    tracking of the plan)."""
    out = {}
    for n, s in fl.samples.items():
        poly = plan.polys[n]
        m = (s[:, 0] >= 0) & (s[:, 0] <= min(poly.duration, fl.aborted_at.get(n, math.inf)))
        if not m.any():
            out[n] = np.zeros((0, 2))
            continue
        want = poly.evaluate(s[m, 0])[:, :3]
        out[n] = np.stack([s[m, 0], np.linalg.norm(s[m, 1:4] - want, axis=1)], axis=1)
    return out
