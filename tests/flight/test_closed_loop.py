"""Closed loop (issue 42): the firmware's go_to as the emulator flies it and the host predicts
it, the fleet in the diagram's plant's place, the checked commands, the flight end to end."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from drake_mfc.flight.planner import evaluate, go_to_piece
from drake_mfc.flight.twin.backend import SimClock
from drake_mfc.flight.twin.emulator import EBUSY, EmulatedCrazyflie, Faults

TAKEOFF = struct.pack("<BBff?f", 7, 0, 1.0, 0.0, False, 2.0)


def go_to(x, y, z, duration, relative=0, mask=0, linear=0) -> bytes:
    return struct.pack("<BBBBfffff", 12, mask, relative, linear, x, y, z, 0.0, duration)


def rest_to_rest(u):
    """The 7th-order rest-to-rest blend, written out (not the project's)."""
    return 35 * u ** 4 - 84 * u ** 5 + 70 * u ** 6 - 20 * u ** 7


def hovering(faults: Faults | None = None):
    clock = SimClock(0.01)
    d = EmulatedCrazyflie("cf", None, clock=clock, faults=faults or Faults())
    clock.add(lambda now, dt: d._step(d.now(), dt))
    d._supervisor(1, bytes([0x01, 1]))                             # arm
    assert d._hl_command(7, TAKEOFF) == 0
    clock.sleep(2.5)
    assert d._setpoint(d.now())[0] == pytest.approx([0, 0, 1.0])
    return clock, d


def test_go_to_from_hover_flies_the_planners_rest_to_rest_piece():
    clock, d = hovering()
    assert d._hl_command(12, go_to(1.0, -0.5, 1.25, 2.0)) == 0
    t0 = d.now()
    for u in (0.25, 0.5, 0.8):
        clock.sleep(t0 + 2.0 * u - d.now())
        want = np.array([0, 0, 1.0]) + rest_to_rest(u) * np.array([1.0, -0.5, 0.25])
        assert d._setpoint(d.now())[0] == pytest.approx(want, abs=1e-9)
    clock.sleep(t0 + 2.5 - d.now())
    pos, vel = d._setpoint(d.now())
    assert pos == pytest.approx([1.0, -0.5, 1.25]) and vel == pytest.approx([0, 0, 0])
    assert d.go_tos == 1


def test_a_go_to_in_flight_blends_from_the_setpoints_velocity_and_acceleration():
    """Sent mid-piece: the new piece starts at the old one's position, velocity and
    acceleration (no jump a controller would feel), and ends at rest on its target."""
    clock, d = hovering()
    d._hl_command(12, go_to(1.0, 0.0, 1.0, 2.0))
    clock.sleep(0.7)
    now = d.now()
    before = d._goal(now)
    assert abs(before[1][0]) > 0.3 and abs(before[2][0]) > 0.1      # moving and accelerating
    d._hl_command(12, go_to(0.0, 1.0, 1.0, 1.5))
    after = d._goal(now)
    for a, b in zip(before, after):
        assert a == pytest.approx(b, abs=1e-9)
    p, v, a = evaluate(d._plan["coeffs"], 1.5, [0.0, 1.5])
    assert p[1] == pytest.approx([0.0, 1.0, 1.0]) and v[1] == pytest.approx([0, 0, 0], abs=1e-9)
    assert a[1] == pytest.approx([0, 0, 0], abs=1e-9)


def test_go_to_relative_group_mask_and_busy_as_the_firmware():
    clock, d = hovering()
    d._hl_command(12, go_to(0.5, 0.0, 0.0, 1.0, relative=1))
    assert d._plan["to"] == pytest.approx([0.5, 0.0, 1.0])            # relative to the setpoint
    d.params["hlCommander.groupmask"] = 0b10
    d._hl_command(12, go_to(-1.0, 0.0, 1.0, 1.0, mask=0b01))          # another group: ignored
    assert d._plan["to"] == pytest.approx([0.5, 0.0, 1.0])
    d._hl_command(12, go_to(-1.0, 0.0, 1.0, 1.0, mask=0b10))
    assert d._plan["to"] == pytest.approx([-1.0, 0.0, 1.0])
    d._hl_command(12, go_to(1.0, 0.0, 1.0, 1.0, linear=1))             # from the goal now: (0, 0, 1)
    v = evaluate(d._plan["coeffs"], 1.0, [0.0, 0.5, 1.0])[1]
    assert v[:, 0] == pytest.approx([1.0, 1.0, 1.0])                    # linear: constant velocity
    idle = EmulatedCrazyflie("cf2", None, clock=SimClock())
    assert idle._hl_command(12, go_to(0, 0, 1, 1)) == EBUSY           # not armed: the supervisor blocks it


def test_go_to_from_a_stopped_planner_starts_at_the_estimate():
    clock, d = hovering()
    d._hl_command(3, bytes([3, 0]))                                    # stop: the planner is idle
    d.estimate = np.array([0.3, 0.2, 0.9])
    d._hl_command(12, go_to(0.0, 0.0, 1.0, 1.0))
    assert evaluate(d._plan["coeffs"], 1.0, 0.0)[0][0] == pytest.approx([0.3, 0.2, 0.9])


def test_the_host_predicts_the_piece_the_emulator_flies():
    """The host's prediction (the planner module from the setpoint it commanded) is the
    emulator's setpoint over the whole piece: one code, both sides."""
    clock, d = hovering()
    d._hl_command(12, go_to(1.0, 0.0, 1.0, 2.0))
    clock.sleep(0.6)
    sp = d._goal(d.now())
    coeffs, _ = go_to_piece(*sp, [0.25, 0.75, 1.125], 1.25)
    d._hl_command(12, go_to(0.25, 0.75, 1.125, 1.25))
    t0 = d.now()
    for dt in (0.1, 0.5, 1.0, 1.3):
        clock.sleep(t0 + dt - d.now())
        assert d._setpoint(d.now())[0] == pytest.approx(evaluate(coeffs, 1.25, dt)[0][0], abs=1e-9)


def test_a_gust_pushes_the_body_off_its_setpoint_and_the_controller_flies_it_back():
    clock, d = hovering(Faults(push_after=0.5, push=(0.5, 0.0, 0.0)))
    d._hl_command(12, go_to(0.0, 0.0, 1.0, 3.0))                       # the first command in the air
    clock.sleep(0.55)
    assert d.true_pos[0] == pytest.approx(0.5, abs=0.1) and "pushed" in d.kinds()
    clock.sleep(1.5)
    assert abs(d.true_pos[0]) < 0.01


# -- the fleet in the plant's place ------------------------------------------------------
from pathlib import Path  # noqa: E402

import yaml  # noqa: E402

from drake_mfc.flight.config import Arena, Fleet  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FAST = Arena.load(ROOT / "flight/arena.yaml").merged({"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}})


def fleet_of(tmp_path, n=4) -> Fleet:
    d = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    d["robots"] = dict(list(d["robots"].items())[:n])
    f = tmp_path / "fleet.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    return Fleet.load(f)


def formation(n: int, epochs: int = 4):
    from drake_mfc.flight.planning.plan import plan_scenario
    from drake_mfc.scenario import Scenario

    s = Scenario.load(ROOT / "diagrams/formation.yaml")
    return s, epochs


def closed(tmp_path, n=4, epochs=4, faults=None, seed=3, arena=FAST, **twin):
    """Set-up (no trajectories) and a closed-loop formation on ``n`` twin drones (``twin``: the
    emulated firmware's options, e.g. ``protocol_version``)."""
    from drake_mfc.flight.lab.closedloop import fly_closed_loop, hover_plan
    from drake_mfc.flight.lab.upload import upload
    from drake_mfc.flight.planning.plan import plan_scenario
    from drake_mfc.flight.twin.backend import TwinBackend
    from drake_mfc.scenario import Scenario

    fleet = fleet_of(tmp_path, n)
    s = plan_scenario(Scenario.load(ROOT / "diagrams/formation.yaml"), arena, fleet, epochs, control=None)
    plan = hover_plan(fleet, arena, s.horizon * s.avoidance.dt * arena.seconds_per_unit, s, seed)
    b = TwinBackend(fleet, faults or {}, **twin)
    rep, links = upload(plan, fleet, arena=arena, preflight=True, keep_links=True, progress=False, backend=b,
                        trajectories=False)
    assert rep.ok, rep.failures
    lines = []
    out = fly_closed_loop(s, links, fleet, arena, plan, b, seed, log=lines.append)
    return s, b, out, lines


def test_a_closed_loop_formation_flies_on_twin_drones_and_replays(tmp_path):
    from drake_mfc.flight.lab.closedloop import replay

    s, b, (fl, rec), lines = closed(tmp_path)
    assert fl.ok and fl.stage == "stopped" and fl.outcome == "done", (fl.faults, lines)
    T = s.horizon
    assert rec.positions.shape == (T + 1, 4, 2) and rec.moves.shape == (T, 4, 2)
    assert len(rec.measured) == round(T * s.avoidance.dt / rec.period)
    assert all(d.go_tos > 10 for d in b.fleet.drones.values())
    # the positions the diagram saw are the drones' estimates (mapped into the swarm box)
    assert rec.positions[0] == pytest.approx(np.asarray(rec.initial))
    # the flown log replays the decisions: the same moves from the latched positions and the seed
    again = replay(s, rec.as_dict())
    assert again == pytest.approx(rec.moves, abs=1e-9)


def test_the_flown_setpoint_is_the_accepted_pieces_and_tracking_is_judged_against_it(tmp_path):
    s, b, (fl, rec), lines = closed(tmp_path, n=3, epochs=3)
    for n, poly in rec.paths.items():
        e = rec.tracking[n]
        assert len(e) > 20 and e[:, 1].max() < 0.02                        # the twin flies its setpoint
        # the pieces as one trajectory are continuous (each go_to blends from the last)
        t = np.linspace(0, poly.duration, 400)
        p = poly.evaluate(t)[:, :3]
        assert np.abs(np.diff(p, axis=0)).max() < 0.01


# -- what the closed loop pins ----------------------------------------------------------
def test_a_displaced_drone_changes_the_histogram_and_the_next_targets(tmp_path):
    """The decisions follow the measured positions: the same flight's latches with one drone
    moved 0.6 m at a round before an epoch give another histogram, so other decision rules
    and other moves from that epoch on (and the same moves before it)."""
    from drake_mfc.flight.lab.closedloop import replay

    s, b, (fl, rec), lines = closed(tmp_path, n=4, epochs=4)
    d = rec.as_dict()
    per_epoch = round(s.avoidance.dt / rec.period)
    k = 2                                                      # the latch just before epoch 2's decision
    moved = [np.asarray(m).copy() for m in d["measured"]]
    moved[k * per_epoch - 1][0] += [0.6, 0.0]
    again = replay(s, {**d, "measured": [m.tolist() for m in moved]})
    assert again[:k] == pytest.approx(rec.moves[:k], abs=1e-12)
    assert np.abs(again[k] - rec.moves[k]).max() > 1e-3
    # and in flight: a gust pushes cf01 0.25 m (within flight.tracking_tolerance); the next latch sees it
    (tmp_path / "gust").mkdir()
    s2, b2, (fl2, rec2), _ = closed(tmp_path / "gust", n=4, epochs=4,
                                    faults={"cf01": Faults(push_after=1.5, push=(0.25, 0.0, 0.0))})
    assert fl2.ok and "pushed" in b2["cf01"].kinds()
    jump = [np.asarray(m)[0, 0] - np.asarray(r)[0, 0] for m, r in zip(rec2.measured, rec.measured)]
    assert max(jump) > 0.12


def test_a_command_that_would_break_the_separation_is_not_sent():
    from drake_mfc.flight.lab.closedloop import GO_TO_DURATION_S, Commander

    start = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [2.0, 0.0, 1.0]])
    cm = Commander(["a", "b", "c"], FAST, start, 10.0)
    ok, dur = cm.propose(10.0, np.array([[0.12, 0.0, 1.0], [0.38, 0.0, 1.0], [2.1, 0.0, 1.0]]))
    assert list(ok) == [False, False, True]                     # a and b would pass 0.26 m apart
    assert {r["drone"] for r in cm.refused} == {"a", "b"} and "separation" in cm.refused[0]["why"]
    assert cm.setpoint(11.0)[:2] == pytest.approx(start[:2])       # refused: they hold
    # one of them alone may go (the other holds where it was checked against)
    ok, _ = cm.propose(11.0, np.array([[0.1, 0.0, 1.0], [0.5, 0.0, 1.0], [2.1, 0.0, 1.0]]))
    assert ok.all()
    # a path out of the arena, or faster than v_max even over the longer piece: not sent
    ok, _ = cm.propose(12.0, np.array([[0.1, 0.0, 2.5], [0.5, 0.0, 1.0], [2.1, 0.0, 1.0]]))
    assert list(ok) == [False, True, True] and "bounds" in cm.refused[-1]["why"]
    ok, dur = cm.propose(13.0, np.array([[1.5, 1.5, 1.0], [0.5, 0.0, 1.0], [2.1, 0.0, 1.0]]))
    assert not ok[0] and "speed" in cm.refused[-1]["why"]
    # where the first piece breaks the acceleration limit a longer one goes instead
    ok, dur = cm.propose(14.0, np.array([[0.1, 0.0, 1.0], [0.5, 0.2, 1.0], [2.1, 0.0, 1.0]]))
    assert ok.all() and dur[1] == pytest.approx(2 * GO_TO_DURATION_S) and dur[0] == pytest.approx(GO_TO_DURATION_S)


def test_the_twin_only_flies_the_commands_that_were_sent(tmp_path):
    """Commands refused are not sent: each drone's go_to count is the rounds minus its refusals.
    An arena whose separation (0.4995 m) the fleet's 0.5-m spots barely keep: the swarm's first
    moves would break it; they are refused, and every pair stays apart as flown."""
    arena = FAST.merged({"separation": {"horizontal": 0.4995}})
    s, b, (fl, rec), _ = closed(tmp_path, n=4, epochs=3, arena=arena)
    rounds = len(rec.accepted)
    assert fl.ok and len(rec.refused) > 5 and rec.closest >= 0.4995
    for n, d in b.fleet.drones.items():
        assert d.go_tos == rounds - sum(r["drone"] == n for r in rec.refused)


def test_a_lost_pose_lands_everyone(tmp_path):
    from drake_mfc.core.errors import UploadError

    with pytest.raises(UploadError) as e:
        closed(tmp_path, n=4, epochs=6, faults={"cf02": Faults(link_lost_after=2.0)})
    fl = e.value.flight
    assert "cf02" in fl.faults and "lost the link" in fl.faults["cf02"]
    assert fl.told_to_land and fl.outcome == "aborted" and fl.stage == "closed loop"
    assert fl.landed_state["cf02"] == "unknown"
    assert all(fl.landed_state[n] is True for n in ("cf01", "cf03", "cf04"))


@pytest.mark.long(25)
def test_fly_emulate_start_json_flies_closed_loop_over_cflib_and_its_log_replays(tmp_path, capsys):
    """``drake-mfc fly --emulate --start --json``: stock cflib over UDP to the emulator; the
    JSON says what happened, the flown MCAP holds each drone's pose and commanded path and the
    decisions, which replay to the same moves."""
    import json

    from mcap.reader import make_reader

    from conftest import free_udp_block
    from drake_mfc.cli import main
    from drake_mfc.core.errors import ConfigError
    from drake_mfc.flight.lab.closedloop import replay
    from drake_mfc.scenario import Scenario

    base = free_udp_block(3)
    d = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    d["robots"] = {k: dict(v, uri=f"udp://127.0.0.1:{base + i}") for i, (k, v) in enumerate(list(d["robots"].items())[:3])}
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump(d, sort_keys=False))
    flown = tmp_path / "f.mcap"
    rc = main(["fly", "diagrams/formation.yaml", "--fleet", str(fleet), "--emulate", "--start", "--epochs", "4",
               "--flown", str(flown), "--json", "--quiet", "--toc-cache", str(tmp_path / "toc")])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["ok"] and doc["stage"] == "stopped" and doc["outcome"] == "done", doc
    fl = doc["flight"]
    assert fl["landed"] is True and all(v["landed"] is True for v in doc["drones"].values())
    cl = fl["closed_loop"]
    assert cl["rounds"] == 4 * 5 and cl["commands_sent"] + len(cl["commands_refused"]) == 3 * 4 * 5
    assert cl["closest_pair_m"] >= cl["separation_required_m"]
    lat = cl["decision_latency_ms"]
    assert {"median_ms", "p99_ms", "worst_ms", "check_median_ms", "send_worst_ms"} <= set(lat)
    assert lat["median_ms"] <= lat["worst_ms"] and lat["check_median_ms"] <= lat["worst_ms"]
    assert math.isfinite(cl["flown_return"]) and math.isfinite(cl["diagram_return"])
    reader = make_reader(open(flown, "rb"))
    topics = {c.topic for c in reader.get_summary().channels.values()}
    assert {"/cf01/pose", "/cf01/path", "/flight/events"} <= topics
    meta = {m.name: m.metadata for m in reader.iter_metadata()}["drake_mfc_flown"]
    assert meta["control"] == "closed_loop"
    rec = json.loads(meta["closed_loop"])
    from drake_mfc.cli.fly import _scenario
    from types import SimpleNamespace

    s = _scenario(SimpleNamespace(scenario="diagrams/formation.yaml", policy=None, c_rep=None, seed=None,
                                  epochs=4), FAST, Fleet.load(fleet))
    assert replay(s, rec) == pytest.approx(np.asarray(rec["moves"]), abs=1e-6)
    # the scenario as loaded (or named) is enough: the record carries the one flown (issue 47)
    assert replay("formation", rec) == pytest.approx(np.asarray(rec["moves"]), abs=1e-6)
    assert replay(Scenario.load(ROOT / "diagrams/formation.yaml"), rec) == pytest.approx(np.asarray(rec["moves"]),
                                                                                         abs=1e-6)
    with pytest.raises(ConfigError, match="another scenario"):
        replay("aggregation", rec)
    assert (tmp_path / "f.png").exists()


