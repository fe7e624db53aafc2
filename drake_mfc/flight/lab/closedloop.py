"""Closed loop: the scenario's Drake diagram flown on the fleet's clock, the fleet in the swarm
plant's place (docs/flight.md, "Closed loop").

The diagram is :func:`drake_mfc.diagram.builder.build_diagram`'s, with :class:`FleetPlant` given as its
plant: the policy controller, the zero-order hold, the task source, the reward meter and the
potential field are the simulation's own systems. Each command round (``COMMAND_PERIOD_S`` of
flight)::

    round m at swarm time m P:  m P - lead   FleetPlant: latch every drone's estimate (swarm units)
                                m P          policy controller: decide the epoch's targets (epochs only)
                                m P + 0.005  zero-order hold samples them
                                m P + 0.01   FleetPlant: the potential field's velocities at the
                                             latched positions -> each drone's go_to target -> checked
                                             (:class:`Commander`) -> sent

The command path is the firmware's high-level ``go_to`` (one packet a drone a round): its
7th-order piece from the drone's current setpoint (:mod:`..planner`), so the host knows the
path every drone will fly from a command before it sends it. A command whose path leaves the
arena's bounds, breaks its speed or acceleration limits, or comes inside another drone's
separation ellipsoid (against that drone's newest accepted path) is not sent: the drone flies
on its last accepted piece, which ends at rest on a target that was checked (it holds), and the
refusal is logged.

The flight around it is the open-loop flight's (:mod:`.fly`): arm, take off together, watched
(lost links, stale poses, supervisor, tracking against the setpoint the host predicts), land
everyone on a fault or Ctrl-C, observe the landing, disarm.
"""
from __future__ import annotations

import functools
import json
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, LeafSystem

from ...scenario import Scenario
from ...core.errors import ConfigError
from ...diagram.systems._common import PLANT_OFFSET
from ..config import Arena, Fleet
from ..formats.planfile import PlanFile
from ..planner import PP_SIZE, go_to_piece
from ..planning.firmware import controller_record
from ..planning.poly import PiecewisePoly
from ..timeline import LANDING_SETTLE
from .phases import (HOST_STALL_S, STATUS_S, Flight, FlightLog, _Fault, abort, arm, fault_of, finish, host_stall, land,
                  names_text, note_clocks, silent_neighbours, start_recording, status_lines, take_off, watch)
from .radio import Backend, DroneLink

#: seconds of flight between command rounds (5 an epoch at the default 1-s epoch)
COMMAND_PERIOD_S = 0.2
#: seconds each go_to piece lasts (it is replaced every round; where the host stops, the drone
#: comes to rest on the last target within this). Shorter answers the field sooner, longer
#: accelerates less: 0.5 s with a 0.25-s lead flew the moving Gaussian 2.0 below the diagram at
#: N = 10 where 0.8 s with 0.4 s did 3.9, and formation 0.6 above it (0.5 below); 0.3 s fell
#: 9 behind (three flights each, benchmarks/closed_loop.py's twin)
GO_TO_DURATION_S = 0.5
#: seconds each linear go_to piece lasts (it is replaced every round; where the host stops or is late,
#: the drone holds at its end): a round and a half, so its checked path (the field's velocity for this
#: long) stays as short as the smooth piece's (a 0.5-s piece checked twice as long a path at 100 drones
#: and refused 1,689 of 12,000 commands where the smooth one refused 44)
LINEAR_DURATION_S = 0.3
#: the go_to target: where the potential field carries the drone in this fraction of the piece
#: (with the piece's own blend the drone then flies the field's velocity)
TARGET_LEAD = 0.5
#: swarm time before each round at which the drones' estimates are latched
MEASURE_LEAD = 0.002
#: the prediction's sampling rate (Hz) for the command checks
CHECK_RATE = 50.0
#: a round that starts this late (s) is reported late (and never silently stretched)
LATE_S = 0.05


def _paths(coeffs: np.ndarray, t0: np.ndarray, dur: np.ndarray, times: np.ndarray, derivative: int = 0):
    """Each drone's piece ``coeffs [N, 3, 8]`` (started at ``t0 [N]``, lasting ``dur [N]``) at
    ``times [K]``: ``[N, K, 3]``, as the firmware evaluates it (after the end: at rest)."""
    tau = times[None, :] - t0[:, None]
    after = tau > dur[:, None]
    tau = np.clip(tau, 0.0, dur[:, None])
    c = coeffs
    for _ in range(derivative):                 # d/dt sum c_k t^k = sum (j + 1) c_(j+1) t^j
        c = c[..., 1:] * np.arange(1, c.shape[-1], dtype=float)
    P = tau[..., None] ** np.arange(c.shape[-1])
    out = np.einsum("ndk,ntk->ntd", c, P)
    if derivative:
        out[after] = 0.0
    return out


def _shifted(c: np.ndarray, s: float) -> np.ndarray:
    """Coefficients ``[..., 8]`` of ``p(t + s)`` (the binomial expansion)."""
    from math import comb

    out = np.zeros_like(c)
    for k in range(c.shape[-1]):
        for j in range(k + 1):
            out[..., j] += c[..., k] * comb(k, j) * s ** (k - j)
    return out


