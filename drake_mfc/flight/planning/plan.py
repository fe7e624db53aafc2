"""Flight plans: the Drake diagram flown open loop from where the drones stand,
fitted with Poly4D pieces, checked, and written as MCAP (docs/architecture.md, "Flight").

    from drake_mfc.flight import Arena, Fleet, make_plan
    from drake_mfc.flight.formats.planfile import write_plan
    from drake_mfc.scenario import Scenario

    plan = make_plan(Scenario.load("diagrams/moving_gaussian_flight.yaml"),
                     Arena.load("flight/arena.yaml"), Fleet.load("flight/crazyflies.yaml"))
    print(plan.margins)                 # closest approach, peak speed and acceleration, fit error
    write_plan(plan, "flight/plans/plan.mcap")

The diagram runs with one agent per enabled drone, open-loop control, the
potential field with the arena's speed limit, and the drones' initial
positions (mapped into swarm coordinates) as its initial state. Positions are
logged after every Euler substep and fitted per drone with pieces of
``epochs_per_piece`` epochs that join continuously through the arena's
``fit_continuity`` (jerk by default), start and end at rest, and start exactly where the drone
hovers after take-off. The pieces the drone will fly (float32) are checked at
``check_rate`` Hz or finer before anything is written.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ...core.errors import PlanError
from ...scenario import Scenario
from ..config import FIT_CONTINUITY, PIECE_BYTES, TRAJECTORY_MEMORY, Arena, Fleet
from .poly import NCOEF, PiecewisePoly, fit_piecewise

#: the checks a plan may fail on its jerk-continuous fit and pass on an acceleration-continuous one
FIT_SENSITIVE = frozenset({"fit_error", "tracking", "motors", "tilt", "speed", "acceleration", "jerk"})
JOINT_WINDOW_S = 0.05        # firmware.JOINT_WINDOW, without importing numba here


@dataclass
class Check:
    """One check's worst case: ``value`` against ``limit`` (``ok`` when within)."""

    name: str
    value: float
    limit: float
    where: str
    when: float
    ok: bool
    unit: str = "m"
    detail: str = ""          # a full sentence that replaces the generic description

    def describe(self) -> str:
        if self.name == "bounds":
            state = (f"{-self.value:.4f} m inside" if self.ok else f"{self.value:.4f} m outside")
            return f"bounds: closest to the arena's bounds: {self.where} {state} at t = {self.when:.2f} s"
        if self.name == "memory":
            return (f"memory: {self.where} needs {self.value:.0f} {self.unit}; the trajectory memory holds "
                    f"{self.limit:.0f}")
        if self.detail:
            return self.detail
        rel = ">=" if self.name in ("separation", "flown_separation") else "<="
        return (f"{self.name}: {self.where} {self.value:.4f} {self.unit} at t = {self.when:.2f} s "
                f"(limit {rel} {self.limit:g} {self.unit}, {'margin' if self.ok else 'violated by'} "
                f"{abs(self.limit - self.value):.4f})")


@dataclass
class Plan:
    """A checked flight plan for every enabled drone of a fleet."""

    scenario: Scenario
    arena: Arena
    fleet: Fleet
    seed: int
    epochs: int
    polys: list[PiecewisePoly]                 # per drone, float32 values
    times: np.ndarray                          # [S] s, the simulation's substep samples
    positions: np.ndarray                      # [S, N, 3] arena metres (simulated)
    checks: list[Check] = field(default_factory=list)
    episode_return: float = math.nan
    min_distance_swarm: float = math.nan
    max_step_ratio: float | None = None
    timings: dict = field(default_factory=dict)    # seconds: simulation, fit, checks
    trajectory_format: str = "poly4d"              # poly4d | compressed
    format_reason: str = ""
    #: which derivative the pieces are continuous through, and why (the arena's fit_continuity)
    continuity_reason: str = ""
    images: list[bytes] = field(default_factory=list)   # per drone, the trajectory-memory image
    closed: object = None                          # closedloop.ClosedLoop, when the check ran
    budget: object = None                          # Budget

    @property
    def names(self) -> list[str]:
        return self.fleet.names

    @property
    def duration(self) -> float:
        return self.polys[0].duration

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def controller(self) -> dict:
        """The on-board controller its checks modelled (:func:`.firmware.controller_record`): set-up
        sets it where the fleet file is silent and refuses a drone that runs another."""
        from .firmware import controller_record

        return controller_record()

    @property
    def margins(self) -> dict:
        """The checks' worst values (closest approach, peak speed and acceleration,
        worst fit error, bounds, pieces per drone) as plain data."""
        return margins(self.checks, self.polys[0], self.arena, self.trajectory_format, self.format_reason,
                       self.budget, self.closed)