def test_the_closed_loop_diagram_is_the_simulations_but_for_its_plant(tmp_path):
    """Every system but the plant is the simulation's own (the same classes, names, ports and
    wiring); the graph of a closed-loop flight shows the fleet in the plant's place; the
    diagram builder and systems/ never import the lab."""
    import ast

    from drake_mfc.cli import main
    from drake_mfc.diagram.builder import build_diagram
    from drake_mfc.flight.lab.closedloop import FleetPlant
    from drake_mfc.flight.planning.plan import plan_scenario
    from drake_mfc.scenario import Scenario

    fleet = fleet_of(tmp_path, 4)
    s = plan_scenario(Scenario.load(ROOT / "diagrams/moving_gaussian.yaml"), FAST, fleet, 3, control=None)
    sim = build_diagram(s)
    fly = build_diagram(s, plant=FleetPlant(s, 0.4, lambda: None, lambda *a: None))
    assert set(sim.systems) - {"swarm_plant"} == set(fly.systems) - {"fleet_plant"}
    for name, sys_ in sim.systems.items():
        if name == "swarm_plant":
            continue
        other = fly.systems[name]
        assert type(other) is type(sys_), name
        assert [other.get_input_port(i).get_name() for i in range(other.num_input_ports())] == \
               [sys_.get_input_port(i).get_name() for i in range(sys_.num_input_ports())]
    wires = lambda d: sorted(str(x) for x in d.diagram.GetGraphvizString(max_depth=1).replace("fleet_plant", "P")
                             .replace("swarm_plant", "P").split("->")[1:])
    assert len(wires(sim)) == len(wires(fly))
    for port in ("positions", "histogram", "flying"):
        assert fly.plant.HasOutputPort(port) and sim.plant.HasOutputPort(port)
    out = tmp_path / "g.dot"
    assert main(["graph", "diagrams/moving_gaussian.yaml", "--closed-loop-flight", str(tmp_path / "fleet.yaml"),
                 "-o", str(out), "--quiet"]) == 0
    assert "fleet_plant" in out.read_text() and "swarm_plant" not in out.read_text()
    for f in [ROOT / "drake_mfc/diagram/builder.py", *(ROOT / "drake_mfc/diagram/systems").glob("*.py")]:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mod = getattr(node, "module", None) or ""
                assert "flight" not in mod and not any("flight" in a.name for a in node.names), f