@dataclass
class Commander:
    """Every drone's setpoint as its firmware holds it (its last accepted go_to piece, from the
    host's clock time it was sent) and the check of each new command against the others."""

    names: list[str]
    arena: Arena
    start: np.ndarray                     # [N, 3] where each hovers when the loop begins (m)
    t_begin: float
    #: refused commands: ``{"t": s from the loop's start, "drone": name, "why": ...}``
    refused: list = field(default_factory=list)
    sent: int = 0

    def __post_init__(self):
        N = len(self.names)
        self.coeffs = np.zeros((N, 3, PP_SIZE))
        self.coeffs[:, :, 0] = self.start
        self.t0 = np.full(N, float(self.t_begin))
        self.dur = np.zeros(N)
        #: every drone's accepted pieces in order: (sent at, duration, coefficients [3, 8]), and when each was sent
        self.pieces = [[(self.t0[i], 0.0, self.coeffs[i].copy())] for i in range(N)]
        self._sent_at = [[self.t0[i]] for i in range(N)]
        #: the last propose's refusals, recorded or not: drone index -> why
        self.last_refused: dict[int, str] = {}

    def as_polys(self, t_start: float, t_end: float) -> dict[str, PiecewisePoly]:
        """Each drone's setpoint from ``t_start`` to ``t_end`` (host times) as the pieces it flew:
        every accepted go_to piece up to the next one's sending (a hold where it ended before),
        times from ``t_start`` (the flown log's ``/<name>/path``)."""
        out = {}
        for i, n in enumerate(self.names):
            durs, coeffs = [], []
            hist = [h for h in self.pieces[i] if h[0] < t_end]
            for k, (t0, dur, c) in enumerate(hist):
                nxt = hist[k + 1][0] if k + 1 < len(hist) else t_end
                a, b = max(t0, t_start), nxt
                if b <= a:
                    continue
                # the piece from a (shifted to start there: re-expand in local time a - t0)
                shift = a - t0
                run = min(b, t0 + dur) - a
                if run > 1e-9:
                    durs.append(run)
                    coeffs.append(_shifted(c, shift))
                if b - max(a, t0 + dur) > 1e-9:                       # at rest on its target until the next
                    end = _paths(c[None], np.array([t0]), np.array([dur]), np.array([t0 + dur]))[0, 0]
                    hold = np.zeros((3, PP_SIZE))
                    hold[:, 0] = end
                    durs.append(b - max(a, t0 + dur))
                    coeffs.append(hold)
            full = np.zeros((len(durs), 4, PP_SIZE))
            if durs:
                full[:, :3] = np.asarray(coeffs)
            out[n] = PiecewisePoly(np.asarray(durs), full)
        return out

    def setpoints_of(self, i: int, times: np.ndarray) -> np.ndarray:
        """Drone ``i``'s setpoints ``[K, 3]`` at host times ``times``, each from the piece it flew then."""
        times = np.asarray(times, dtype=float)
        hist = self.pieces[i]
        k = np.clip(np.searchsorted(np.asarray(self._sent_at[i]), times, side="right") - 1, 0, len(hist) - 1)
        t0 = np.array([hist[j][0] for j in k])
        dur = np.array([hist[j][1] for j in k])
        c = np.stack([hist[j][2] for j in k])                           # [K, 3, 8]
        return self._each(c, t0, dur, times)

    @staticmethod
    def _each(c: np.ndarray, t0: np.ndarray, dur: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Piece ``c[k]`` (sent at ``t0[k]``, lasting ``dur[k]``) at ``times[k]``, for every k: ``[K, 3]``."""
        tau = np.clip(times - t0, 0.0, dur)
        return np.einsum("kdj,kj->kd", c, tau[:, None] ** np.arange(c.shape[-1]))

    def setpoint_of(self, i: int, t: float) -> np.ndarray:
        """Drone ``i``'s setpoint (m) at host time ``t``, past ones included: the piece it flew then."""
        if t >= self.t0[i]:                      # the piece it flies now: the watch's question, every 25 ms
            return _paths(self.coeffs[i][None], self.t0[i:i + 1], self.dur[i:i + 1], np.array([t]))[0, 0]
        return self.setpoints_of(i, np.array([t]))[0]

    def setpoint(self, t: float, derivative: int = 0) -> np.ndarray:
        """``[N, 3]``: every drone's setpoint (or its derivative) at host time ``t``."""
        return _paths(self.coeffs, self.t0, self.dur, np.array([t]), derivative)[:, 0]

    def propose(self, t: float, targets: np.ndarray, durations=None,
                which: np.ndarray | None = None, linear: np.ndarray | None = None,
                record: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Check go_to ``targets [N, 3]`` (m) sent at host time ``t``: each drone's path over the
        first of ``durations`` that keeps every limit and every pair apart (a gentler, longer
        piece where the first breaks a limit: it avoids rather than stops) is accepted; the
        rest are refused and logged (with ``record``). ``linear [N]``: those flown at constant
        velocity from their setpoint (the firmware's linear go_to), whose velocity may change by
        at most ``a_max`` x a round from the setpoint's. Returns which were accepted (only they
        are to be sent) and each one's duration."""
        N = len(self.names)
        durations = durations or (GO_TO_DURATION_S, 2 * GO_TO_DURATION_S)
        pending = np.ones(N, bool) if which is None else np.asarray(which, bool).copy()
        accepted, chosen, why = np.zeros(N, bool), np.zeros(N), {}
        for D in durations if pending.any() else ():          # nothing to check: no paths computed
            ok, w = self._check(t, targets, float(D), pending, linear=linear)
            accepted |= ok
            chosen[ok] = D
            pending &= ~ok
            why = {**why, **w}
            if not pending.any():
                break
        self.last_refused = {i: why[i] for i in np.flatnonzero(pending)}
        if record:
            for i in np.flatnonzero(pending):
                self.refused.append({"t": t - self.t_begin, "drone": self.names[i], "why": why[i]})
        self.sent += int(accepted.sum())
        return accepted, chosen

    def _near_pairs(self, P_new: np.ndarray, P_old: np.ndarray, req: float) -> tuple[np.ndarray, np.ndarray]:
        """The pairs whose paths (new or old, ``[N, K, 3]``) can come within ``req`` of each other:
        in the ellipsoid's scaled space, those whose bounding boxes over the horizon are closer
        than ``req`` (the others cannot meet, so their samples are not compared: at 100 drones
        about 8 neighbours a drone instead of 99)."""
        a = self.arena
        scale = a.separation.horizontal / np.asarray(a.radii, dtype=float)
        lo = np.minimum(P_new.min(axis=1), P_old.min(axis=1)) * scale
        hi = np.maximum(P_new.max(axis=1), P_old.max(axis=1)) * scale
        iu, ju = np.triu_indices(len(lo), 1)
        gap = np.maximum(0.0, np.maximum(lo[ju] - hi[iu], lo[iu] - hi[ju]))
        near = np.einsum("pd,pd->p", gap, gap) < req * req
        return iu[near], ju[near]

    def land(self, i: int, t: float, height: float, duration: float) -> tuple[float | None, str]:
        """Drone ``i`` told at host time ``t`` to land alone: the firmware's land piece (planner.c
        ``plan_land``: from its current goal, at rest, straight down to ``height``) over ``duration``,
        or twice or four times it where that breaks the speed or acceleration limits, checked against
        the others' accepted paths and committed. Returns (the duration that passed, "") or (None, why)."""
        N = len(self.names)
        which = np.zeros(N, bool)
        which[i] = True
        target = self.setpoint(t).copy()
        target[i, 2] = height
        why = {}
        for D in (duration, 2 * duration, 4 * duration):
            ok, why = self._check(t, target, float(D), which, from_rest=which)
            if ok[i]:
                return float(D), ""
        return None, why.get(i, "refused")

    def _check(self, t: float, targets: np.ndarray, duration: float, which: np.ndarray,
               from_rest: np.ndarray | None = None, linear: np.ndarray | None = None):
        """The drones of ``which`` whose new piece of ``duration`` passes, committed; why each other failed.
        ``from_rest`` ``[N]``: those whose piece starts at rest (a land), not from their goal's motion;
        ``linear`` ``[N]``: those whose piece is the linear go_to's."""
        a, N = self.arena, len(self.names)
        p, v, acc = (self.setpoint(t, d) for d in (0, 1, 2))
        if from_rest is not None:
            v, acc = np.where(from_rest[:, None], 0.0, v), np.where(from_rest[:, None], 0.0, acc)
        new, _ = go_to_piece(p, v, acc, targets, duration)
        jump = np.zeros(N)
        if linear is not None and np.any(linear):
            lin = np.asarray(linear, bool)
            straight, _ = go_to_piece(p, v, acc, targets, duration, linear=True)
            new = np.where(lin[:, None, None], straight, new)
            jump = np.where(lin, np.linalg.norm((targets - p) / duration - v, axis=1), 0.0)
        times = t + np.linspace(0.0, duration, max(2, int(math.ceil(duration * CHECK_RATE)) + 1))
        t0n, durn = np.full(N, t), np.full(N, duration)
        P_new = _paths(new, t0n, durn, times)
        P_old = _paths(self.coeffs, self.t0, self.dur, times)
        why: dict[int, str] = {}
        lo, hi = np.asarray(a.bounds.low), np.asarray(a.bounds.high)
        speed = np.linalg.norm(_paths(new, t0n, durn, times, 1), axis=-1).max(axis=1)
        accel = np.linalg.norm(_paths(new, t0n, durn, times, 2), axis=-1).max(axis=1)
        out = ((P_new < lo) | (P_new > hi)).any(axis=(1, 2))
        max_jump = a.a_max * COMMAND_PERIOD_S
        for i in np.flatnonzero(which & (out | (speed > a.v_max) | (accel > a.a_max) | (jump > max_jump))):
            if out[i]:
                why[i] = "its path leaves the arena's bounds"
            elif jump[i] > max_jump:
                why[i] = (f"its linear piece changes the velocity by {jump[i]:.2f} m/s at once (at most a_max x a "
                          f"round = {max_jump:.2f})")
            elif speed[i] > a.v_max:
                why[i] = f"its path's speed {speed[i]:.2f} m/s is over v_max {a.v_max:g}"
            else:
                why[i] = f"its path's acceleration {accel[i]:.2f} m/s^2 is over a_max {a.a_max:g}"
        ok = which.copy()
        ok[list(why)] = False
        req = a.separation.horizontal
        iu, ju = self._near_pairs(P_new, P_old, req)
        while ok.any() and len(iu):
            P = np.where(ok[:, None, None], P_new, P_old)
            d = a.ellipsoid_distance(P[iu] - P[ju]).min(axis=1)            # [pairs]
            bad = (d < req) & (ok[iu] | ok[ju])
            if not bad.any():
                break
            for i, j, dij in zip(iu[bad], ju[bad], d[bad]):
                for x, y in ((i, j), (j, i)):
                    if ok[x]:
                        ok[x] = False
                        why[x] = f"its path would come {dij:.3f} m from {self.names[y]}'s (separation {req:g} m)"
        self.coeffs[ok], self.t0[ok], self.dur[ok] = new[ok], t, duration
        for i in np.flatnonzero(ok):
            self.pieces[i].append((t, duration, new[i].copy()))
            self._sent_at[i].append(t)
        return ok, why


class FleetPlant(LeafSystem):
    """The fleet in the swarm plant's place: the same ports as
    :class:`drake_mfc.diagram.systems.SwarmPlant` with avoidance on (inputs ``velocities``,
    ``min_distance``, ``step_stats``; outputs ``positions``, ``histogram``).

    Its state is the drones' positions as last measured (swarm units), latched by
    ``measure() -> [N, D]`` at ``MEASURE_LEAD`` before every round of ``period`` (swarm
    time); at ``PLANT_OFFSET`` into each round it hands the potential field's velocities
    at those positions to ``command(t, positions [N, D], velocities [N, D])``. ``measure``
    and ``command`` are the lab's (:class:`ClosedLoop`) or a replay's."""

    def __init__(self, scenario: Scenario, period: float, measure, command, flying=None):
        LeafSystem.__init__(self)
        self.set_name("fleet_plant")
        self.scenario, self.space = scenario, scenario.space
        self.N, self.D = scenario.agents, scenario.space.dim
        self.period, self.measure, self.command = float(period), measure, command
        #: ``flying() -> [N] bool``: the drones still in the swarm, latched with the positions (None: all)
        self.flying = flying
        n = self.N * self.D
        self.avoidance = scenario.avoidance
        self._x = self.DeclareDiscreteState(n)
        self._fly = self.DeclareDiscreteState(np.ones(self.N))
        self._dmin = self.DeclareDiscreteState(1)
        self._vel = self.DeclareVectorInputPort("velocities", n)
        self._md = self.DeclareVectorInputPort("min_distance", 1)
        self.DeclareVectorInputPort("step_stats", 2)          # the builder wires it; a fleet has no substeps
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, self.period - MEASURE_LEAD, self._latch)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, PLANT_OFFSET, self._command)
        self.DeclareStateOutputPort("positions", self._x)
        self.DeclareVectorOutputPort("histogram", self.space.num_bins, self._histogram,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._x),
                                                            self.discrete_state_ticket(self._fly)})
        #: 1 for a drone still in the swarm, 0 for one that left (the policy controller's ``flying``)
        self.DeclareStateOutputPort("flying", self._fly)

    def set_positions(self, context, positions) -> None:
        context.SetDiscreteState(int(self._x), np.asarray(positions, dtype=np.float64).reshape(-1))
        context.SetDiscreteState(int(self._dmin), np.array([math.inf]))
        context.SetDiscreteState(int(self._fly), np.ones(self.N))

    def min_distance(self, context) -> float:
        return float(context.get_discrete_state(self._dmin).GetAtIndex(0))


    def _latch(self, context, discrete_state):
        x = np.asarray(self.measure(), dtype=np.float64).reshape(self.N, self.D)
        x = np.clip(x, np.asarray(self.space.low), np.asarray(self.space.high))      # the swarm's box X
        discrete_state.get_mutable_vector(int(self._x)).SetFromVector(x.reshape(-1))
        if self.flying is not None:
            discrete_state.get_mutable_vector(int(self._fly)).SetFromVector(
                np.asarray(self.flying(), dtype=float).reshape(self.N))

    def _command(self, context, discrete_state):
        x = context.get_discrete_state(self._x).value().reshape(self.N, self.D)
        v = self._vel.Eval(context).reshape(self.N, self.D)
        d = self._md.Eval(context)[0]
        dm = discrete_state.get_mutable_value(int(self._dmin))
        dm[0] = min(dm[0], d)
        self.command(context.get_time(), x.copy(), v.copy())

    def _histogram(self, context, output: BasicVector):
        import torch

        from ...env.swarm import flying_histogram

        x = torch.from_numpy(context.get_discrete_state(self._x).value().reshape(1, self.N, self.D).copy())
        fly = context.get_discrete_state(self._fly).value() > 0.5
        if fly.all():
            output.SetFromVector(self.space.histogram(x)[0].numpy())
            return
        h = flying_histogram(self.space.bin_index(x), torch.from_numpy(fly[None].copy()), self.space.num_bins)
        output.SetFromVector(h[0].numpy())


