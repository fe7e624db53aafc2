"""Closed loop (issue 42): the firmware's go_to as the emulator flies it and the host predicts
it, the fleet in the diagram's plant's place, the checked commands, the flight end to end."""
from __future__ import annotations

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


def closed(tmp_path, n=4, epochs=4, faults=None, seed=3, arena=FAST):
    """Set-up (no trajectories) and a closed-loop formation on ``n`` twin drones."""
    from drake_mfc.flight.lab.closedloop import fly_closed_loop, hover_plan
    from drake_mfc.flight.lab.upload import upload
    from drake_mfc.flight.planning.plan import plan_scenario
    from drake_mfc.flight.twin.backend import TwinBackend
    from drake_mfc.scenario import Scenario

    fleet = fleet_of(tmp_path, n)
    s = plan_scenario(Scenario.load(ROOT / "diagrams/formation.yaml"), arena, fleet, epochs, control=None)
    plan = hover_plan(fleet, arena, s.horizon * s.avoidance.dt * arena.seconds_per_unit, s, seed)
    b = TwinBackend(fleet, faults or {})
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