@pytest.mark.parametrize("scenario", ["formation.yaml", "moving_gaussian.yaml", "task_allocation.yaml"])
def test_the_flown_return_is_the_diagrams_reward_of_the_measured_positions(tmp_path, scenario):
    """episode_rewards (how a flown log is scored) is the reward meter's, epoch for epoch."""
    from drake_mfc.diagram.builder import build_diagram
    from drake_mfc.flight.planning.plan import plan_scenario
    from drake_mfc.scenario import Scenario
    from drake_mfc.core.tasks import episode_rewards

    s = plan_scenario(Scenario.load(ROOT / "diagrams" / scenario), FAST, fleet_of(tmp_path, 6), 5, control=None)
    ro = build_diagram(s).simulate(4)
    r = episode_rewards(s.task_obj, s.space, ro.positions, ro.moves, 4).numpy()
    assert r == pytest.approx(ro.rewards, abs=1e-9)


@pytest.mark.long(20)
def test_fly_rehearses_with_the_motors_off_and_serves_the_live_view(tmp_path, capsys):
    import json

    from conftest import free_udp_block
    from drake_mfc.cli import main

    base = free_udp_block(2)
    d = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    d["robots"] = {k: dict(v, uri=f"udp://127.0.0.1:{base + i}") for i, (k, v) in enumerate(list(d["robots"].items())[:2])}
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump(d, sort_keys=False))
    assert main(["fly", "--fleet", str(fleet), "--rehearse"]) == 2
    assert "add --start" in capsys.readouterr().err
    rc = main(["fly", "diagrams/formation.yaml", "--fleet", str(fleet), "--emulate", "--start", "--rehearse", "--live",
               "0", "--epochs", "3", "--flown", str(tmp_path / "r.mcap"), "--json", "--quiet",
               "--toc-cache", str(tmp_path / "toc")])
    out = capsys.readouterr()
    doc = json.loads(out.out)
    # the rehearsal's report is upload --rehearse's (issue 47: it was a bare true here)
    reh = doc["flight"]["rehearsal"]
    assert rc == 0 and reh["motors_held_off"] is True and reh["tracking_checked"] is False
    assert sorted(reh["override_undone"]) == sorted(doc["drones"]) and doc["live"]["messages_sent"] > 0
    assert doc["flight"]["closed_loop"]["commands_sent"] > 0
    assert out.err.count("on the ground (never took off)") == 2              # the motors stayed off