def hover_plan(fleet: Fleet, arena: Arena, duration: float, scenario: Scenario, seed: int) -> PlanFile:
    """The closed loop's "plan" for set-up, the checks against the fleet and the watch: each
    drone above its ``initial_position`` at the take-off height for ``duration`` s (where it
    holds if no command comes); nothing of it is written to the drones."""
    polys = {}
    for n in fleet.names:
        c = np.zeros((1, 4, 8))
        c[0, :3, 0] = [*fleet.robot(n).initial_position[:2], arena.takeoff.height]
        polys[n] = PiecewisePoly(np.array([duration]), c)
    meta = {"scenario_name": scenario.name or scenario.task, "seed": str(seed), "control": "closed_loop",
            "controller": json.dumps(controller_record())}
    return PlanFile(list(fleet.names), polys, meta, {})


@dataclass
class ClosedLoopRecord:
    """What the closed loop decided and measured (the flown log keeps it: :meth:`as_dict`)."""

    period: float                                  # swarm time between rounds
    seed: int
    initial: list = field(default_factory=list)    # [N, D] swarm positions when the loop began
    measured: list = field(default_factory=list)   # per round: [N, D] swarm positions latched
    latency: list = field(default_factory=list)    # per round: s from the latch to the last command out
    pose_age: list = field(default_factory=list)   # per round: s since the oldest pose used was measured
    #: per round, where its latency went: (the diagram: latch to the command event, with the decision at an
    #: epoch and the potential field; the commands' check; sending them), s
    parts: list = field(default_factory=list)
    late: list = field(default_factory=list)       # {"round", "s"}: rounds that started late
    accepted: list = field(default_factory=list)   # per round: commands sent
    flying: list = field(default_factory=list)     # per round: [N] 1 for a drone still in the swarm, 0 if it left
    linear: list = field(default_factory=list)     # per round: commands sent as the linear go_to (feed-forward)
    #: the mean-field observer's N0 the policy decided with (0: the histogram as measured)
    prior_agents: float = 0.0
    #: the drones that left and landed alone: {"t": s from the loop's start, "drone", "why", "flying": how many flew on}
    left: list = field(default_factory=list)
    positions: np.ndarray | None = None            # [T+1, N, D] at the epochs (the diagram's logger)
    moves: np.ndarray | None = None                # [T, N, D]
    rewards: np.ndarray | None = None              # [T]: the task's reward from the measured positions
    refused: list = field(default_factory=list)
    closest: float = math.inf                      # m, the closest pair of estimates seen (ellipsoid)
    #: per drone ``[K, 2]``: (s from the loop's start, distance of its estimate from its setpoint)
    tracking: dict = field(default_factory=dict)
    #: per drone, the setpoint it flew (the accepted go_to pieces), from the loop's start
    paths: dict = field(default_factory=dict)
    #: the scenario flown (its ``to_dict``: the fleet's N, the epochs, the arena's speed limit): what
    #: :func:`replay` decides with
    scenario: dict = field(default_factory=dict)

    @property
    def flown_return(self) -> float:
        return float(np.sum(self.rewards)) if self.rewards is not None else math.nan

    def latency_stats(self) -> dict:
        lat = np.asarray(self.latency) * 1000.0
        if not len(lat):
            return {}
        out = {"median_ms": float(np.median(lat)), "p99_ms": float(np.percentile(lat, 99)),
               "worst_ms": float(lat.max())}
        if self.parts:
            P = np.asarray(self.parts) * 1000.0
            for k, name in enumerate(("diagram", "check", "send")):
                out[f"{name}_median_ms"], out[f"{name}_worst_ms"] = float(np.median(P[:, k])), float(P[:, k].max())
        return out

    def as_dict(self) -> dict:
        return {"period_swarm": self.period, "seed": self.seed, "rounds": len(self.measured),
                "initial": np.round(np.asarray(self.initial), 6).tolist(),
                "measured": np.round(np.asarray(self.measured), 6).tolist(),
                "moves": None if self.moves is None else np.round(self.moves, 9).tolist(),
                "rewards": None if self.rewards is None else self.rewards.tolist(),
                "flown_return": self.flown_return, "latency": self.latency_stats(),
                "late": self.late, "refused": self.refused, "commands_sent": int(sum(self.accepted)),
                "linear_sent": int(sum(self.linear)), "prior_agents": self.prior_agents,
                "closest_m": self.closest, "scenario": self.scenario,
                **({"flying": self.flying, "left": self.left} if self.left else {})}