def margins(checks: list, poly, arena, trajectory_format: str, format_reason: str, budget=None, closed=None) -> dict:
    """Every check's worst value, limit, where and when, the pieces, the separation
    budget and the closed-loop figures as plain data (a plan's metadata, ``--json``)."""
    out = {c.name: {"value": c.value, "limit": c.limit, "where": c.where, "t": c.when, "ok": c.ok} for c in checks}
    out["pieces_per_drone"] = poly.n_pieces
    out["duration_s"] = poly.duration
    out["trajectory_format"] = trajectory_format
    out["format_reason"] = format_reason
    out["ramp_duration_s"] = arena.ramp_duration
    if budget is not None:
        out["budget"] = budget.as_dict()
    if closed is not None:
        cl = closed
        out["closed_loop"] = {"model": cl.model, "rate_hz": arena.closed_loop.rate,
                              "seconds": cl.seconds, "limits": cl.limits, "drones": cl.per_drone,
                              "departure_error_m": cl.error_in(cl.timeline["start"], cl.timeline["start"] + 2.0)}
        if cl.firmware is not None:
            fw = cl.firmware
            out["closed_loop"]["firmware"] = {
                "model": fw.model, "seconds": fw.seconds, "full_scale": 65535, "hover_command": fw.hover_command,
                "joint_window_s": JOINT_WINDOW_S, "times_from": "the take-off command", "drones": fw.per_drone}
    return out


def plan_scenario(scenario: Scenario, arena: Arena, fleet: Fleet, epochs: int | None = None,
                  control: str | None = "open_loop") -> Scenario:
    """The scenario the plan simulates (``control`` None: the scenario's own, as the closed
    loop flies it): one agent per drone, open loop, avoidance
    on with the arena's speed limit (or the scenario's, if lower) and at least the
    arena's ``c_rep_min`` repulsion (the swarm scenarios' c_rep is tuned for
    hundreds of simulated agents; ten drones need a stronger one to stay apart)."""
    av = scenario.avoidance
    limit = arena.swarm_speed_limit if av.max_speed is None else min(av.max_speed, arena.swarm_speed_limit)
    s = scenario.replace(agents=len(fleet), control=control or scenario.control, avoidance_enabled=True,
                         avoidance=dataclasses.replace(av, max_speed=limit, c_rep=max(av.c_rep, arena.c_rep_min)))
    if epochs is not None:
        s = s.replace(steps=int(epochs))
    return s


def warp(arena: Arena, sim_duration: float) -> tuple[float, "callable"]:
    """The ramp: flown time -> simulation time (seconds of flight either way).

    The swarm's clock runs at ``sigma'(t)`` of real time: it speeds up from 0 to 1
    over ``ramp_duration`` with the firmware's rest-to-rest blend (so the plan
    leaves hover with zero velocity, acceleration and jerk), runs at 1, and slows
    back to 0 the same way at the end. Every drone shares the clock, so the
    configurations flown are exactly the simulated ones (the separation is
    unchanged) and only the departure and arrival are slower. Returns the flown
    duration (``sim_duration + ramp_duration``) and ``sigma``."""
    R = float(arena.ramp_duration)
    if R > sim_duration:
        raise PlanError(f"ramp_duration {R:g} s is longer than the plan's {sim_duration:g} s of flight; "
                        f"lower ramp_duration in the arena file or plan more epochs")
    T = sim_duration + R

    def integral(u):                              # int_0^u rest_to_rest: 7 u^5 - 14 u^6 + 10 u^7 - 2.5 u^8
        u = np.clip(u, 0.0, 1.0)
        return 7 * u ** 5 - 14 * u ** 6 + 10 * u ** 7 - 2.5 * u ** 8

    def sigma(t):
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, T)
        if R == 0:
            return t
        return np.where(t < R, R * integral(t / R),
                        np.where(t > T - R, sim_duration - R * integral((T - t) / R), t - R / 2))

    return T, sigma


def unwarp(sigma, T: float, s: np.ndarray) -> np.ndarray:
    """Flown times at which ``sigma`` reaches the simulation times ``s``."""
    grid = np.linspace(0.0, T, int(T * 2000) + 2)
    return np.interp(s, sigma(grid), grid)