def test_the_pair_prefilter_keeps_every_pair_that_can_meet():
    """Only pairs whose horizon boxes are within the separation are compared: every pair whose
    sampled paths come within it is among them (random swarms, brute force)."""
    from drake_mfc.flight.lab.closedloop import Commander

    rng = np.random.default_rng(1)
    req = FAST.separation.horizontal
    for trial in range(20):
        N, K = 30, 12
        P_new = rng.uniform(-2, 2, (N, 1, 3)) * [1, 1, 0.2] + np.cumsum(rng.normal(0, 0.05, (N, K, 3)), axis=1)
        P_old = P_new + rng.normal(0, 0.1, (N, K, 3))
        cm = Commander([f"d{i}" for i in range(N)], FAST, P_old[:, 0], 0.0)
        iu, ju = cm._near_pairs(P_new, P_old, req)
        kept = set(zip(iu.tolist(), ju.tolist()))
        for i in range(N):
            for j in range(i + 1, N):
                for A in (P_new, P_old):
                    for B in (P_new, P_old):
                        if FAST.ellipsoid_distance(A[i] - B[j]).min() < req:
                            assert (i, j) in kept, (trial, i, j)
        assert len(kept) < N * (N - 1) // 2


def test_past_setpoints_are_the_pieces_flown_then():
    """setpoints_of (the status lines', many times at once) is setpoint_of at each time, and
    each is the piece accepted last before it."""
    from drake_mfc.flight.lab.closedloop import Commander

    start = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
    cm = Commander(["a", "b"], FAST, start, 0.0)
    for k in range(1, 6):
        cm.propose(0.2 * k, start + [[0.05 * k, 0, 0], [0, 0.04 * k, 0]])
    ts = np.linspace(-0.1, 2.0, 57)
    many = cm.setpoints_of(0, ts)
    assert many == pytest.approx(np.array([cm.setpoint_of(0, t) for t in ts]), abs=1e-12)
    assert many[0] == pytest.approx(start[0])                          # before any command: where it hovered
    assert cm.setpoint_of(0, 0.2) == pytest.approx(start[0])           # a piece starts where the last one was
    assert cm.setpoint_of(0, 5.0) == pytest.approx(start[0] + [0.25, 0, 0])