class ClosedLoop:
    """One closed-loop flight's loop: the diagram with :class:`FleetPlant`, paced by the
    backend's clock, its commands checked by a :class:`Commander`."""

    def __init__(self, f: Flight, scenario: Scenario, seed: int, feed_forward: bool = True):
        from ...diagram.builder import build_diagram
        from .radio import HL_GO_TO_2, HL_SINCE

        self.f, self.scenario, self.seed = f, scenario, int(seed)
        #: per drone: its commands lead with the field's velocity (the linear go_to, protocol 8 on)
        self.feed_forward = np.array([bool(feed_forward) and getattr(f.links[n], "protocol_version", 12)
                                      >= HL_SINCE[HL_GO_TO_2] for n in f.names], dtype=bool)
        self.arena = f.arena
        self.names = f.names
        spu = self.arena.seconds_per_unit
        self.spu = spu
        self.period = COMMAND_PERIOD_S / spu                       # swarm time a round
        dt = scenario.avoidance.dt
        if abs(dt / self.period - round(dt / self.period)) > 1e-9:
            self.period = dt / max(1, round(dt / self.period))     # whole rounds an epoch
        self.record = ClosedLoopRecord(self.period, self.seed, scenario=scenario.to_dict())
        #: the closest pair of the last latched estimates: (ellipsoid distance, one, the other)
        self.closest_pair: tuple[float, str, str] = (math.inf, "", "")
        #: the drones still in the swarm (a drone that must leave lands alone: :meth:`_leave`), the ones
        #: found to leave and not yet told, and when each that left is to be stopped (host time)
        self.flying = np.ones(len(self.names), bool)
        self.leaving: dict[str, str] = {}
        self._stop_at: dict[str, float] = {}
        self.plant = FleetPlant(scenario, self.period, self._measure, self._command, flying=lambda: self.flying.copy())
        self.sd = build_diagram(scenario, plant=self.plant)
        ctl = self.sd.systems.get("policy_controller")
        self.record.prior_agents = float(getattr(getattr(ctl, "controller", None), "prior_agents", 0.0))
        self.commander: Commander | None = None
        self._t_latch = 0.0
        self.t_loop_end: float | None = None

    def warm(self, positions: np.ndarray) -> float:
        """One epoch of the same scenario's diagram, on the ground, fed ``positions`` (swarm units)
        and sending nothing: the compiled kernels and the policy warm before take-off, not in
        the loop's first rounds (there they cost 0.3-0.5 s). Returns its seconds."""
        from ...diagram.builder import build_diagram

        t0 = time.perf_counter()
        s = self.scenario.replace(steps=1)
        plant = FleetPlant(s, self.period, lambda: positions, lambda *a: None)
        sim, _ = _started(build_diagram(s, plant=plant), self.seed, positions)
        sim.AdvanceTo(s.avoidance.dt)
        Commander(self.names, self.arena, self.arena.to_arena(positions), 0.0).propose(
            0.0, self.arena.to_arena(positions))
        return time.perf_counter() - t0

    # -- the plant's two ends --------------------------------------------------------
    def estimates(self) -> tuple[np.ndarray, float]:
        """Every drone's latest estimate ``[N, 3]`` (m) and the oldest one's host time."""
        out, oldest = [], math.inf
        for n in self.names:
            tel = self.f.links[n].telemetry["pose"]
            s = tel.get()
            out.append([s["stateEstimate.x"], s["stateEstimate.y"], s["stateEstimate.z"]])
            oldest = min(oldest, tel.t_latest)
        return np.asarray(out, dtype=float), oldest

    def _measure(self) -> np.ndarray:
        p, oldest = self.estimates()
        self._t_latch = self.f.clock.monotonic()
        x = self.arena.to_swarm(p)
        self.record.measured.append(x.copy())
        self.record.flying.append(self.flying.astype(int).tolist())
        self.record.pose_age.append(self._t_latch - oldest)
        if len(p) > 1:
            iu, ju = np.triu_indices(len(p), 1)
            d = self.arena.ellipsoid_distance(p[iu] - p[ju])
            k = int(np.argmin(d))
            self.record.closest = min(self.record.closest, float(d[k]))
            self.closest_pair = (float(d[k]), self.names[iu[k]], self.names[ju[k]])
        return x

    def _command(self, t_swarm: float, x: np.ndarray, v: np.ndarray) -> None:
        """The round's commands: with :attr:`feed_forward`, a linear go_to from each drone's setpoint at
        the potential field's velocity at its latched position for :data:`LINEAR_DURATION_S` (what the
        diagram's plant flies from the latched positions: the setpoint moves with the field at once, not
        through a piece that starts where the last one left it and ends at rest); a drone more than
        the tracking tolerance off its setpoint (a gust) is re-aimed from where it is; where that is refused (a change of velocity over a_max x a round,
        a bound, a pair) and for firmware without the linear go_to (protocol < 8), the smooth go_to to
        where the field carries the drone in ``TARGET_LEAD`` of the piece."""
        a, sp, N = self.arena, self.scenario.space, len(self.names)
        lo, hi = np.asarray(sp.low), np.asarray(sp.high)
        lead = TARGET_LEAD * GO_TO_DURATION_S / self.spu             # swarm time the target looks ahead
        smooth = a.to_arena(np.clip(x + v * lead, lo, hi))
        now = self.f.clock.monotonic()
        linear = np.zeros(N, bool)
        targets, duration = smooth.copy(), np.zeros(N)
        if self.feed_forward.any():
            vel = np.zeros((N, 3))
            vel[:, :2] = v * (a.metres_per_unit / self.spu)          # swarm units per swarm time -> m/s
            box = a.to_arena(np.stack((lo, hi)))
            # from the setpoint the drone tracks (its controller takes up a lag of a few millimetres,
            # or a weak motor's, as in the open loop); a drone off it by more than the tolerance (a gust)
            # is re-aimed from where it is
            base = self.commander.setpoint(now)
            off = np.array([n in getattr(self.f, "straying", {}) for n in self.names], dtype=bool)
            base[off] = a.to_arena(x)[off]
            base[:, 2] = a.altitude
            # the setpoint's velocity changes by at most a_max x a round (the check's limit, with a margin):
            # where the field swings faster (a dense swarm's repulsion) the setpoint follows it at a_max
            # instead of the command falling back to a smooth piece that brakes from its motion
            now_v = self.commander.setpoint(now, 1)
            step = vel - now_v
            room = 0.95 * a.a_max * COMMAND_PERIOD_S
            norm = np.linalg.norm(step, axis=1, keepdims=True)
            vel = now_v + step * np.minimum(1.0, room / np.maximum(norm, 1e-12))
            straight = base + vel * LINEAR_DURATION_S
            straight[:, :2] = np.clip(straight[:, :2], box[:, :2].min(axis=0), box[:, :2].max(axis=0))
            linear, duration = self.commander.propose(now, straight, durations=(LINEAR_DURATION_S,),
                                                      which=self.flying & self.feed_forward, linear=self.feed_forward,
                                                      record=False)
            targets[linear] = straight[linear]
        ok_smooth, d_smooth = self.commander.propose(now, smooth, which=self.flying & ~linear)
        ok = linear | ok_smooth
        duration = np.where(ok_smooth, d_smooth, duration)
        checked = self.f.clock.monotonic()
        for i, n in enumerate(self.names):
            if ok[i]:
                self.f.links[n].go_to(targets[i], duration[i], linear=bool(linear[i]))
        done = self.f.clock.monotonic()
        self.record.accepted.append(int(ok.sum()))
        self.record.linear.append(int(linear.sum()))
        self.record.latency.append(done - self._t_latch)
        self.record.parts.append((now - self._t_latch, checked - now, done - checked))

    def _leave(self, n: str, why: str) -> None:
        """Drone ``n`` must leave (its battery): it lands alone on the firmware's land piece, checked
        against the others' paths first (the others' next commands are checked against it), and is
        stopped once down; the loop decides from the histogram of those still flying from the next
        round on. Everyone lands where the fleet would fall below ``flight.fleet_minimum`` or the
        descent is refused."""
        f, a, N = self.f, self.arena, len(self.names)
        i = self.names.index(n)
        stay = int(self.flying.sum()) - 1
        need = math.ceil(a.flight.fleet_minimum * N - 1e-9)
        if stay < need:
            raise _Fault({n: f"{why}: it must land, and {stay} of {N} would fly on, below flight.fleet_minimum "
                             f"{a.flight.fleet_minimum:g} ({need} drones): everyone lands"})
        now = f.clock.monotonic()
        duration, refused = self.commander.land(i, now, a.landing.height, a.landing.duration)
        if duration is None:
            raise _Fault({n: f"{why}: it must land, and its descent was refused ({refused}): everyone lands"})
        f.links[n].land(a.landing.height, duration)
        self.flying[i] = False
        f.fl.left[n] = why
        self.record.left.append({"t": now - self.commander.t_begin, "drone": n, "why": why, "flying": stay})
        self._stop_at[n] = now + duration + LANDING_SETTLE
        f.log(f"closed loop: {n} leaves the swarm ({why}): it lands alone, its descent checked against the others; "
              f"the loop flies on with {stay} of {N}")

    # -- the loop --------------------------------------------------------------------
    def run(self) -> None:
        """Round 0 at once (epoch 0 decided from where the drones hover), then each round's
        latch at its time on the clock, watched while it waits; the last latch is x_T."""
        f, sd, s = self.f, self.sd, self.scenario
        T, dt, P = s.horizon, s.avoidance.dt, self.period
        rounds = full = int(round(T * dt / P))
        p0, _ = self.estimates()
        self.commander = Commander(self.names, self.arena, np.array([f.polys[n].at(0.0)[:3] for n in self.names]),
                                   f.clock.monotonic())
        self.record.initial = self.arena.to_swarm(p0)
        sim, ctx = _started(sd, self.seed, self.record.initial)
        if f.fl.rehearsal is not None:              # the rehearsal lands by its window (the preflight timeout)
            rounds = min(rounds, int(f.fl.rehearsal["trajectory_s"] / (P * self.spu)))
        for n in self.names:                        # the status lines judge the loop's samples only
            tel = f.links[n].telemetry["pose"]
            with tel.lock:
                f.status_from[n] = len(tel.history)
        self._t_latch = t_wall0 = f.clock.monotonic()
        t_status = t_wall0 + STATUS_S
        for m in range(rounds + 1):
            if m:
                self._wait_until(t_wall0 + (m * P - MEASURE_LEAD) * self.spu, m)
            sim.AdvanceTo(m * P + PLANT_OFFSET + 1e-9 if m < rounds else (T * dt if rounds == full else rounds * P))
            if f.clock.monotonic() >= t_status:          # after the round's commands: in its slack
                note_clocks(f)
                for line in status_lines(f, "closed loop"):
                    f.log(line)
                t_status += STATUS_S
        self.t_loop_end = f.clock.monotonic()
        self.record.positions, self.record.moves, self.record.rewards = _rollout(sd, ctx, s)
        self.record.refused = list(self.commander.refused)
        # where each comes to rest: the end of its last piece (a linear one runs on to its target)
        rest = f.clock.monotonic() + 2 * GO_TO_DURATION_S
        f.end = {n: self.commander.setpoint(rest)[i] for i, n in enumerate(self.names)}

    def _wait_until(self, due: float, m: int) -> None:
        """Until host time ``due``, checking every drone meanwhile; a round that starts late is
        reported (a host stall past :data:`.fly.HOST_STALL_S` as such), never stretched."""
        f = self.f
        while True:
            faults = {n: why for n in self.names if (why := fault_of(f, n, "closed loop"))}
            if faults:
                raise _Fault({**faults, **silent_neighbours(f, faults)})
            for n in list(self.leaving):
                self._leave(n, self.leaving.pop(n))
            for n in [n for n, t in self._stop_at.items() if f.clock.monotonic() >= t]:
                del self._stop_at[n]
                f.links[n].stop()
            d, a, b = self.closest_pair
            if d < PAIR_FRACTION * self.arena.separation.horizontal:      # a pair's latched estimates: too close
                req = self.arena.separation.horizontal
                why = f"(separation {req:g} m on the ellipsoid; landing below {PAIR_FRACTION:g} of it)"
                raise _Fault({a: f"came {d:.3f} m from {b} {why}", b: f"came {d:.3f} m from {a} {why}"})
            wait = due - f.clock.monotonic()
            if wait <= 0:
                break
            f.sleep(min(wait, 0.5 / self.arena.flight.log_rate))
        late = f.clock.monotonic() - due
        if late > LATE_S:
            self.record.late.append({"round": m, "s": late})
            if late > HOST_STALL_S:
                host_stall(f, late, "closed loop")
            else:
                f.log(f"closed loop: round {m} started {late * 1000:.0f} ms late")


