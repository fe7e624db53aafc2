"""The lab flight's timeline, once: take-off, hover, the trajectory, hover, land.

The closed-loop check flies it through the quadrotor model
(:mod:`.planning.closedloop`), the watcher waits on it (:mod:`.lab.phases`), and
the Crazyswarm2 script flies it (:mod:`.formats.crazyswarm2`)::

    0 ── take-off ──> takeoff.duration ── hover ──> start ── trajectory ──> end ── hover ──> land ── landing ──> done
"""
from __future__ import annotations

#: seconds of hover between the take-off's end and the start, and after the trajectory
HOVER_BEFORE_START = 0.5
HOVER_BEFORE_LAND = 0.2
#: what the watcher waits after the landing command beyond its duration, for the drones to settle
LANDING_SETTLE = 0.5


def flight_timeline(arena, poly_duration: float) -> dict:
    """Start times (s from the take-off command) of each phase: ``takeoff``,
    ``start``, ``end`` (of the trajectory), ``land`` and ``done``."""
    t_start = arena.takeoff.duration + HOVER_BEFORE_START
    t_end = t_start + poly_duration
    t_land = t_end + HOVER_BEFORE_LAND
    return {"takeoff": 0.0, "start": t_start, "end": t_end, "land": t_land,
            "done": t_land + arena.landing.duration}