def test_emulate_takes_the_gust_fault(monkeypatch):
    from drake_mfc.cli import main
    from drake_mfc.flight.twin import emulator

    seen = {}

    class Stop(Exception):
        pass

    def capture(self, robots, faults=None, **kw):
        seen.update(faults or {})
        raise Stop

    monkeypatch.setattr(emulator.EmulatedFleet, "__init__", capture)
    with pytest.raises(Stop):
        main(["emulate", "--drones", "2", "--base-port", "23990", "--push-after", "3", "--push", "0", "0.4", "0",
              "--faulty", "cf01", "--duration", "0.1"])
    assert set(seen) == {"cf01"} and seen["cf01"].push_after == 3.0 and seen["cf01"].push == (0.0, 0.4, 0.0)


# -- a gust is re-aimed, a drone that does not follow lands everyone (issue 46, section 3) ----
def test_a_gusted_drone_is_re_aimed_not_aborted_at_the_default_tolerance(tmp_path):
    """A 0.5-m push (beyond flight.tracking_tolerance 0.3 m) mid-loop: the drone is named, flown back
    by its controller and the loop flies on; no one lands early. Bug: the open loop's rule in the loop
    (everyone landed on the first 0.3 m of a push the controller was already correcting)."""
    s, b, (fl, rec), lines = closed(tmp_path, n=3, epochs=4,
                                    faults={"cf02": Faults(push_after=1.5, push=(0.5, 0.0, 0.0))})
    assert "pushed" in b["cf02"].kinds()
    assert fl.ok and fl.outcome == "done", (fl.faults, lines)
    assert any("cf02 is" in m and "re-aimed" in m for m in lines)
    assert any("cf02 is back within" in m for m in lines)


def test_a_drone_that_does_not_follow_its_commands_lands_everyone(tmp_path):
    """A drone drifting away at 0.5 m/s does not come back: after FOLLOW_S everyone lands, the drone
    named for not following its commands."""
    from drake_mfc.core.errors import UploadError

    with pytest.raises(UploadError) as e:
        closed(tmp_path, n=3, epochs=6, faults={"cf03": Faults(drift_after=1.0, drift_speed=0.5)})
    fl = e.value.flight
    assert fl.told_to_land and "cf03" in fl.faults
    assert "did not follow its commands" in fl.faults["cf03"] or "more than 3 x the tolerance" in fl.faults["cf03"]