def _started(sd, seed: int, positions: np.ndarray):
    """A simulator of ``sd`` (its plant a :class:`FleetPlant`) at time 0: seeded, the plant at ``positions``
    (swarm units), the loggers empty, initialised; with its context."""
    sim = Simulator(sd.diagram)
    ctx = sim.get_mutable_context()
    ctx.SetTime(0.0)
    sd.set_seed(ctx, seed)
    sd.plant.set_positions(sd.plant.GetMyMutableContextFromRoot(ctx), positions)
    for lg in sd.loggers.values():
        lg.FindMutableLog(ctx).Clear()
    sim.Initialize()
    return sim, ctx


def _rollout(sd, ctx, s: Scenario):
    """The diagram's logged epochs: positions ``[T+1, N, D]`` (as measured), moves, rewards."""
    T, dt, N, D = s.horizon, s.avoidance.dt, s.agents, s.space.dim

    def samples(name):
        log = sd.loggers[name].FindLog(ctx)
        return {int(round(t / dt)): log.data()[:, i] for i, t in enumerate(log.sample_times())}

    pos, mv, rw = samples("positions"), samples("moves"), samples("reward")
    positions = np.stack([pos[k] for k in range(T + 1) if k in pos]).reshape(-1, N, D)
    moves = np.stack([mv[k] for k in range(1, T + 1) if k in mv]).reshape(-1, N, D)
    rewards = np.array([rw[k][0] for k in range(1, T + 1) if k in rw])
    return positions, moves, rewards