def piece_layout(arena: Arena, epochs: int, dt: float, trajectory_format: str = "poly4d") -> np.ndarray:
    """Durations (s, whole milliseconds) of the pieces covering ``epochs`` epochs
    of ``dt`` swarm time and the ramps: a boundary every ``epochs_per_piece``
    epochs of the swarm's clock (a shorter last piece where they do not divide),
    placed in flown time. A Poly4D plan that does not fit the trajectory memory
    is refused, naming the count it needs and the compressed format."""
    k = arena.epochs_per_piece
    n = -(-epochs // k)
    if trajectory_format == "poly4d" and n * PIECE_BYTES > TRAJECTORY_MEMORY:
        raise PlanError(
            f"the plan needs {n} Poly4D pieces ({epochs} epochs at {k} epochs per piece; {n * PIECE_BYTES} bytes) "
            f"but the Crazyflie trajectory memory holds {TRAJECTORY_MEMORY // PIECE_BYTES} "
            f"({TRAJECTORY_MEMORY} bytes); use trajectory_format: compressed (or auto) in the arena file, "
            f"plan at most {k * (TRAJECTORY_MEMORY // PIECE_BYTES)} epochs (--epochs) or raise epochs_per_piece")
    epoch_s = dt * arena.seconds_per_unit
    sim = epochs * epoch_s
    T, sigma = warp(arena, sim)
    bounds = np.minimum(np.arange(n + 1) * k * epoch_s, sim)
    flown = np.rint(unwarp(sigma, T, bounds) * 1000.0) / 1000.0
    flown[0], flown[-1] = 0.0, round(T * 1000.0) / 1000.0
    per = np.diff(flown)
    if np.any(per <= 0):
        raise PlanError(f"pieces of {k} epochs are shorter than a millisecond; raise epochs_per_piece")
    return per


def choose_format(arena: Arena, n_pieces: int) -> tuple[str, str]:
    """The trajectory format and why: Poly4D (float32, exact) when the pieces fit
    its 31, else the compressed format (millimetres, about 4x as many segments)."""
    cap = TRAJECTORY_MEMORY // PIECE_BYTES
    if arena.trajectory_format == "poly4d":
        return "poly4d", "trajectory_format: poly4d in the arena file"
    if arena.trajectory_format == "compressed":
        return "compressed", "trajectory_format: compressed in the arena file"
    if n_pieces <= cap:
        return "poly4d", f"{n_pieces} pieces fit the {cap} Poly4D pieces of the memory (float32, exact)"
    return "compressed", (f"{n_pieces} pieces do not fit the {cap} Poly4D pieces of the memory; the compressed "
                          f"format (millimetre Bezier points) holds them")


def initial_swarm_positions(arena: Arena, fleet: Fleet, scenario: Scenario) -> np.ndarray:
    """The drones' initial positions in swarm coordinates ``[N, 2]``, checked to lie
    in the swarm's box and to be at least the arena's separation apart."""
    p = fleet.initial_positions
    x = arena.to_swarm(p)
    lo, hi = np.array(scenario.space.low), np.array(scenario.space.high)
    bad = []
    for name, xi, pi in zip(fleet.names, x, p):
        if np.any(xi < lo) or np.any(xi > hi):
            bad.append(f"{name}: initial_position {list(pi)} maps to swarm {np.round(xi, 3).tolist()}, "
                       f"outside the box {list(lo)} .. {list(hi)}")
    for i in range(len(p)):
        for j in range(i + 1, len(p)):
            d = float(arena.ellipsoid_distance(p[i] - p[j]))
            if d < arena.separation.horizontal:
                bad.append(f"{fleet.names[i]}-{fleet.names[j]}: standing {np.linalg.norm(p[i] - p[j]):.3f} m "
                           f"apart, inside the separation ellipsoid (radii {arena.separation.horizontal:g} m "
                           f"horizontal, {arena.separation.vertical:g} m vertical)")
    if bad:
        raise PlanError("the fleet's initial positions do not fit the arena", bad)
    return x


def make_plan(scenario: Scenario, arena: Arena, fleet: Fleet, epochs: int | None = None,
              seed: int | None = None, closed_loop: bool | None = None, inserts: dict | None = None) -> Plan:
    """Simulate, fit and check; raises :class:`PlanError` with the full report when
    the simulation is unstable or any check fails (nothing is written).
    ``closed_loop`` (default: the arena's ``closed_loop.enabled``) flies the plan
    through the quadrotor model and adds its checks and the separation budget.
    ``inserts``: systems of your own on the diagram's wires (:func:`drake_mfc.diagram.builder.build_diagram`)."""
    import time

    from ...diagram.builder import build_diagram

    t0 = time.perf_counter()
    s = plan_scenario(scenario, arena, fleet, epochs)
    T, dt = s.horizon, s.avoidance.dt
    k = arena.epochs_per_piece
    fmt, why = choose_format(arena, -(-T // k))
    durations = piece_layout(arena, T, dt, fmt)
    x0 = initial_swarm_positions(arena, fleet, s)
    seed = s.seed if seed is None else int(seed)
    sd = build_diagram(s, log_substeps=True, inserts=inserts)
    ro = sd.simulate(seed, initial_positions=x0)
    if ro.max_step_ratio is not None and ro.max_step_ratio > s.avoidance.stable_fraction:
        raise PlanError(
            f"the simulation's collision avoidance is numerically unstable at c_rep = {s.avoidance.c_rep:g} "
            f"(max_speed {s.avoidance.max_speed:g}): an Euler substep moved a drone {ro.max_step:.4g} swarm units, "
            f"{ro.max_step_ratio:.3g} x min(range, its neighbour distance) (safe <= "
            f"{s.avoidance.stable_fraction:g}); lower c_rep or speed_margin")
    t1 = time.perf_counter()
    j = np.rint(ro.substep_times / s.avoidance.h).astype(int)
    keep = np.unique(j, return_index=False)
    last = {int(k): i for i, k in enumerate(j)}                # the last sample at each substep time
    order = [last[int(k)] for k in keep]
    sim_times = keep * s.avoidance.h * arena.seconds_per_unit
    flown_T, sigma = warp(arena, T * dt * arena.seconds_per_unit)
    times = unwarp(sigma, flown_T, sim_times)                  # when each simulated sample is flown
    pos = arena.to_arena(ro.substep_positions[order])          # [S, N, 3]
    run_closed_loop = arena.closed_loop.enabled if closed_loop is None else closed_loop

    t_sim = t1 - t0

    def fitted(ar: Arena) -> Plan:
        """The pieces fitted to the simulation with ``ar``'s continuity, and every check."""
        t_fit = time.perf_counter()
        polys, images = [], []
        N = len(fleet)
        # every drone's x and y share the times and pieces, so one solve fits them all (2N right-hand sides)
        cs = fit_piecewise(times, pos[:, :, :2].reshape(len(times), 2 * N), durations, smoothing=ar.fit_smoothing,
                           continuity=FIT_CONTINUITY[ar.fit_continuity])
        for i in range(N):
            full = np.zeros((len(durations), 4, NCOEF))
            full[:, :2] = cs[:, 2 * i:2 * i + 2]
            full[:, 2, 0] = ar.altitude
            poly, image = flown_pieces(PiecewisePoly(durations, full), fmt, fleet.names[i])
            polys.append(poly)
            images.append(image)
        t2 = time.perf_counter()
        plan = Plan(s, ar, fleet, seed, T, polys, times, pos, episode_return=ro.episode_return,
                    min_distance_swarm=ro.min_distance, max_step_ratio=ro.max_step_ratio, trajectory_format=fmt,
                    format_reason=why, images=images)
        plan.checks = check_plan(plan.polys, fleet.names, ar, times, pos, images=images, trajectory_format=fmt)
        t3 = time.perf_counter()
        plan.timings = {"simulation": t_sim, "fit": t2 - t_fit, "checks": t3 - t2}
        if run_closed_loop and plan.checks[0].ok:
            plan.closed = closed_loop_checks(plan.polys, plan.names, ar, fleet, plan.checks)
            plan.timings["closed-loop check"] = time.perf_counter() - t3
        plan.budget = separation_budget(plan.checks, plan.names, ar, fleet, plan.closed)
        plan.checks.append(plan.budget.check)
        return plan

    if arena.fit_continuity != "auto":
        plan = fitted(arena)
        plan.continuity_reason = f"continuous through {arena.fit_continuity} (the arena's fit_continuity)"
    else:                                          # jerk, unless only the acceleration-continuous fit passes
        plan = fitted(arena.merged({"fit_continuity": "jerk"}))
        plan.continuity_reason = "continuous through jerk"
        failed = [c.name for c in plan.checks if not c.ok]
        # only a failure the fit itself decides can pass with the other continuity (not separation, bounds, ...)
        fallback = (fitted(arena.merged({"fit_continuity": "acceleration"}))
                    if failed and set(failed) <= FIT_SENSITIVE else None)
        if fallback is not None and all(c.ok for c in fallback.checks):
            fallback.continuity_reason = (
                f"continuous through acceleration: the jerk-continuous pieces failed {', '.join(failed)}, "
                "these pass (the firmware's rate setpoint steps at the joints)")
            plan = fallback
        elif fallback is not None:
            plan.continuity_reason += " (through acceleration fails too)"
    failed = [c for c in plan.checks if not c.ok]
    if failed:
        err = PlanError(f"the plan failed {len(failed)} check(s); nothing was written",
                        [c.describe() for c in failed] + remedies(failed, arena, s.avoidance.c_rep))
        err.plan = plan                    # the refused plan, for reports of its margins (--json)
        raise err
    return plan


def plan_smallest_repulsion(scenario: Scenario, arena: Arena, fleet: Fleet, epochs: int | None = None,
                            closed_loop: bool | None = None, factor: float = 2.0, doublings: int = 8,
                            tolerance: float = 0.1, log=None) -> tuple[Plan, list[tuple[float, str]]]:
    """``--c-rep auto``: the plan at the smallest repulsion that closes the separation
    checks (pieces, flown paths, the budget). From the scenario's c_rep (at least the
    arena's ``c_rep_min``) it doubles while only separation fails, then bisects
    (geometrically) until the bracket is within ``tolerance`` of its top. Any
    other failure (bounds, speed, an unstable field, ...) ends the search: the
    plan is refused with that report, as is one where ``doublings`` doublings did
    not close it. Returns the plan and every (c_rep, outcome) tried."""
    tried: list[tuple[float, str]] = []
    last: list[PlanError] = []                  # the latest separation refusal, for the final report
    say = log or (lambda m: None)

    def attempt(c: float):
        try:
            p = make_plan(scenario.with_options(c_rep=c), arena, fleet, epochs, closed_loop=closed_loop)
        except PlanError as e:
            bad = getattr(e, "plan", None)
            failed = [ch.name for ch in bad.checks if not ch.ok] if bad is not None else []
            if failed and set(failed) <= set(_SEPARATION):
                last[:] = [e]
                tried.append((c, "separation fails"))
                say(f"  c_rep {c:.4g}: separation fails ({', '.join(failed)})")
                return None
            tried.append((c, "refused"))
            raise
        tried.append((c, "passes"))
        say(f"  c_rep {c:.4g}: every check passes")
        return p

    lo, c = None, max(scenario.avoidance.c_rep, arena.c_rep_min) or 1e-3       # 0 would not grow
    plan = attempt(c)
    for _ in range(doublings):
        if plan is not None:
            break
        lo, c = c, c * factor
        plan = attempt(c)
    if plan is None:
        raise PlanError(f"no repulsion up to c_rep {c:g} closes the separation checks; nothing was written",
                        [f"tried c_rep {v:.4g}: {what}" for v, what in tried] + last[0].report)
    while lo is not None and (c - lo) > tolerance * c:
        mid = math.sqrt(lo * c)
        p = attempt(mid)
        if p is None:
            lo = mid
        else:
            c, plan = mid, p
    return plan, tried


def _failed(e: PlanError) -> list[str]:
    bad = getattr(e, "plan", None)
    return [ch.name for ch in bad.checks if not ch.ok] if bad is not None else []


def plan_closing_separation(scenario: Scenario, arena: Arena, fleet: Fleet, epochs: int | None = None,
                            closed_loop: bool | None = None, margin: float = 0.005, most: int = 6,
                            log=None) -> tuple[Plan, list[tuple[float, str]]]:
    """The plan at the scenario's repulsion; where only its separation fails (the
    pieces, the flown paths or the budget), the plan at the repulsion that closes
    it, chosen in about two plans' time rather than a search of full plans: the
    closest approach the pieces plan grows smoothly with ``log c_rep``, so cheap
    plans (simulation, fit and the pieces' checks, no closed-loop flight) find the
    repulsion whose pieces keep the distance the budget needs (``separation.horizontal``
    + the first plan's tracking and start allowances + the gap between its pieces'
    and its flown closest approach + ``margin``) by the secant in ``log c_rep``, and
    one full plan checks it (again, with its own figures, if it falls short). A
    failure no repulsion fixes (bounds, speed, an unstable field, a fleet standing
    too close) is refused as the first plan was. Returns the plan and every
    ``(c_rep, outcome)`` tried."""
    say = log or (lambda m: None)
    tried: list[tuple[float, str]] = []
    c = max(scenario.avoidance.c_rep, arena.c_rep_min) or 1e-3

    def attempt(c: float, closed, refused: str):
        """The plan at repulsion ``c`` and None, or None and its refusal where only the separation
        fails; any other refusal is raised (``refused`` recorded)."""
        try:
            return make_plan(scenario.with_options(c_rep=c), arena, fleet, epochs, closed_loop=closed), None
        except PlanError as e:
            failed = _failed(e)
            if not failed or not set(failed) <= set(_SEPARATION):
                tried.append((c, refused))
                raise
            return None, e

    def full(c: float):
        p, e = attempt(c, closed_loop, "refused")
        tried.append((c, "passes" if e is None else "separation fails"))
        return p, e

    def pieces_closest(c: float) -> float:
        """The pieces' closest approach at repulsion ``c`` (a plan without the closed-loop flight)."""
        p, e = attempt(c, False, "refused (pieces only)")
        p = p if e is None else e.plan
        v = next(ch.value for ch in p.checks if ch.name == "separation")
        tried.append((c, f"pieces only: closest {v:.3f} m"))
        say(f"  c_rep {c:.4g}: the pieces pass {v:.3f} m apart at the closest")
        return v

    plan, err = full(c)
    rounds = 0
    while plan is None:
        rounds += 1
        b, checks = err.plan.budget, {ch.name: ch for ch in err.plan.checks}
        if b.planned_pair.endswith("standing"):
            raise err                              # the fleet's own spots are the closest: no repulsion helps
        here = checks["separation"].value
        gap = here - checks["flown_separation"].value if "flown_separation" in checks else 0.0
        need = b.required + max(b.tracking + b.start, gap) + margin
        say(f"  c_rep {c:.4g}: separation fails (the pieces pass {here:.3f} m apart at the closest, the budget "
            f"needs {need:.3f} m)")
        if rounds > 2:
            raise err
        pts = [(math.log(c), here)]
        x = math.log(c) + math.log(1.5)
        for _ in range(most):
            v = pieces_closest(math.exp(x))
            pts.append((x, v))
            if v >= need:
                break
            (x0, v0), (x1, v1) = pts[-2], pts[-1]
            slope = (v1 - v0) / (x1 - x0) if v1 > v0 and x1 != x0 else 0.0
            step = (need - v1) / slope * 1.1 if slope > 0 else math.log(2.0)
            x = x1 + min(max(step, 0.02), math.log(4.0))     # at most 4x a step, forward always
        else:
            raise PlanError(f"no repulsion up to c_rep {math.exp(x):.4g} keeps the pieces {need:.3f} m apart; "
                            "nothing was written", [f"tried c_rep {v:.4g}: {what}" for v, what in tried] + err.report)
        # a long last step overshoots where the closest approach rises late: back off between the
        # last repulsion that fell short and the one that passed (regula falsi, at most twice),
        # so the swarm is not pushed apart harder than the budget needs
        (xf, vf), (xp, vp) = pts[-2], pts[-1]
        for _ in range(2):
            if xp - xf < math.log(1.25) or vp <= vf:
                break
            xr = xf + (need - vf) / (vp - vf) * (xp - xf)
            xr = min(max(xr + 0.05 * (xp - xf), xf + 0.1 * (xp - xf)), xp - 0.1 * (xp - xf))
            vr = pieces_closest(math.exp(xr))
            if vr >= need:
                xp, vp = xr, vr
            else:
                xf, vf = xr, vr
        pts.append((xp, vp))
        c = math.exp(pts[-1][0])
        say(f"  c_rep {c:.4g}: the pieces keep {pts[-1][1]:.3f} m; the full plan at it")
        plan, err = full(c)
    return plan, tried


#: what a failed separation can be fixed with (check names: pieces, flown paths, the budget)
_SEPARATION = ("separation", "flown_separation", "separation_budget")


def _up(v: float, digits: int = 3) -> float:
    """``v`` rounded up at ``digits`` significant digits (a setting that then holds)."""
    if v <= 0 or not math.isfinite(v):
        return v
    q = 10 ** (math.floor(math.log10(v)) - digits + 1)
    return math.ceil(v / q - 1e-9) * q


def remedies(failed: list[Check], arena: Arena, c_rep: float | None = None) -> list[str]:
    """What to change for the failed checks that have a known fix (one line each), with
    by how much where a setting can say it."""
    out = []
    by = {c.name: c for c in failed}
    spu = arena.seconds_per_unit
    for name, power, limit_key in (("speed", 1, "v_max"), ("acceleration", 2, "a_max"), ("jerk", 3, "j_max")):
        if name in by:
            r = by[name].value / by[name].limit
            out.append(f"to pass {name}: slow the plan, seconds_per_unit from {spu:g} to {_up(spu * r ** (1 / power)):g} "
                       f"({name} scales as 1/time^{power}), or raise {limit_key} from {by[name].limit:g} to "
                       f"{_up(by[name].value):g} where the drones allow it")
    if "tracking" in by:
        c = by["tracking"]
        out.append(f"to pass tracking ({c.value:.4f} m against closed_loop.max_tracking_error {c.limit:g} m, over by "
                   f"{c.value - c.limit:.4f} m): smooth the pieces (fit_smoothing, now {arena.fit_smoothing:g}: "
                   f"try {_up(arena.fit_smoothing * 3):g}), slow the plan (seconds_per_unit from {spu:g} to "
                   f"{_up(spu * 1.15):g}), or allow closed_loop.max_tracking_error {_up(c.value):g} m (below "
                   f"flight.tracking_tolerance {arena.flight.tracking_tolerance:g} m; the separation budget counts "
                   "the tracking flown either way)")
    if "fit_error" in by:
        c = by["fit_error"]
        out.append(f"to pass fit_error: raise fit_tolerance from {c.limit:g} to {_up(c.value):g} m, or lower "
                   f"epochs_per_piece (now {arena.epochs_per_piece}: more, shorter pieces) where the memory allows")
    if "bounds" in by:
        c = by["bounds"]
        out.append(f"to pass bounds ({c.where} {c.value:.3f} m outside): widen bounds by {_up(c.value):g} m, or map "
                   f"the swarm onto less room (metres_per_unit from {arena.metres_per_unit:g})")
    if "separation_budget" in by and by["separation_budget"].value < by["separation_budget"].limit:
        c = by["separation_budget"]
        out.append(f"the separation budget is short by {c.limit - c.value:.3f} m: leave --c-rep out and 'drake-mfc "
                   f"plan' raises the repulsion itself until it closes, or stand the fleet that much further apart")
    if any(c.name in _SEPARATION for c in failed):
        rep = f"avoidance.c_rep, now {c_rep:g}" if c_rep is not None else "avoidance.c_rep"
        out.append(f"to keep the drones further apart: raise the plan's repulsion ({rep}; the arena's c_rep_min "
                   f"{arena.c_rep_min:g} is its floor; 'drake-mfc plan --c-rep auto' searches the smallest that works), stand the fleet further apart (the fleet's "
                   f"initial_position), fly fewer drones or a wider space, or, if your drones allow it, lower "
                   f"separation.horizontal (now {arena.separation.horizontal:g} m)")
    return out


def flown_pieces(poly: PiecewisePoly, fmt: str, name: str = "") -> tuple[PiecewisePoly, bytes]:
    """The pieces the drone flies and its trajectory-memory image in ``fmt``:
    Poly4D rounds every number to float32; the compressed format rounds the Bezier
    control points to millimetres and the firmware rebuilds float32 polynomials."""
    if fmt == "poly4d":
        p = poly.as_float32()
        return p, p.pack()
    from .compressed import CompressedError, decode, encode
    try:
        image = encode(poly)
    except CompressedError as e:
        raise PlanError(f"{name}: {e}") from None
    return decode(image), image


def closed_loop_checks(polys: list[PiecewisePoly], names: list[str], arena: Arena, fleet: Fleet,
                       checks: list[Check]):
    """Fly the pieces through the quadrotor model (:mod:`.closedloop`) from where
    the fleet stands and append its checks to ``checks``: tracking error,
    commanded motor speed, tilt, flown separation. Returns the flight."""
    from .closedloop import fly

    a = arena
    standing = np.array([fleet.robot(n).initial_position for n in names])
    cl = fly(polys, names, standing, a, rate=a.closed_loop.rate)
    t0 = cl.timeline["start"]                     # the checks' times: from the trajectory start, as the pieces'
    w = cl.worst("max_error")
    checks.append(Check("tracking", w["max_error"], a.closed_loop.max_tracking_error, w["name"],
                        w["max_error_t"] - t0, w["max_error"] <= a.closed_loop.max_tracking_error))
    m = cl.worst("peak_motor")
    frac = m["peak_motor"] / cl.limits["rotor_speed_max"]
    checks.append(Check("motors", frac, a.closed_loop.max_motor, m["name"], m["peak_motor_t"] - t0,
                        frac <= a.closed_loop.max_motor, unit="of top speed"))
    tl = cl.worst("peak_tilt")
    checks.append(Check("tilt", tl["peak_tilt"], a.closed_loop.max_tilt, tl["name"], tl["peak_tilt_t"] - t0,
                        tl["peak_tilt"] <= a.closed_loop.max_tilt, unit="deg"))
    checks.append(firmware_check(cl, a, polys, names, standing))
    if len(names) > 1:
        v, g, pair = closest_pair(a, cl.position, names)
        checks.append(Check("flown_separation", v, a.separation.horizontal, pair, float(cl.t[g]) - t0,
                            v >= a.separation.horizontal))
    return cl


def firmware_check(cl, arena: Arena, polys: list[PiecewisePoly], names: list[str], standing: np.ndarray) -> Check:
    """Fly the same flight through the firmware's own chain (:mod:`.firmware`:
    its jerk-to-rate feed-forward, Mellinger controller and power distribution),
    keep it as ``cl.firmware`` and check its largest uncapped motor command
    against ``closed_loop.max_motor_command`` of full scale."""
    from .firmware import UINT16_MAX, fly

    fw = cl.firmware = fly(polys, names, standing, arena)
    t0, lim = fw.timeline["start"], arena.closed_loop.max_motor_command
    w = fw.worst("peak_motor")
    frac = w["peak_motor"] / UINT16_MAX
    j = fw.worst("peak_motor_at_joints")
    at_joints = (f"; at the joints {j['peak_motor_at_joints']:.0f} ({j['name']}, t = "
                 f"{j['peak_motor_at_joints_t'] - t0:.2f} s)" if "peak_motor_at_joints" in j else "")
    sat = max(d["saturated_s"] for d in fw.per_drone)
    verdict = (f"margin {lim - frac:.4f}" if frac <= lim else
               f"violated by {frac - lim:.4f}; {sat * 1000:.0f} ms past full scale: fit pieces continuous "
               f"through jerk (the arena's fit_continuity) or slow the plan")
    return Check("firmware_motors", frac, lim, w["name"], w["peak_motor_t"] - t0, frac <= lim, unit="of full scale",
                 detail=f"firmware_motors: the firmware's controller commands {w['name']}'s motors up to "
                        f"{w['peak_motor']:.0f} of {UINT16_MAX} = {frac:.4f} at t = {w['peak_motor_t'] - t0:.2f} s"
                        f"{at_joints} (limit <= {lim:g} of full scale, {verdict})")


def closest_pair(arena: Arena, P: np.ndarray, names: list[str]) -> tuple[float, int, str]:
    """The smallest ellipsoid distance over samples ``P [G, N, 3]``: value (m), sample, pair."""
    from .pairs import closest_series

    d, i, j = closest_series(arena, P)
    g = int(np.argmin(d))
    return float(d[g]), g, f"{names[i[g]]}-{names[j[g]]}"


@dataclass
class Budget:
    """Planned closest approach, what tracking and the start can take away, and the requirement."""

    planned: float
    planned_pair: str
    tracking: float
    tracking_source: str
    start_spread: float
    start_speed: float
    start_source: str
    required: float

    @property
    def start(self) -> float:
        return self.start_spread * self.start_speed

    @property
    def remaining(self) -> float:
        return self.planned - self.tracking - self.start

    @property
    def ok(self) -> bool:
        return self.remaining >= self.required

    @property
    def check(self) -> Check:
        return Check("separation_budget", self.remaining, self.required, self.planned_pair, 0.0, self.ok,
                     detail=self.describe())

    def as_dict(self) -> dict:
        return {"planned_closest_m": self.planned, "pair": self.planned_pair, "tracking_m": self.tracking,
                "tracking_source": self.tracking_source, "start_spread_s": self.start_spread,
                "start_speed_m_s": self.start_speed, "start_m": self.start, "start_source": self.start_source,
                "remaining_m": self.remaining, "required_m": self.required, "ok": self.ok}

    def describe(self) -> str:
        return (f"separation budget: planned closest {self.planned:.3f} m ({self.planned_pair}) "
                f"- tracking {self.tracking:.3f} m ({self.tracking_source}) "
                f"- start {self.start:.3f} m ({self.start_spread * 1000:.0f} ms x {self.start_speed:.2f} m/s; "
                f"{self.start_source}) = {self.remaining:.3f} m "
                f"{'>=' if self.ok else '<'} required {self.required:g} m "
                f"({'margin' if self.ok else 'short by'} {abs(self.remaining - self.required):.3f} m)")


def separation_budget(checks: list[Check], names: list[str], arena: Arena, fleet: Fleet, closed=None) -> Budget:
    """Planned closest approach (the ``separation`` check of the pieces, or the
    standing fleet where closer; both on the ellipsoid) minus the two drones'
    tracking errors (the closed-loop check's worst, doubled; without the check,
    twice ``closed_loop.max_tracking_error``) minus what a late start moves a
    drone (the start spread the upload allows times the ``speed`` check's peak),
    against ``separation.horizontal``."""
    from ..lab.link import start_spread_allowance

    a = arena
    by = {c.name: c for c in checks}
    v, pair = math.inf, names[0]
    if "separation" in by:
        v, pair = by["separation"].value, by["separation"].where
        standing = np.array([fleet.robot(n).initial_position for n in names])
        sv, _, spair = closest_pair(a, standing[None], names)
        if sv < v:
            v, pair = sv, f"{spair} standing"
    if closed is not None:
        # the controller that will fly is the firmware's Mellinger (the plan's controller, set on board at
        # set-up): its flight's tracking counts, and the SE(3) check's where that is worse
        se3 = closed.worst("max_error")["max_error"]
        fw = closed.firmware.worst("max_error")["max_error"] if closed.firmware is not None else -math.inf
        track = 2 * max(se3, fw)
        tsrc = (f"2 x the worst of the closed-loop checks: the firmware's Mellinger {fw:.4f} m, SE(3) {se3:.4f} m"
                if closed.firmware is not None else "2 x the closed-loop check's worst")
    else:
        track = 2 * a.closed_loop.max_tracking_error
        tsrc = "2 x closed_loop.max_tracking_error: no closed-loop check"
    spread, ssrc = start_spread_allowance(fleet, names, a)
    return Budget(v, pair, track, tsrc, spread, by["speed"].value, ssrc, a.separation.horizontal)


def check_grid(duration: float, rate: float) -> np.ndarray:
    n = int(math.ceil(duration * rate))
    return np.linspace(0.0, duration, n + 1)


def check_plan(polys: list[PiecewisePoly], names: list[str], arena: Arena, times: np.ndarray | None = None,
               reference: np.ndarray | None = None, images: list[bytes] | None = None,
               trajectory_format: str = "poly4d") -> list[Check]:
    """Every check on the pieces as flown (evaluated at ``check_rate`` Hz): the
    memory image's size, fit error against ``reference [S, N, 3]`` at ``times``
    (when given), peak speed, acceleration and jerk, arena bounds and pairwise
    separation on the ellipsoid."""
    checks: list[Check] = []
    sizes = [len(im) for im in images] if images else [p.n_pieces * PIECE_BYTES for p in polys]
    k = int(np.argmax(sizes))
    checks.append(Check("memory", sizes[k], TRAJECTORY_MEMORY, names[k], 0.0, sizes[k] <= TRAJECTORY_MEMORY,
                        unit=f"bytes ({trajectory_format}, {polys[k].n_pieces} pieces)"))
    dur = max(p.duration for p in polys)
    tg = check_grid(dur, arena.check_rate)
    P = np.stack([p.evaluate(tg)[:, :3] for p in polys], axis=1)          # [G, N, 3]

    def norms(k):
        return np.stack([np.linalg.norm(p.evaluate(tg, k)[:, :3], axis=1) for p in polys], axis=1)

    def worst(name, arr, limit, unit):
        g, i = np.unravel_index(int(np.argmax(arr)), arr.shape)
        v = float(arr[g, i])
        checks.append(Check(name, v, limit, names[i], float(tg[g]), v <= limit, unit))

    if reference is not None:
        F = np.stack([np.linalg.norm(p.evaluate(times)[:, :3] - reference[:, i], axis=1)
                      for i, p in enumerate(polys)], axis=1)
        g, i = np.unravel_index(int(np.argmax(F)), F.shape)
        checks.append(Check("fit_error", float(F[g, i]), arena.fit_tolerance, names[i], float(times[g]),
                            float(F[g, i]) <= arena.fit_tolerance))
    worst("speed", norms(1), arena.v_max, "m/s")
    worst("acceleration", norms(2), arena.a_max, "m/s^2")
    worst("jerk", norms(3), arena.j_max, "m/s^3")
    lo, hi = np.array(arena.bounds.low), np.array(arena.bounds.high)
    out = np.maximum(lo - P, P - hi).max(axis=2)                          # > 0 outside
    g, i = np.unravel_index(int(np.argmax(out)), out.shape)
    checks.append(Check("bounds", float(out[g, i]), 0.0, names[i], float(tg[g]), float(out[g, i]) <= 0,
                        unit="m outside"))
    if len(polys) > 1:
        v, g, pair = closest_pair(arena, P, names)
        checks.append(Check("separation", v, arena.separation.horizontal, pair, float(tg[g]),
                            v >= arena.separation.horizontal))
    return checks


def separation_series(polys: list[PiecewisePoly], rate: float, arena: Arena) -> tuple[np.ndarray, np.ndarray]:
    """Times and the closest pair's ellipsoid distance (m) at each ``[G]`` (for the figure)."""
    tg = check_grid(max(p.duration for p in polys), rate)
    P = np.stack([p.evaluate(tg)[:, :3] for p in polys], axis=1)
    N = P.shape[1]
    if N < 2:
        return tg, np.full(len(tg), np.inf)
    from .pairs import closest_series

    return tg, closest_series(arena, P)[0]