def test_the_follow_rule_counts_from_when_the_tolerance_was_passed():
    """Unit: off, then still off after FOLLOW_S at more than half its farthest: a fault; coming back
    to half within it: none; and back within the tolerance forgets it."""
    from types import SimpleNamespace

    from drake_mfc.flight.lab.closedloop import FOLLOW_S, ClosedFlight

    t = [0.0]
    said = []
    f = SimpleNamespace(arena=FAST, clock=SimpleNamespace(monotonic=lambda: t[0]), log=said.append, straying={},
                        _looping=lambda phase: True)
    rule = lambda off: ClosedFlight.tracking_fault(f, "cf01", "closed loop", off, np.zeros(3), np.zeros(3))  # noqa
    assert rule(0.2) is None and rule(0.5) is None                         # passed the tolerance: given time
    t[0] = FOLLOW_S - 0.01
    assert rule(0.45) is None
    t[0] = FOLLOW_S + 0.01
    assert "did not follow" in rule(0.45)
    f.straying.clear()
    t[0] = 10.0
    assert rule(0.8) is None
    t[0] = 10.0 + FOLLOW_S + 0.1
    assert rule(0.35) is None                        # still off, but back within half its farthest: no fault
    assert rule(0.1) is None and "cf01" not in f.straying and any("back within" in m for m in said)
    assert "more than 3 x" in rule(1.0)                                   # far off: at once


def test_a_pair_closer_than_the_separation_lands_everyone(tmp_path):
    """cf01 pushed 0.4 m onto cf02 (0.5 m apart) just after the loop began: the next latch sees the
    pair closer than the separation and everyone lands, both named. Bug: the re-aim rule alone (a
    pushed drone given 1.5 s to come back, even onto another)."""
    from drake_mfc.core.errors import UploadError

    with pytest.raises(UploadError) as e:
        closed(tmp_path, n=3, epochs=4, faults={"cf01": Faults(push_after=0.3, push=(0.4, 0.0, 0.0))})
    faults = e.value.flight.faults
    assert "came" in faults.get("cf01", "") and "cf02" in faults["cf01"] and "separation" in faults.get("cf02", "")


# -- a drone that must leave lands alone, the loop flies on with N-1 (issue 46, section 3) -----
def test_a_drone_below_voltage_critical_lands_alone_and_the_others_fly_on(tmp_path):
    """cf02's battery reads 3.5 V (below its type's voltage_critical 3.7 V) 1.5 s into the loop: after
    BATTERY_CRITICAL_S it is told to land alone, is sent no go_to after that, and is stopped; the three
    others keep getting commands to the end, the decisions from then on come from the histogram of the
    three, and everyone is seen landed. Bugs: the battery only reported (flown to the end); everyone
    landed; its go_tos still sent after it left; the histogram still counting it."""
    from drake_mfc.flight.lab.closedloop import replay

    s, b, (fl, rec), lines = closed(tmp_path, n=4, epochs=6,
                                    faults={"cf02": Faults(battery_after=1.5, battery_low=3.5)})
    assert fl.ok and fl.outcome == "done", (fl.faults, lines)
    assert set(fl.left) == {"cf02"} and "voltage_critical 3.7" in fl.left["cf02"]
    assert any("cf02 leaves the swarm" in m and "3 of 4" in m for m in lines)
    kinds = b["cf02"].kinds()
    assert "stop" in kinds[kinds.index("land"):] and kinds.count("land") == 1   # landed once, then stopped
    # the rounds after it left latch it out of the swarm; from then on only the three get commands
    left_round = next(i for i, m in enumerate(rec.flying) if m[1] == 0)
    assert all(m == [1, 0, 1, 1] for m in rec.flying[left_round:])
    # (round 0's command comes before the first latch: latch k is followed by command k + 1)
    assert rec.accepted[left_round] == 4 and len(rec.accepted) - left_round > 10
    assert all(1 <= a <= 3 for a in rec.accepted[left_round + 1:])
    assert b["cf02"].go_tos <= left_round + 1 < min(b[n].go_tos for n in ("cf01", "cf03", "cf04")) - 10
    assert all(v is True for v in fl.landed_state.values()), fl.landed_state
    d = rec.as_dict()
    assert replay(s, d) == pytest.approx(rec.moves, abs=1e-9)
    again = replay(s, {**d, "flying": [[1, 1, 1, 1]] * len(d["flying"])})
    epoch_left = (left_round + 1) * rec.period / s.avoidance.dt
    k = int(np.ceil(epoch_left - 1e-9))
    assert k < s.horizon and np.abs(again[k:] - rec.moves[k:]).max() > 1e-6
    assert again[:k] == pytest.approx(rec.moves[:k], abs=1e-12)


def test_the_fleet_minimum_lands_everyone(tmp_path):
    """With flight.fleet_minimum 1.0 a drone that must leave lands everyone, the drone named with the
    minimum. Bug: the minimum not checked (or checked against the fleet before the drone left)."""
    from drake_mfc.core.errors import UploadError

    strict = FAST.merged({"flight": {"fleet_minimum": 1.0}})
    with pytest.raises(UploadError) as e:
        closed(tmp_path, n=3, epochs=5, arena=strict, faults={"cf01": Faults(battery_after=1.0, battery_low=3.5)})
    fl = e.value.flight
    assert fl.told_to_land and "fleet_minimum 1" in fl.faults["cf01"] and "2 of 3" in fl.faults["cf01"]
    assert not fl.left