@dataclass
class ClosedFlight(Flight):
    """A :class:`Flight` whose trajectory phase is the closed loop: tracking is judged
    against the setpoint the host predicts for each drone's last accepted command."""

    loop: ClosedLoop | None = None
    #: per drone off its setpoint by more than the tracking tolerance: (host time it passed it, the
    #: farthest it has been since) -- the closed loop gives it :data:`FOLLOW_S` to come back
    straying: dict = field(default_factory=dict)

    def battery_fault(self, n: str, phase: str, why: str) -> str | None:
        """In the loop a drone whose battery must land leaves alone (:meth:`ClosedLoop._leave`, at the
        loop's next check); outside it (take-off, the hover after) the open loop's rule: everyone lands."""
        if not self._looping(phase):
            return super().battery_fault(n, phase, why)
        self.loop.leaving.setdefault(n, why)
        return None

    def tracking_fault(self, n: str, phase: str, off: float, est, want) -> str | None:
        """In the loop a displaced drone is re-aimed, not landed: the next rounds decide from where it
        is and its controller flies it back. Everyone lands where it does not follow its commands:
        still off by more than half its farthest distance :data:`FOLLOW_S` after it passed the
        tolerance, or off by more than :data:`FOLLOW_MAX` times the tolerance at all (and, in
        :meth:`ClosedLoop._wait_until`, where a pair of latched estimates comes closer than the
        separation). Outside the loop (take-off, landing) the open loop's rule."""
        if not self._looping(phase):
            return super().tracking_fault(n, phase, off, est, want)
        tol = self.arena.flight.tracking_tolerance
        now = self.clock.monotonic()
        if off <= tol:
            if self.straying.pop(n, None) is not None:
                self.log(f"closed loop: {n} is back within {tol:g} m of its setpoint")
            return None
        t0, peak = self.straying.get(n, (now, off))
        peak = max(peak, off)
        if n not in self.straying:
            self.log(f"closed loop: {n} is {off:.2f} m off its setpoint (tolerance {tol:g} m): re-aimed from where "
                     f"it is; it has {FOLLOW_S:g} s to come back")
        self.straying[n] = (t0, peak)
        where = (f"estimate ({est[0]:.2f}, {est[1]:.2f}, {est[2]:.2f}), setpoint ({want[0]:.2f}, {want[1]:.2f}, "
                 f"{want[2]:.2f})")
        if off > FOLLOW_MAX * tol:
            return f"{off:.2f} m off its setpoint, more than {FOLLOW_MAX:g} x the tolerance {tol:g} m: {where}"
        if now - t0 >= FOLLOW_S and off > FOLLOW_SHRINK * peak:
            return (f"did not follow its commands: {off:.2f} m off its setpoint {now - t0:.1f} s after it passed the "
                    f"tolerance {tol:g} m (at most {peak:.2f} m; not back to {FOLLOW_SHRINK:g} of that within "
                    f"{FOLLOW_S:g} s): {where}")
        return None

    @functools.cached_property
    def index(self) -> dict[str, int]:
        """Each drone's row in the commander's arrays."""
        return {n: i for i, n in enumerate(self.names)}

    def _looping(self, phase: str) -> bool:
        """Whether ``phase`` is judged against the commander's setpoints (the loop is flying)."""
        return phase == "closed loop" and self.loop is not None and self.loop.commander is not None

    def expected_many(self, n: str, phase: str, times):
        if self._looping(phase):
            return self.loop.commander.setpoints_of(self.index[n], times), False
        return super().expected_many(n, phase, times)

    def expected(self, n: str, phase: str, now: float):
        if self._looping(phase):
            return self.loop.commander.setpoint_of(self.index[n], now), False
        return super().expected(n, phase, now)          # take-off: its spot; after: where the loop left it


