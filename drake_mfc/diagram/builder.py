"""Build and simulate the Drake diagram of a scenario (docs/architecture.md, "The diagram").

    from drake_mfc import Scenario
    from drake_mfc.diagram.builder import build_diagram, simulate

    scn = Scenario.load("diagrams/formation.yaml").with_options(agents=100, c_rep=0.01)
    rollout = simulate(scn, seed=3)            # positions [T+1, N, 2], moves, rewards, ...

    sd = build_diagram(scn)                    # the Diagram plus handles to its systems and loggers
    print(sd.systems)                          # swarm_plant, policy_controller, zero_order_hold, ...

Blocks (one swarm; vectors are agent-major ``N * D``)::

    task_source --task_state--> policy_controller --targets--> zero_order_hold --+
         ^                       ^   ^  (or open_loop_controller)              |
         |            histogram  |   | positions                               v
    swarm_plant -----------------+---+----------------------> potential_field_avoidance
         ^ <---------------------- velocities, min_distance -------------------+
    reward_meter <-- positions, moves, task_state;   loggers <-- positions, moves, reward, record

Without avoidance the held targets feed the plant directly (one epoch per update).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, System
from pydrake.systems.primitives import LogVectorOutput, VectorLogSink, ZeroOrderHold

from ..core.avoidance import min_distance
from ..env.resolve import open_loop_rules, resolve_controller
from ..scenario import Scenario
from .systems import (OpenLoopController, PolicyController, PotentialFieldAvoidance, RewardMeter, SwarmPlant,
                      TaskSource)
from .systems._common import HOLD_OFFSET, TaskStateLayout


@dataclass
class Rollout:
    """One simulated episode: the arrays of ``rollout.npz`` (docs/architecture.md,
    "Files other people rely on")."""

    positions: np.ndarray                  # [T+1, N, D] at decision epochs
    moves: np.ndarray                      # [T, N, D]
    rewards: np.ndarray                    # [T]
    min_distance: float                    # minimal inter-agent distance over the episode
    record: dict[str, np.ndarray] = field(default_factory=dict)   # target_samples [T,S,D] or tasks [T,K,4]
    seed: int = 0
    max_step: float | None = None          # largest Euler substep length (avoidance on)
    max_step_ratio: float | None = None    # largest step / min(range, neighbour distance)
    substep_times: np.ndarray | None = None       # [S] with substep logging: swarm time of each sample
    substep_positions: np.ndarray | None = None   # [S, N, D] positions after every substep

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"positions": self.positions, "moves": self.moves, "rewards": self.rewards, **self.record}


@dataclass
class SwarmDiagram:
    """A built diagram: the Drake ``Diagram``, its named systems and its loggers."""

    scenario: Scenario
    diagram: Diagram
    systems: dict[str, object]
    loggers: dict[str, VectorLogSink]
    #: the name of the system in the plant's place (``swarm_plant``, or e.g. a fleet's ``fleet_plant``)
    plant_name: str = "swarm_plant"

    @property
    def plant(self) -> SwarmPlant:
        return self.systems[self.plant_name]

    @property
    def controller(self):
        return self.systems.get("policy_controller") or self.systems["open_loop_controller"]

    def subcontext(self, context, name: str):
        return self.systems[name].GetMyContextFromRoot(context)

    def set_seed(self, context, seed: int) -> None:
        """Seed every drawing system and put the initial positions and task state into ``context``."""
        for name, sys_ in self.systems.items():
            sub = sys_.GetMyMutableContextFromRoot(context)
            if hasattr(sys_, "set_initial_state"):
                sys_.set_initial_state(sub, seed)
            elif hasattr(sys_, "set_seed"):
                sys_.set_seed(sub, seed)

    def simulate(self, seed: int | None = None, context=None, initial_positions=None) -> Rollout:
        """Run one episode of ``scenario.horizon`` epochs with episode seed ``seed``;
        ``initial_positions [N, D]`` replace the drawn initial state (e.g. where
        real drones stand)."""
        s = self.scenario
        seed = s.seed if seed is None else int(seed)
        T, dt = s.horizon, s.avoidance.dt
        sim = Simulator(self.diagram, context) if context is not None else Simulator(self.diagram)
        ctx = sim.get_mutable_context()
        ctx.SetTime(0.0)
        self.set_seed(ctx, seed)
        if initial_positions is not None:
            self.plant.set_positions(self.plant.GetMyMutableContextFromRoot(ctx), initial_positions)
        for lg in self.loggers.values():
            lg.FindMutableLog(ctx).Clear()
        sim.Initialize()
        # stop at T * dt: its publish events log x_T, u_{T-1}, r_{T-1}; the
        # controllers' update at T * dt (a move after the episode) never runs
        sim.AdvanceTo(T * dt)
        N, D = s.agents, s.space.dim

        def samples(name):
            log = self.loggers[name].FindLog(ctx)
            times, data = log.sample_times(), log.data()
            idx = [int(round(t / dt)) for t in times]
            out = {}
            for i, k in enumerate(idx):
                out[k] = data[:, i]
            return out

        pos = samples("positions")
        positions = np.stack([pos[k] for k in range(T + 1)]).reshape(T + 1, N, D)
        mv, rw = samples("moves"), samples("reward")
        moves = np.stack([mv[k] for k in range(1, T + 1)]).reshape(T, N, D)
        rewards = np.array([rw[k][0] for k in range(1, T + 1)])
        record = {}
        rm: RewardMeter = self.systems["reward_meter"]
        if rm.record_size:
            rec = samples("record")
            flat = np.stack([rec[k] for k in range(1, T + 1)])
            i = 0
            for key, shape in rm.record_shape.items():
                n = int(np.prod(shape))
                record[key] = flat[:, i:i + n].reshape(T, *shape)
                i += n
        dmin = float(min_distance(torch.from_numpy(positions)).min()) if N > 1 else math.inf
        pctx = self.plant.GetMyContextFromRoot(ctx)
        dmin = min(dmin, self.plant.min_distance(pctx))
        out = Rollout(positions, moves, rewards, dmin, record, seed)
        if self.plant.avoidance is not None:
            out.max_step, out.max_step_ratio = self.plant.step_stats(pctx)
        if "substeps" in self.loggers:
            log = self.loggers["substeps"].FindLog(ctx)
            out.substep_times = np.asarray(log.sample_times()).copy()
            out.substep_positions = log.data().T.reshape(-1, N, D).copy()
        return out

    def graphviz(self, max_depth: int = 1) -> str:
        """The diagram as Graphviz DOT (systems and their named ports)."""
        return self.diagram.GetGraphvizString(max_depth=max_depth)


#: where :func:`build_diagram` can put a system of the user's own on a wire
#: (the system's input port 0 takes the wire's signal, its output port 0 goes on):
#: ``positions``: what the avoidance senses (plant -> avoidance; e.g. sensor noise);
#: ``velocities``: what the drones fly (avoidance -> plant; e.g. a wind disturbance).
INSERT_POINTS = ("positions", "velocities")


def build_diagram(scenario: Scenario, avoidance: bool | None = None,
                  avoidance_system=None, log_substeps: bool = False, inserts: dict | None = None,
                  customize=None, plant=None) -> SwarmDiagram:
    """Compose the diagram of ``scenario`` (its policy, control mode and collision
    avoidance). ``avoidance_system``, a LeafSystem with inputs ``positions`` and
    ``targets`` and outputs ``velocities`` and ``min_distance`` (and optionally
    ``step_stats``), replaces the potential field (it implies avoidance on).
    ``log_substeps`` also logs the positions after every Euler substep (logger
    ``substeps``; flight plans fit these).

    Systems of your own: ``inserts`` maps an :data:`INSERT_POINTS` name to a
    LeafSystem (or a function of the scenario returning one) placed on that
    wire; it is added under its own name (``set_name``) or the point's, and
    needs avoidance on (the wires exist only then). ``customize(builder,
    systems)`` runs last, before the diagram is built: add and connect
    anything else (loggers, monitors) to the named systems there.

    ``plant``: a LeafSystem in the swarm plant's place with its ports (inputs
    ``velocities``, ``min_distance``, ``step_stats``; outputs ``positions``,
    ``histogram``; avoidance on), e.g. the lab's fleet
    (:class:`drake_mfc.flight.lab.closedloop.FleetPlant`): every other system is
    the simulation's. The builder takes it as a part and never imports what it is."""
    s = scenario
    on = s.avoidance_enabled if avoidance is None else avoidance
    on = on or avoidance_system is not None
    N, D = s.agents, s.space.dim
    n = N * D
    dt = s.avoidance.dt
    b = DiagramBuilder()
    task = s.task_obj
    template = task.reset(torch.zeros(1, dtype=torch.int64), s.space)
    layout = TaskStateLayout(template) if template else None
    systems: dict[str, object] = {}

    if plant is not None and not on:
        from ..core.errors import ConfigError
        raise ConfigError("plant", plant.get_name(), "a plant of your own with collision avoidance on (it takes "
                          "the potential field's velocities)")
    plant = b.AddSystem(plant if plant is not None else SwarmPlant(s, avoidance=on))
    plant_name = plant.get_name() or "swarm_plant"
    systems[plant_name] = plant
    if s.open_loop:
        rules = open_loop_rules(s, s.policy)
        ctl = b.AddSystem(OpenLoopController(s, rules))
        systems["open_loop_controller"] = ctl
    else:
        ctl = b.AddSystem(PolicyController(s, lambda env: resolve_controller(s.policy, env), layout))
        systems["policy_controller"] = ctl
        b.Connect(plant.GetOutputPort("histogram"), ctl.GetInputPort("histogram"))
        if plant.HasOutputPort("flying"):                   # the lab's fleet: drones may leave the swarm
            b.Connect(plant.GetOutputPort("flying"), ctl.GetInputPort("flying"))
    b.Connect(plant.GetOutputPort("positions"), ctl.GetInputPort("positions"))

    # The targets are held across the epoch by Drake's own zero-order hold; it
    # samples at 2k + 0.005, after the controller's update at 2k, so the plant's
    # first substep at 2k + 0.01 already flies to the targets of epoch k.
    hold = b.AddSystem(ZeroOrderHold(dt, n, HOLD_OFFSET))
    hold.set_name("zero_order_hold")
    systems["zero_order_hold"] = hold
    b.Connect(ctl.GetOutputPort("targets"), hold.get_input_port())

    inserts = dict(inserts or {})
    bad = sorted(set(inserts) - set(INSERT_POINTS))
    if bad:
        from ..core.errors import ConfigError
        raise ConfigError("inserts", bad[0], ", ".join(INSERT_POINTS))
    if inserts and not on:
        from ..core.errors import ConfigError
        raise ConfigError("inserts", sorted(inserts), "inserts with collision avoidance on (the positions and "
                          "velocities wires exist only between the plant and the avoidance)")

    def through(point: str, port):
        """``port``'s signal, passed through the user's system at ``point`` if there is one."""
        if point not in inserts:
            return port
        made = inserts[point]
        sys_ = b.AddSystem(made if isinstance(made, System) else made(s))
        name = sys_.get_name() or point
        if not sys_.get_name():
            sys_.set_name(point)
        systems[name] = sys_
        b.Connect(port, sys_.get_input_port(0))
        return sys_.get_output_port(0)

    if on:
        av = avoidance_system or PotentialFieldAvoidance(N, s.space, s.avoidance)
        av = b.AddSystem(av)
        systems[av.get_name() or "avoidance"] = av
        b.Connect(through("positions", plant.GetOutputPort("positions")), av.GetInputPort("positions"))
        b.Connect(hold.get_output_port(), av.GetInputPort("targets"))
        b.Connect(through("velocities", av.GetOutputPort("velocities")), plant.GetInputPort("velocities"))
        b.Connect(av.GetOutputPort("min_distance"), plant.GetInputPort("min_distance"))
        if av.HasOutputPort("step_stats"):
            b.Connect(av.GetOutputPort("step_stats"), plant.GetInputPort("step_stats"))
    else:
        b.Connect(hold.get_output_port(), plant.GetInputPort("targets"))

    if layout is not None or task.extra_dim(s.space):
        src = b.AddSystem(TaskSource(s))
        systems["task_source"] = src
        b.Connect(plant.GetOutputPort("positions"), src.GetInputPort("positions"))
        b.Connect(ctl.GetOutputPort("moves"), src.GetInputPort("moves"))
        if layout is not None and "policy_controller" in systems:
            b.Connect(src.GetOutputPort("task_state"), ctl.GetInputPort("task_state"))
    meter = b.AddSystem(RewardMeter(s, layout))
    systems["reward_meter"] = meter
    b.Connect(plant.GetOutputPort("positions"), meter.GetInputPort("positions"))
    b.Connect(ctl.GetOutputPort("moves"), meter.GetInputPort("moves"))
    if layout is not None:
        b.Connect(systems["task_source"].GetOutputPort("task_state"), meter.GetInputPort("task_state"))

    loggers = {
        "positions": LogVectorOutput(plant.GetOutputPort("positions"), b, dt),
        "moves": LogVectorOutput(ctl.GetOutputPort("moves"), b, dt),
        "reward": LogVectorOutput(meter.GetOutputPort("reward"), b, dt),
    }
    if meter.record_size:
        loggers["record"] = LogVectorOutput(meter.GetOutputPort("record"), b, dt)
    if log_substeps:
        if not on:
            raise ValueError("log_substeps needs collision avoidance on (without it an epoch is one jump)")
        # publishes at 2k + 0.02 j see the state after substep j - 1 (offset 0.01): x after j substeps
        loggers["substeps"] = LogVectorOutput(plant.GetOutputPort("positions"), b, s.avoidance.h)
    for name, lg in loggers.items():
        lg.set_name(f"{name}_logger")
    if customize is not None:
        customize(b, systems)
    diagram = b.Build()
    diagram.set_name(f"{s.name or s.task}_swarm")
    return SwarmDiagram(s, diagram, systems, loggers, plant_name)


def simulate(scenario: Scenario, seed: int | None = None, avoidance: bool | None = None) -> Rollout:
    """Build the scenario's diagram and simulate one episode (seed: the scenario's by default)."""
    return build_diagram(scenario, avoidance).simulate(seed)


__all__ = ["INSERT_POINTS", "Rollout", "SwarmDiagram", "build_diagram", "simulate"]