def test_a_battery_above_voltage_critical_flies_on(tmp_path):
    """3.75 V in flight (above 3.7 V): nobody leaves. Bug: the comparison flipped or the warning level used."""
    s, b, (fl, rec), lines = closed(tmp_path, n=3, epochs=3,
                                    faults={"cf01": Faults(battery_after=0.5, battery_low=3.75)})
    assert fl.ok and not fl.left, (fl.faults, lines)


def test_the_open_loop_lands_everyone_for_a_battery_below_voltage_critical():
    """Open loop (its plans checked against each other, none re-aimed): a drone whose battery stays below
    voltage_critical for BATTERY_CRITICAL_S is a fault for everyone; a dip shorter than that is not."""
    from types import SimpleNamespace

    from drake_mfc.flight.lab.phases import BATTERY_CRITICAL_S, Flight, battery_critical

    t = [0.0]
    fleet = fleet_of_types()
    f = SimpleNamespace(fleet=fleet, rehearse=False, low_since={}, clock=SimpleNamespace(monotonic=lambda: t[0]))
    assert battery_critical(f, "cf01", "trajectory", {"pm.vbat": 3.5}) is None       # the dip starts
    t[0] = BATTERY_CRITICAL_S - 0.05
    assert battery_critical(f, "cf01", "trajectory", {"pm.vbat": 3.6}) is None
    assert battery_critical(f, "cf01", "trajectory", {"pm.vbat": 3.8}) is None       # back up: forgotten
    t[0] = 5.0
    assert battery_critical(f, "cf01", "trajectory", {"pm.vbat": 3.5}) is None
    t[0] = 5.0 + BATTERY_CRITICAL_S
    why = battery_critical(f, "cf01", "trajectory", {"pm.vbat": 3.5})
    assert "3.50 V below" in why and "voltage_critical 3.7" in why
    assert Flight.battery_fault(None, "cf01", "trajectory", why) == why               # open loop: a fault
    assert battery_critical(f, "cf01", "landing", {"pm.vbat": 3.5}) is None          # landing anyway


def fleet_of_types():
    from drake_mfc.flight.config import Fleet

    return Fleet.load(ROOT / "flight/crazyflies.yaml")


# -- the command path leads with the field's velocity (issue 46, section 2) -----------------
def test_the_hosts_linear_piece_is_what_the_emulator_flies_and_moves_at_the_fields_velocity():
    """The host's check of a linear go_to (Commander, from the setpoint it holds) predicts the emulator's
    setpoint over the whole piece, and that setpoint moves at the commanded velocity from the first
    instant (the diagram's plant answers the field at once). Bugs: the smooth piece predicted for a
    linear one; the linear flag not packed; the velocity from the estimate instead of the setpoint."""
    from drake_mfc.flight.lab.closedloop import Commander
    from drake_mfc.flight.lab.radio import hl_go_to

    clock, d = hovering()
    arena = FAST
    cm = Commander(["cf"], arena, np.array([[0.0, 0.0, 1.0]]), d.now())
    vel = np.array([0.3, -0.2, 0.0])
    target = np.array([[0.0, 0.0, 1.0]]) + vel * 0.5
    t = d.now()
    ok, dur = cm.propose(t, target, durations=(0.5,), linear=np.array([True]))
    assert ok[0] and dur[0] == 0.5
    assert d._hl_command(12, hl_go_to(target[0], 0.5, linear=True)) == 0
    for dt in (0.0, 0.1, 0.3, 0.5, 0.7):
        clock.sleep(t + dt - d.now())
        # (the packet carries float32: micrometres)
        assert d._setpoint(d.now())[0] == pytest.approx(cm.setpoint_of(0, d.now()), abs=1e-6)
    # constant velocity: the field's from the first instant, then at rest on the target
    p, v, _ = evaluate(cm.coeffs[0], 0.5, [0.0, 0.25, 0.5])
    assert v == pytest.approx(np.tile(vel, (3, 1)), abs=1e-9)
    assert cm.setpoint(t + 1.0, 1)[0] == pytest.approx([0, 0, 0])


def test_a_linear_go_to_is_refused_for_old_firmware_and_a_jump_in_velocity_falls_back(tmp_path):
    """Protocol 7 has no linear go_to (cflib refuses it too); the check refuses a linear piece whose
    velocity jumps by more than a_max x a round, which the loop then sends smooth."""
    from drake_mfc.flight.lab.closedloop import COMMAND_PERIOD_S, Commander
    from drake_mfc.flight.lab.radio import hl_go_to

    with pytest.raises(ValueError, match="protocol 8"):
        hl_go_to([0, 0, 1], 0.5, protocol=7, linear=True)
    assert hl_go_to([0, 0, 1], 0.5, protocol=7)[0] == 4                     # COMMAND_GO_TO, smooth
    assert hl_go_to([0, 0, 1], 0.5, linear=True)[3] == 1                    # GO_TO_2's linear byte
    cm = Commander(["a"], FAST, np.array([[0.0, 0.0, 1.0]]), 0.0)
    jump = FAST.a_max * COMMAND_PERIOD_S
    ok, _ = cm.propose(0.0, np.array([[(jump + 0.05) * 0.5, 0.0, 1.0]]), durations=(0.5,),
                       linear=np.array([True]), record=False)
    assert not ok[0] and "changes the velocity" in cm.last_refused[0] and not cm.refused
    ok, _ = cm.propose(0.0, np.array([[(jump - 0.05) * 0.5, 0.0, 1.0]]), durations=(0.5,), linear=np.array([True]))
    assert ok[0]