#: a drone off its setpoint by more than flight.tracking_tolerance in the loop must be back within half its
#: farthest distance this many seconds after it passed the tolerance (the firmware's controller takes a
#: 0.5-m push back in well under a second); off by more than FOLLOW_MAX x the tolerance lands everyone at once
FOLLOW_S, FOLLOW_SHRINK, FOLLOW_MAX = 1.5, 0.5, 3.0
#: everyone lands where a pair of latched estimates comes closer than this fraction of the separation: the
#: commands keep the paths a separation apart, and each estimate is off its path by its tracking (about
#: 0.02 m on the firmware), so a pair a few centimetres inside it is tracking, one at 0.8 of it is not
PAIR_FRACTION = 0.8


def fly_closed_loop(scenario: Scenario, links: dict[str, DroneLink], fleet: Fleet, arena: Arena,
                    plan: PlanFile, backend: Backend, seed: int, log=print,
                    rehearse: bool = False, feed_forward: bool = True) -> tuple[FlightLog, ClosedLoopRecord]:
    """Arm, take off together, hover, the closed loop for the scenario's horizon, land, stop.
    Raises :class:`~drake_mfc.core.errors.UploadError` naming every faulted drone (after landing
    everyone; ``flight`` and ``record`` attached). ``rehearse``: the same with the motors
    held off (:func:`.fly.hold_motors`): the drones stay on the floor, so the loop decides from
    where they stand and its commands move setpoints only; tracking is not judged."""
    from ...core.errors import UploadError
    from .phases import hold_motors, rehearsal_window

    f = ClosedFlight(plan, links, fleet, arena, backend, log, rehearse=rehearse,
                     meanwhile="each flies its last go_to piece to rest on its target meanwhile")
    loop = ClosedLoop(f, scenario, seed, feed_forward=feed_forward)
    f.loop = loop
    loop.warm(arena.to_swarm(np.array([f.polys[n].at(0.0)[:3] for n in f.names])))
    start_recording(f)
    fl = f.fl
    window = rehearsal_window(arena, f.duration) if rehearse else None
    try:
        if window is not None:
            fl.stage = "rehearsal override"
            hold_motors(f, window)
        fl.stage = "arming"
        arm(f)
        fl.stage = "takeoff"
        take_off(f)
        watch(f, arena.takeoff.duration + 1.0, "takeoff")
        fl.stage = "closed loop"
        f.starts = {n: f.clock.monotonic() for n in f.names}
        fl.start_method = (f"closed loop: a go_to to every drone each {loop.period * arena.seconds_per_unit:g} s, "
                           f"{scenario.horizon} epochs")
        log(f"closed loop: {scenario.horizon} epochs of {scenario.avoidance.dt * arena.seconds_per_unit:g} s, "
            f"a go_to round every {loop.period * arena.seconds_per_unit:g} s to {names_text(f.names)}")
        loop.run()
        watch(f, 1.0, "hover")
        fl.stage = "landing"
        land(f)
        fl.outcome = "done"
    except (_Fault, KeyboardInterrupt) as e:
        fl.outcome = "aborted" if isinstance(e, _Fault) else "interrupted"
        if loop.commander is not None:
            f.end = {n: loop.commander.setpoint(f.clock.monotonic())[i] for i, n in enumerate(f.names)}
        abort(f, e.faults if isinstance(e, _Fault) else {"operator": "Ctrl-C"})
    finally:
        finish(f)
    cm = loop.commander
    if cm is not None:
        loop.record.refused = list(cm.refused)
        t_start = cm.t_begin
        t_end = t_start + max((s_[-1, 0] for s_ in fl.samples.values() if len(s_)), default=0.0)
        loop.record.paths = cm.as_polys(t_start, max(t_end, t_start + 1e-3))
        stop = f.clock.monotonic() if not fl.aborted_at else t_start + max(fl.aborted_at.values())
        for i, n in enumerate(f.names):
            smp = fl.samples.get(n, np.zeros((0, 5)))
            m = (smp[:, 0] >= 0) & (smp[:, 0] + t_start <= min(stop, loop.t_loop_end or stop))
            want = np.array([cm.setpoint_of(i, t + t_start) for t in smp[m, 0]]).reshape(-1, 3)
            loop.record.tracking[n] = np.stack([smp[m, 0], np.linalg.norm(smp[m, 1:4] - want, axis=1)], axis=1) \
                if m.any() else np.zeros((0, 2))
    if fl.faults:
        err = UploadError("flight aborted, every drone told to land and stop", fl.faults)
        err.flight, err.record = fl, loop.record
        raise err
    return fl, loop.record


