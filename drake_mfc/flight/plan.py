"""Flight plans: the Drake diagram flown open loop from where the drones stand,
fitted with Poly4D pieces, checked, and written as MCAP (DESIGN "Flight").

    from drake_mfc.flight import Arena, Fleet, make_plan, write_plan

    plan = make_plan(Scenario.load("diagrams/moving_gaussian_flight.yaml"),
                     Arena.load("flight/arena.yaml"), Fleet.load("flight/crazyflies.yaml"))
    print(plan.margins)                 # closest approach, peak speed and acceleration, fit error
    write_plan(plan, "flight/plans/plan.mcap")

The diagram runs with one agent per enabled drone, open-loop control, the
potential field with the arena's speed limit, and the drones' initial
positions (mapped into swarm coordinates) as its initial state. Positions are
logged after every Euler substep and fitted per drone with pieces of
``epochs_per_piece`` epochs that join continuously in position, velocity and
acceleration, start and end at rest, and start exactly where the drone
hovers after take-off. The pieces the drone will fly (float32) are checked at
``check_rate`` Hz or finer before anything is written.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import PlanError
from ..scenario import Scenario
from .config import PIECE_BYTES, TRAJECTORY_MEMORY, Arena, Fleet
from .poly import NCOEF, PiecewisePoly, fit_piecewise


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

    def describe(self) -> str:
        if self.name == "bounds":
            state = (f"{-self.value:.4f} m inside" if self.ok else f"{self.value:.4f} m outside")
            return f"bounds: closest to the arena's bounds: {self.where} {state} at t = {self.when:.2f} s"
        if self.name == "pieces":
            return (f"pieces: {self.where} needs {self.value:.0f} (the trajectory memory holds {self.limit:.0f})")
        rel = "<=" if self.name != "separation" else ">="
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
    def margins(self) -> dict:
        """The checks' worst values (closest approach, peak speed and acceleration,
        worst fit error, bounds, pieces per drone) as plain data."""
        out = {c.name: {"value": c.value, "limit": c.limit, "where": c.where, "t": c.when, "ok": c.ok}
               for c in self.checks}
        out["pieces_per_drone"] = self.polys[0].n_pieces
        out["duration_s"] = self.duration
        return out


def plan_scenario(scenario: Scenario, arena: Arena, fleet: Fleet, epochs: int | None = None) -> Scenario:
    """The scenario the plan simulates: one agent per drone, open loop, avoidance
    on with the arena's speed limit (or the scenario's, if lower)."""
    av = scenario.avoidance
    limit = arena.swarm_speed_limit if av.max_speed is None else min(av.max_speed, arena.swarm_speed_limit)
    s = scenario.replace(agents=len(fleet), control="open_loop", avoidance_enabled=True,
                         avoidance=dataclasses.replace(av, max_speed=limit))
    if epochs is not None:
        s = s.replace(steps=int(epochs))
    return s


def piece_layout(arena: Arena, epochs: int, dt: float) -> np.ndarray:
    """Durations (s) of the pieces covering ``epochs`` epochs; refuses a plan whose
    pieces do not fit the trajectory memory, naming the count it needs."""
    k = arena.epochs_per_piece
    n = -(-epochs // k)
    if n * PIECE_BYTES > TRAJECTORY_MEMORY:
        raise PlanError(
            f"the plan needs {n} Poly4D pieces ({epochs} epochs at {k} epochs per piece; {n * PIECE_BYTES} bytes) "
            f"but the Crazyflie trajectory memory holds {TRAJECTORY_MEMORY // PIECE_BYTES} "
            f"({TRAJECTORY_MEMORY} bytes); plan at most {k * (TRAJECTORY_MEMORY // PIECE_BYTES)} epochs (--epochs) "
            f"or raise epochs_per_piece in the arena file")
    per = np.full(n, k * dt * arena.seconds_per_unit)
    per[-1] = (epochs - k * (n - 1)) * dt * arena.seconds_per_unit
    return per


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
            d = float(np.linalg.norm(p[i, :2] - p[j, :2]))
            if d < arena.min_separation:
                bad.append(f"{fleet.names[i]}-{fleet.names[j]}: standing {d:.3f} m apart, closer than "
                           f"min_separation {arena.min_separation:g} m")
    if bad:
        raise PlanError("the fleet's initial positions do not fit the arena", bad)
    return x


def make_plan(scenario: Scenario, arena: Arena, fleet: Fleet, epochs: int | None = None,
              seed: int | None = None) -> Plan:
    """Simulate, fit and check; raises :class:`PlanError` with the full report when
    the simulation is unstable or any check fails (nothing is written)."""
    import time

    from ..diagram import build_diagram

    t0 = time.perf_counter()
    s = plan_scenario(scenario, arena, fleet, epochs)
    T, dt = s.horizon, s.avoidance.dt
    durations = piece_layout(arena, T, dt)
    x0 = initial_swarm_positions(arena, fleet, s)
    seed = s.seed if seed is None else int(seed)
    sd = build_diagram(s, log_substeps=True)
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
    times = keep * s.avoidance.h * arena.seconds_per_unit
    pos = arena.to_arena(ro.substep_positions[order])          # [S, N, 3]
    polys = []
    for i in range(len(fleet)):
        c = fit_piecewise(times, pos[:, i, :2], durations, smoothing=arena.fit_smoothing)
        full = np.zeros((len(durations), 4, NCOEF))
        full[:, :2] = c
        full[:, 2, 0] = arena.altitude
        polys.append(PiecewisePoly(durations, full).as_float32())
    t2 = time.perf_counter()
    plan = Plan(s, arena, fleet, seed, T, polys, times, pos, episode_return=ro.episode_return,
                min_distance_swarm=ro.min_distance, max_step_ratio=ro.max_step_ratio)
    plan.checks = check_plan(plan.polys, fleet.names, arena, times, pos)
    plan.timings = {"simulation": t1 - t0, "fit": t2 - t1, "checks": time.perf_counter() - t2}
    failed = [c for c in plan.checks if not c.ok]
    if failed:
        raise PlanError(f"the plan failed {len(failed)} check(s); nothing was written",
                        [c.describe() for c in failed])
    return plan


def check_grid(duration: float, rate: float) -> np.ndarray:
    n = int(math.ceil(duration * rate))
    return np.linspace(0.0, duration, n + 1)


def check_plan(polys: list[PiecewisePoly], names: list[str], arena: Arena, times: np.ndarray | None = None,
               reference: np.ndarray | None = None) -> list[Check]:
    """Every check on the pieces as flown (evaluated at ``check_rate`` Hz): fit error
    against ``reference [S, N, 3]`` at ``times`` (when given), peak speed and
    acceleration, arena bounds, pairwise separation, and the memory size."""
    checks: list[Check] = []
    n_pieces = max(p.n_pieces for p in polys)
    worst_p = names[int(np.argmax([p.n_pieces for p in polys]))]
    checks.append(Check("pieces", n_pieces, TRAJECTORY_MEMORY // PIECE_BYTES, worst_p, 0.0,
                        n_pieces * PIECE_BYTES <= TRAJECTORY_MEMORY, unit="pieces"))
    dur = max(p.duration for p in polys)
    tg = check_grid(dur, arena.check_rate)
    P = np.stack([p.evaluate(tg)[:, :3] for p in polys], axis=1)          # [G, N, 3]
    V = np.stack([np.linalg.norm(p.evaluate(tg, 1)[:, :3], axis=1) for p in polys], axis=1)
    A = np.stack([np.linalg.norm(p.evaluate(tg, 2)[:, :3], axis=1) for p in polys], axis=1)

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
    worst("speed", V, arena.v_max, "m/s")
    worst("acceleration", A, arena.a_max, "m/s^2")
    lo, hi = np.array(arena.bounds_low), np.array(arena.bounds_high)
    out = np.maximum(lo - P, P - hi).max(axis=2)                          # > 0 outside
    g, i = np.unravel_index(int(np.argmax(out)), out.shape)
    checks.append(Check("bounds", float(out[g, i]), 0.0, names[i], float(tg[g]), float(out[g, i]) <= 0,
                        unit="m outside"))
    N = len(polys)
    if N > 1:
        iu, ju = np.triu_indices(N, 1)
        d = np.linalg.norm(P[:, iu] - P[:, ju], axis=2)                   # [G, pairs]
        g, k = np.unravel_index(int(np.argmin(d)), d.shape)
        v = float(d[g, k])
        checks.append(Check("separation", v, arena.min_separation, f"{names[iu[k]]}-{names[ju[k]]}",
                            float(tg[g]), v >= arena.min_separation))
    return checks


def separation_series(polys: list[PiecewisePoly], rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Times and the closest pair distance at each ``[G]`` (for the figure)."""
    tg = check_grid(max(p.duration for p in polys), rate)
    P = np.stack([p.evaluate(tg)[:, :3] for p in polys], axis=1)
    N = P.shape[1]
    if N < 2:
        return tg, np.full(len(tg), np.inf)
    iu, ju = np.triu_indices(N, 1)
    return tg, np.linalg.norm(P[:, iu] - P[:, ju], axis=2).min(axis=1)
