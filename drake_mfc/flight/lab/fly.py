"""Fly an uploaded plan: arm, take off together, start every trajectory at once,
watch every drone, land everyone on any fault, and keep the flown log.

- Arming: the supervisor's arming request to every drone; each must answer
  success and report can-fly (firmware that requires arming refuses every
  high-level command with EBUSY until then). Arming happens last, since the
  firmware disarms 30 s after arming without a take-off.
- Start: one broadcast (group mask) where every link shares one Crazyradio
  channel (:class:`link.Broadcaster`, Crazyswarm2's way); otherwise one packet
  per link back to back, whose spread is measured and held to the arena's
  ``flight.max_start_spread`` (the take-off, sent the same way, is measured
  first, so a fleet that cannot start together lands before its trajectories
  start).
- Watch, at the log rate: a lost link (cflib's event or a log stream older
  than ``flight.link_timeout``), a drone whose estimate leaves its plan by more
  than ``flight.tracking_tolerance``, a supervisor fault (tumbled, crashed,
  locked, no longer able to fly), an error reply of the high-level commander,
  or Ctrl-C: then every drone is told to land, then stop, and the report says
  which drone and why.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ...errors import UploadError
from ..config import Arena, Fleet
from ..planning.closedloop import HOVER_BEFORE_LAND, HOVER_BEFORE_START
from .link import Broadcaster, Link, broadcast_radio
from ..formats.planfile import PlanFile
from .setup import FLIGHT_GROUP, SV_CAN_FLY, SV_CRASHED, SV_LOCKED, SV_TUMBLED

TRAJECTORY_ID = 1


@dataclass
class FlightLog:
    """What was flown: per drone ``[K, 5]`` samples (t s from its own trajectory
    start, x, y, z, vbat), the start spread and every fault."""

    samples: dict[str, np.ndarray] = field(default_factory=dict)
    takeoff_spread: float = 0.0
    start_spread: float = 0.0
    start_method: str = ""
    faults: dict[str, str] = field(default_factory=dict)
    landed: bool = False

    @property
    def ok(self) -> bool:
        return self.landed and not self.faults


class _Fault(Exception):
    def __init__(self, faults: dict[str, str]):
        self.faults = faults
        super().__init__("; ".join(f"{k}: {v}" for k, v in faults.items()))


def fly(plan: PlanFile, links: dict[str, Link], fleet: Fleet, arena: Arena, log=print,
        sleep=time.sleep) -> FlightLog:
    """Arm, take off, start, watch, land, stop. Raises :class:`UploadError` naming
    every faulted drone (after landing everyone); returns the :class:`FlightLog`
    (also attached to the error as ``flight``)."""
    names = [n for n in plan.names if n in links]
    fl = FlightLog()
    polys = {n: plan.polys[n] for n in names}
    duration = max(p.duration for p in polys.values())
    stand = {n: np.asarray(fleet.robot(n).initial_position, dtype=float) for n in names}
    end = {n: polys[n].evaluate(np.array([polys[n].duration]))[0, :3] for n in names}
    tol, h = arena.flight_tracking_tolerance, arena.takeoff_height
    for n in names:
        tel = links[n].telemetry["pose"]
        with tel.lock:
            tel.history.clear()
            tel.recording = True
    starts: dict[str, float] = {}

    def send_all(what, fn) -> dict[str, float]:
        t = {}
        for n in names:
            fn(links[n].cf.high_level_commander)
            t[n] = time.monotonic()
        log(f"{what}: {', '.join(names)}")
        return t

    def expected(n: str, phase: str, now: float):
        """(position the drone should be near, horizontal only?)"""
        if phase == "takeoff":
            return stand[n], True
        if phase == "trajectory":
            tt = min(max(now - starts[n], 0.0), polys[n].duration)
            return polys[n].evaluate(np.array([tt]))[0, :3], False
        return end[n], True

    def check(phase: str) -> None:
        faults = {}
        for n in names:
            link = links[n]
            tel = link.telemetry["pose"]
            if link.lost.is_set():
                faults[n] = f"lost the link ({link.lost_why or 'link lost'})"
                continue
            age = tel.age()
            if age > arena.flight_link_timeout:
                faults[n] = f"lost the link (no telemetry for {age:.1f} s)"
                continue
            if link.hl_errors:
                faults[n] = f"the high-level commander answered: {link.hl_errors[0]}"
                continue
            s = tel.get()
            bits = int(s["supervisor.info"])
            for bit, why in ((SV_TUMBLED, "tumbled"), (SV_CRASHED, "crashed"), (SV_LOCKED, "locked")):
                if bits >> bit & 1:
                    faults[n] = f"the supervisor reports it {why}"
            if n in faults:
                continue
            if not bits >> SV_CAN_FLY & 1:
                faults[n] = f"the supervisor no longer lets it fly (state bits 0x{bits:04x}: disarmed?)"
                continue
            est = np.array([s["stateEstimate.x"], s["stateEstimate.y"], s["stateEstimate.z"]])
            want, horizontal = expected(n, phase, tel.t_latest)
            if horizontal:
                off = float(np.hypot(*(est[:2] - want[:2])))
                off = max(off, est[2] - (h + tol), -tol - est[2])
            else:
                off = float(np.linalg.norm(est - want))
            if off > tol:
                faults[n] = (f"left its plan by {off:.2f} m during the {phase} (tolerance {tol:g} m): estimate "
                             f"({est[0]:.2f}, {est[1]:.2f}, {est[2]:.2f}), plan ({want[0]:.2f}, {want[1]:.2f}, "
                             f"{want[2]:.2f})")
        if faults:
            raise _Fault(faults)

    def watch(seconds: float, phase: str) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            check(phase)
            sleep(min(0.5 / arena.flight_log_rate, max(0.0, t_end - time.monotonic())))

    try:
        # -- arm -----------------------------------------------------------------
        refused = {}
        for n in names:
            reply = links[n].request_arming(True, 2.0)
            if reply is not None and not reply[0]:
                refused[n] = "refused to arm (the supervisor's arming request failed)"
        if refused:
            raise _Fault(refused)
        t_end = time.monotonic() + 3.0
        while True:
            not_yet = [n for n in names if not int(links[n].telemetry["pose"].get()["supervisor.info"]) >> SV_CAN_FLY & 1]
            if not not_yet:
                break
            if time.monotonic() > t_end:
                raise _Fault({n: "armed, but the supervisor does not report can-fly within 3 s" for n in not_yet})
            sleep(0.02)
        log(f"armed: {', '.join(names)}")
        # -- take off: sent one by one, its spread predicts the start's --------------
        t = send_all("take off", lambda hl: hl.takeoff(h, arena.takeoff_duration))
        fl.takeoff_spread = max(t.values()) - min(t.values())
        uri = broadcast_radio(fleet, names)
        if uri is None and fl.takeoff_spread > arena.flight_max_start_spread:
            raise _Fault({"fleet": f"the take-off packets spread over {fl.takeoff_spread * 1000:.0f} ms, more than "
                                   f"flight.max_start_spread {arena.flight_max_start_spread * 1000:.0f} ms"})
        watch(arena.takeoff_duration + HOVER_BEFORE_START, "takeoff")
        # -- start: one broadcast where the radio is shared, else back to back ---------
        if uri is not None:
            b = Broadcaster(uri, fleet.broadcasts.num_repeats, fleet.broadcasts.delay_between_repeats_ms)
            try:
                t0 = time.monotonic()
                fl.start_spread = b.start_trajectory(TRAJECTORY_ID, FLIGHT_GROUP)
            finally:
                b.close()
            starts = {n: t0 for n in names}
            fl.start_method = f"one broadcast on {uri.rsplit('/', 1)[0]}/ (group mask 0x{FLIGHT_GROUP:02x}, " \
                              f"{fleet.broadcasts.num_repeats} repeats over {fl.start_spread * 1000:.1f} ms)"
        else:
            starts = send_all("start trajectory", lambda hl: hl.start_trajectory(TRAJECTORY_ID, 1.0,
                                                                                  relative_position=False))
            fl.start_spread = max(starts.values()) - min(starts.values())
            fl.start_method = f"one packet per link (no shared radio to broadcast on), spread " \
                              f"{fl.start_spread * 1000:.1f} ms"
        log(f"started: {fl.start_method}")
        if fl.start_spread > arena.flight_max_start_spread:
            raise _Fault({"fleet": f"the start packets spread over {fl.start_spread * 1000:.0f} ms, more than "
                                   f"flight.max_start_spread {arena.flight_max_start_spread * 1000:.0f} ms"})
        watch(duration + HOVER_BEFORE_LAND, "trajectory")
        send_all("land", lambda hl: hl.land(arena.landing_height, arena.landing_duration))
        watch(arena.landing_duration + 0.5, "landing")
        send_all("stop", lambda hl: hl.stop())
        fl.landed = True
    except (_Fault, KeyboardInterrupt) as e:
        fl.faults = e.faults if isinstance(e, _Fault) else {"operator": "Ctrl-C"}
        log("aborting the flight: land, then stop, every drone (" +
            "; ".join(f"{k}: {v}" for k, v in fl.faults.items()) + ")")
        for n in names:
            try:
                links[n].cf.high_level_commander.land(arena.landing_height, arena.landing_duration)
            except Exception:
                pass
        try:
            time.sleep(arena.landing_duration + 0.5)
        except KeyboardInterrupt:
            pass
        for n in names:
            try:
                links[n].cf.high_level_commander.stop()
            except Exception:
                pass
        fl.landed = True
    finally:
        for n in names:
            try:
                links[n].cf.supervisor.send_arming_request(False)
            except Exception:
                pass
        time.sleep(0.1)
        for n in names:
            tel = links[n].telemetry["pose"]
            with tel.lock:
                tel.recording = False
                hist = list(tel.history)
            t0 = starts.get(n, hist[0][0] if hist else 0.0)
            fl.samples[n] = np.array([(t - t0, s["stateEstimate.x"], s["stateEstimate.y"], s["stateEstimate.z"],
                                       s["pm.vbat"]) for t, s in hist], dtype=float).reshape(-1, 5)
            links[n].close()
    if fl.faults:
        err = UploadError("flight aborted, every drone told to land and stop", fl.faults)
        err.flight = fl
        raise err
    return fl


def tracking_error(plan: PlanFile, fl: FlightLog) -> dict[str, np.ndarray]:
    """Per drone ``[K, 2]``: (t, distance of the flown estimate from the plan) over the trajectory."""
    out = {}
    for n, s in fl.samples.items():
        poly = plan.polys[n]
        m = (s[:, 0] >= 0) & (s[:, 0] <= poly.duration)
        if not m.any():
            out[n] = np.zeros((0, 2))
            continue
        want = poly.evaluate(s[m, 0])[:, :3]
        out[n] = np.stack([s[m, 0], np.linalg.norm(s[m, 1:4] - want, axis=1)], axis=1)
    return out