def replay(scenario, record: dict) -> np.ndarray:
    """The decisions again from a flown log's record: the same diagram, its plant fed the
    positions latched in flight (from where the loop began); returns the moves ``[T, N, D]``
    it decides (the flown ones: every draw is keyed by the seed, the epoch and the agent).

    ``scenario`` is the scenario as loaded (a :class:`Scenario`, a path or a shipped name):
    the record carries the one flown (the fleet's N, the epochs, the arena's limits), which is
    used, and the two must be of the same task. A record from before it carried one needs the
    flown scenario itself."""
    from ...diagram.builder import build_diagram

    given = scenario if isinstance(scenario, Scenario) or scenario is None else Scenario.load(scenario)
    if record.get("scenario"):
        flown = Scenario.from_dict(record["scenario"], name=given.name if given is not None else "")
        if given is not None and given.task != flown.task:
            raise ConfigError("scenario", given.task, f"the flown scenario's task ({flown.task}): the record "
                                                      "is of another scenario")
        scenario = flown
    elif given is None:
        raise ConfigError("record", "no scenario", "a record with its flown scenario, or that scenario given")
    else:
        scenario = given
    measured = iter(np.asarray(record["measured"], dtype=float))
    flying = iter(np.asarray(record["flying"], dtype=bool)) if record.get("flying") else None
    plant = FleetPlant(scenario, float(record["period_swarm"]), lambda: next(measured), lambda *a: None,
                       flying=(lambda: next(flying)) if flying is not None else None)
    sd = build_diagram(scenario, plant=plant)
    sim, ctx = _started(sd, int(record["seed"]), np.asarray(record["initial"], dtype=float))
    sim.AdvanceTo(scenario.horizon * scenario.avoidance.dt)
    return _rollout(sd, ctx, scenario)[1]


__all__ = ["COMMAND_PERIOD_S", "ClosedFlight", "ClosedLoop", "ClosedLoopRecord", "Commander", "FleetPlant",
           "fly_closed_loop", "hover_plan", "replay"]