def test_the_closed_loop_sends_linear_go_tos_and_protocol_7_flies_smooth(tmp_path):
    s, b, (fl, rec), lines = closed(tmp_path, n=3, epochs=3)
    assert fl.ok and sum(rec.linear) > 0.8 * sum(rec.accepted)
    for n, e in rec.tracking.items():
        assert e[:, 1].max() < 0.02                                         # the twin flies the predicted setpoint
    (tmp_path / "old").mkdir()
    s, b, (fl, rec), lines = closed(tmp_path / "old", n=3, epochs=3, protocol_version=7)
    assert fl.ok and sum(rec.linear) == 0 and sum(rec.accepted) > 0


# -- the lagging drone and the drifting estimate (the emulator's faults) ----------------------
def test_a_weak_motor_trails_a_moving_setpoint_and_holds_a_still_one():
    clock, d = hovering(Faults(weak_after=0.0, weak=0.5))
    from drake_mfc.flight.lab.radio import hl_go_to

    d._hl_command(12, hl_go_to([2.0, 0.0, 1.0], 4.0, linear=True))      # 0.5 m/s
    clock.sleep(2.0)
    sp = d._setpoint(d.now())[0]
    lag = sp[0] - d.true_pos[0]
    assert sp[0] == pytest.approx(1.0, abs=0.01) and 0.2 < lag < 0.5          # half speed, closing slowly
    assert "weak motor" in d.kinds()
    clock.sleep(12.0)                                                        # held at the target: it arrives
    assert abs(d.true_pos[0] - 2.0) < 0.05


def test_a_drifting_estimate_looks_on_track_while_the_body_walks_away():
    clock, d = hovering(Faults(estimate_drift_after=0.0, estimate_drift_speed=0.1))
    from drake_mfc.flight.lab.radio import hl_go_to

    d._hl_command(12, hl_go_to([0.0, 0.0, 1.0], 1.0))
    clock.sleep(3.0)
    assert abs(d.estimate[0]) < 0.03                                         # the estimate on its setpoint
    assert d.true_pos[0] < -0.2                                              # the body ~0.3 m the other way


def test_the_fleet_plant_counts_only_the_drones_still_flying(tmp_path):
    """The histogram the policy reads, and the ``flying`` port, latch who is still in the swarm."""
    import torch
    from pydrake.systems.analysis import Simulator

    from drake_mfc.flight.lab.closedloop import FleetPlant
    from drake_mfc.scenario import Scenario

    s = Scenario(task="aggregation", agents=3, steps=2).with_options(c_rep=0.01)
    x = np.array([[-1.5, -1.5], [1.5, 1.5], [1.6, 1.4]])
    flying = np.array([True, False, True])
    plant = FleetPlant(s, 0.4, lambda: x, lambda *a: None, flying=lambda: flying)
    sim = Simulator(plant)
    ctx = sim.get_mutable_context()
    plant.set_positions(ctx, x)
    plant.GetInputPort("velocities").FixValue(ctx, np.zeros(6))
    plant.GetInputPort("min_distance").FixValue(ctx, np.array([1.0]))
    plant.GetInputPort("step_stats").FixValue(ctx, np.zeros(2))
    assert plant.GetOutputPort("flying").Eval(ctx).tolist() == [1, 1, 1]        # all, before the first latch
    sim.AdvanceTo(0.4)
    h = plant.GetOutputPort("histogram").Eval(ctx)
    want = s.space.histogram(torch.from_numpy(x[[0, 2]][None].copy()))[0].numpy()
    assert h == pytest.approx(want) and plant.GetOutputPort("flying").Eval(ctx).tolist() == [1, 0, 1]


def test_the_linear_setpoint_follows_a_fast_field_at_a_max():
    """A hovering drone whose field asks for 1 m/s at once: the linear command goes out at the velocity a_max
    allows in a round (0.95 x a_max x the round), not refused into a smooth piece that brakes from its motion."""
    from types import SimpleNamespace

    from drake_mfc.flight.lab.closedloop import (COMMAND_PERIOD_S, LINEAR_DURATION_S, ClosedLoop, ClosedLoopRecord,
                                                 Commander)
    from drake_mfc.scenario import Scenario

    sent = []
    link = SimpleNamespace(go_to=lambda target, duration, linear=False: sent.append((target, duration, linear)))
    clock = SimpleNamespace(monotonic=lambda: 10.0)
    names = ["a", "b"]
    start = np.array([[-1.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    loop = SimpleNamespace(arena=FAST, scenario=Scenario(task="aggregation", agents=2), names=names,
                           spu=FAST.seconds_per_unit, f=SimpleNamespace(clock=clock, links={"a": link, "b": link},
                                                                        straying={}),
                           commander=Commander(names, FAST, start, 10.0), feed_forward=np.array([True, True]),
                           flying=np.array([True, True]), record=ClosedLoopRecord(0.4, 0), _t_latch=10.0)
    x = FAST.to_swarm(start)
    v = np.array([[1.0, 0.0], [0.0, 0.0]]) * FAST.seconds_per_unit / FAST.metres_per_unit     # 1 m/s, and still
    ClosedLoop._command(loop, 0.0, x, v)
    (ta, da, la), (tb, db, lb) = sent
    room = 0.95 * FAST.a_max * COMMAND_PERIOD_S
    assert la and lb and da == LINEAR_DURATION_S
    assert ta == pytest.approx(start[0] + [room * LINEAR_DURATION_S, 0, 0], abs=1e-9)
    assert tb == pytest.approx(start[1], abs=1e-9)
