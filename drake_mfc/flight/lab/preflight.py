"""Pre-flight checks: the plan against the fleet (before any radio traffic) and,
on board, each drone's spot, supervisor state and battery. Every failure is
named; nobody takes off if one fails."""
from __future__ import annotations

import numpy as np

from ..config import Fleet
from .radio import DroneLink
from ..formats.planfile import PlanFile
from .setup import SV_CAN_BE_ARMED, SV_CAN_FLY, SV_CRASHED, SV_IS_ARMED, SV_LOCKED, SV_TUMBLED


def plan_matches_fleet(plan: PlanFile, fleet: Fleet, tolerance: float, takeoff_height: float) -> dict[str, str]:
    """Problems (robot -> why) where the plan was not made for this fleet: a fleet
    drone the plan leaves out, a plan drone the fleet lacks, a plan whose first
    point is not above that robot's ``initial_position`` or not at the take-off
    height."""
    problems: dict[str, str] = {}
    fleet_names, plan_names = set(fleet.names), set(plan.names)
    src = fleet.source or "the fleet file"
    for n in fleet.names:
        if n not in plan_names:
            problems[n] = (f"enabled in {src} but the plan has no trajectory for it (the plan flies "
                           f"{', '.join(plan.names)}; disable it or make the plan for this fleet)")
    for n in plan.names:
        if n not in fleet_names:
            problems[n] = f"in the plan but not an enabled robot of {src} (it enables {', '.join(fleet.names)})"
    for n in plan.names:
        if n not in fleet_names:
            continue
        first = plan.polys[n].evaluate(np.array([0.0]))[0, :3]
        stand = np.asarray(fleet.robot(n).initial_position)
        dxy = float(np.hypot(*(first[:2] - stand[:2])))
        if dxy > tolerance:
            problems[n] = (f"the plan starts it at ({first[0]:.2f}, {first[1]:.2f}), {dxy:.2f} m from its "
                           f"initial_position ({stand[0]:.2f}, {stand[1]:.2f}) in {src} (tolerance {tolerance:g} m)")
        elif abs(first[2] - takeoff_height) > tolerance:
            problems[n] = (f"the plan starts it at height {first[2]:.2f} m, not at the take-off height "
                           f"{takeoff_height:g} m")
    return problems


def check_spot(estimate: np.ndarray, name: str, fleet: Fleet, tolerance: float) -> str | None:
    """Whether the drone's estimate stands on its ``initial_position``; the error
    names the distance and, when it stands on another robot's spot, that robot."""
    stand = np.asarray(fleet.robot(name).initial_position)
    d = float(np.linalg.norm(estimate - stand))
    if d <= tolerance:
        return None
    msg = (f"stands at ({estimate[0]:.2f}, {estimate[1]:.2f}, {estimate[2]:.2f}), {d:.2f} m from its "
           f"initial_position ({stand[0]:.2f}, {stand[1]:.2f}, {stand[2]:.2f}) (tolerance {tolerance:g} m)")
    others = [(float(np.linalg.norm(estimate - np.asarray(r.initial_position))), r.name)
              for r in fleet.robots if r.name != name]
    if others:
        d2, other = min(others)
        if d2 <= tolerance:
            msg += f": it is on {other}'s spot ({d2:.2f} m), swapped?"
    return msg


def supervisor_problem(bits: int) -> str | None:
    """Why the supervisor would not let the drone fly (before arming), or None."""
    if bits >> SV_TUMBLED & 1:
        return "the supervisor reports it tumbled (upside down?)"
    if bits >> SV_LOCKED & 1:
        return "the supervisor is locked (emergency stop); restart the drone"
    if bits >> SV_CRASHED & 1:
        return "the supervisor reports a crash; recover or restart the drone"
    if not (bits >> SV_CAN_BE_ARMED & 1 or bits >> SV_IS_ARMED & 1 or bits >> SV_CAN_FLY & 1):
        return f"the supervisor says it cannot be armed (state bits 0x{bits:04x})"
    return None


def estimate_of(link: DroneLink) -> np.ndarray:
    tel = link.telemetry["pose"].get()
    return np.array([tel["stateEstimate.x"], tel["stateEstimate.y"], tel["stateEstimate.z"]], dtype=float)
