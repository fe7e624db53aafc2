"""Flight: Poly4D fit and checks, plans, MCAP round trip, emulator and upload."""
import dataclasses
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import free_udp_block

from drake_mfc.cli import main
from drake_mfc.core.errors import ConfigError, PlanError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import PlanFileError, read_plan, write_plan
from drake_mfc.flight.planning.plan import check_plan, make_plan, piece_layout
from drake_mfc.flight.planning.poly import PIECE_BYTES, PiecewisePoly, fit_piecewise
from drake_mfc.flight.twin.emulator import EmulatedCrazyflie, EmulatedFleet
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
ARENA = Arena.load(ROOT / "flight/arena.yaml")
FLEET = Fleet.load(ROOT / "flight/crazyflies.yaml")
FLIGHT = ROOT / "diagrams/moving_gaussian_flight.yaml"


def poly_of(fn, durations, axes=2, **kw):
    durations = np.asarray(durations, float)
    t = np.linspace(0, durations.sum(), 2001)
    c = fit_piecewise(t, fn(t), durations, **kw)
    full = np.zeros((len(durations), 4, 8))
    full[:, :axes] = c
    return PiecewisePoly(durations, full), t


# -- fit ---------------------------------------------------------------------
def rest_poly(T: float):
    """The degree-7 polynomial on [0, T] whose velocity is t^3 (T - t)^3 / T^6:
    velocity, acceleration and jerk zero at both ends (rises by T / 140)."""
    from numpy.polynomial import Polynomial

    return (Polynomial([0, 0, 0, 1]) * Polynomial([T, -1]) ** 3 / T ** 6).integ()


def test_fit_reproduces_a_known_polynomial_across_pieces_with_rest_ends():
    T = 6.0
    g = rest_poly(T)            # degree 7, at rest through jerk at both ends: what the default fit can reproduce
    f = lambda t: np.stack([2e-2 * g(t), 0.5 + 4e-3 * g(t)], axis=1)
    pp, t = poly_of(f, [2.0, 2.0, 2.0], start_rest=True, end_rest=True)
    assert np.abs(pp.evaluate(t)[:, :2] - f(t)).max() < 1e-8
    # every piece is the same global polynomial: continuous through jerk at the joints
    for k in range(4):
        for j in (2.0, 4.0):
            assert np.allclose(pp.evaluate([j - 1e-9], k), pp.evaluate([j], k), atol=1e-6)


@pytest.mark.parametrize("continuity", [2, 3, 4])
def test_fit_joints_are_continuous_to_the_order_asked_and_ends_at_rest_on_rough_data(continuity):
    """Continuous through ``continuity`` (2: acceleration, 3: jerk, the arena's
    default, 4: snap) and not beyond (rough data: the next derivative jumps),
    those derivatives zero at both ends."""
    rng = np.random.default_rng(0)
    t = np.linspace(0, 8, 801)
    y = np.cumsum(rng.normal(0, 0.02, size=(801, 2)), axis=0)
    c = fit_piecewise(t, y, np.full(4, 2.0), start_rest=True, end_rest=True, continuity=continuity)
    full = np.zeros((4, 4, 8))
    full[:, :2] = c
    pp = PiecewisePoly(np.full(4, 2.0), full)
    for k in range(continuity + 2):
        jumps = []
        for j in (2.0, 4.0, 6.0):
            a, b = pp.evaluate([j - 1e-10], k), pp.evaluate([j], k)
            jumps.append(np.abs(a - b).max() / max(1, np.abs(b).max()))
        assert (max(jumps) < 1e-6) == (k <= continuity), (k, jumps)
    assert np.allclose(pp.evaluate([0.0])[0, :2], y[0], atol=1e-9)          # starts exactly at the first sample
    for k in range(1, continuity + 1):
        assert np.abs(pp.evaluate([0.0, 8.0], k)).max() < 1e-8
    assert np.abs(pp.evaluate([0.0, 8.0], continuity + 1)).max() > 1e-6
    with pytest.raises(ValueError, match="continuity"):
        fit_piecewise(t, y, np.full(4, 2.0), continuity=5)


def test_the_default_plans_jerk_is_continuous_at_every_joint_in_both_formats(plan):
    """The firmware turns the trajectory's jerk into the rate setpoint: at every
    joint, and where the trajectory takes over from hover and hands back, the
    flown pieces' jerk does not jump (Poly4D: float32 coefficients; compressed:
    the control points' millimetre rounding leaves a small step)."""
    def worst_jump(polys):
        out = 0.0
        for poly in polys:
            for b in poly.starts[1:]:
                a, c = poly.evaluate([b - 1e-7], 3)[0, :3], poly.evaluate([b + 1e-7], 3)[0, :3]
                out = max(out, float(np.linalg.norm(a - c)))
        return out

    assert plan.trajectory_format == "poly4d" and ARENA.fit_continuity == "auto"
    assert plan.arena.fit_continuity == "jerk" and plan.continuity_reason == "continuous through jerk"
    assert worst_jump(plan.polys) < 0.01                 # was 13.0 m/s^3 with acceleration continuity
    for poly in plan.polys:
        assert np.abs(poly.evaluate([0.0, poly.duration], 3)[:, :3]).max() < 0.01
    comp = make_plan(Scenario.load(FLIGHT), ARENA.merged({"trajectory_format": "compressed",
                                                          "closed_loop": {"enabled": False}}), FLEET, epochs=20)
    assert comp.trajectory_format == "compressed" and worst_jump(comp.polys) < 0.5
    rough = make_plan(Scenario.load(FLIGHT), ARENA.merged({"fit_continuity": "acceleration",
                                                           "closed_loop": {"enabled": False}}), FLEET, epochs=20)
    assert worst_jump(rough.polys) > 1.0                 # the check above can fail
    with pytest.raises(ConfigError, match="fit_continuity"):
        ARENA.merged({"fit_continuity": "crackle"})


def test_auto_continuity_falls_back_to_acceleration_only_where_that_alone_passes():
    """``fit_continuity: auto``: jerk-continuous pieces where they pass every check;
    where they fail one the acceleration-continuous fit passes (here the fit
    tolerance, set between the two fits' errors), those, saying why; where both
    fail, the jerk plan's refusal."""
    base = ARENA.merged({"closed_loop": {"enabled": False}})
    err = {c: make_plan(Scenario.load(FLIGHT), base.merged({"fit_continuity": c}), FLEET,
                        epochs=12).margins["fit_error"]["value"] for c in ("acceleration", "jerk")}
    assert err["acceleration"] < err["jerk"]
    between = base.merged({"fit_tolerance": (err["acceleration"] + err["jerk"]) / 2})
    p = make_plan(Scenario.load(FLIGHT), between, FLEET, epochs=12)
    assert p.arena.fit_continuity == "acceleration" and "failed fit_error" in p.continuity_reason
    assert make_plan(Scenario.load(FLIGHT), base, FLEET, epochs=12).arena.fit_continuity == "jerk"
    with pytest.raises(PlanError) as e:
        make_plan(Scenario.load(FLIGHT), base.merged({"fit_tolerance": err["acceleration"] / 2}), FLEET, epochs=12)
    assert e.value.plan.arena.fit_continuity == "jerk" and any("fit_error" in r for r in e.value.report)


def test_one_sample_evaluation_is_the_vectorised_one():
    """PiecewisePoly.at (the watch loop's and the emulated drones' per-tick path)
    gives evaluate's numbers at any time, each derivative, clamped at both ends and
    at piece joints."""
    rng = np.random.default_rng(3)
    p = PiecewisePoly(rng.uniform(0.3, 2.0, 7), rng.normal(size=(7, 4, 8)))
    ts = np.concatenate([rng.uniform(-1.0, p.duration + 1.0, 300), p.starts, [p.duration, 0.0]])
    for d in range(4):
        got = np.array([p.at(t, d) for t in ts])
        assert np.allclose(got, p.evaluate(ts, d), rtol=1e-12, atol=1e-9)


def test_poly4d_bytes_and_csv_round_trip():
    pp, _ = poly_of(lambda t: np.stack([np.sin(t), np.cos(t)], 1), [1.5, 2.5], start_rest=False, end_rest=False)
    pp = pp.as_float32()
    b = pp.pack()
    assert len(b) == 2 * PIECE_BYTES == 264
    vals = struct.unpack("<33f", b[:132])
    assert vals[-1] == 1.5 and np.allclose(vals[:8], pp.coeffs[0, 0])   # x^0..x^7, then y, z, yaw, duration
    assert PiecewisePoly.unpack(b).pack() == b
    csv = pp.to_csv()
    assert csv.splitlines()[0].startswith("Duration,x^0,x^1") and csv.splitlines()[0].endswith("yaw^7")
    assert PiecewisePoly.from_csv(csv).as_float32().pack() == b


# -- checks --------------------------------------------------------------------
def const(x, y, z=1.0, dur=2.0, pieces=1):
    c = np.zeros((pieces, 4, 8))
    c[:, 0, 0], c[:, 1, 0], c[:, 2, 0] = x, y, z
    return PiecewisePoly(np.full(pieces, dur), c)


def failing(checks):
    return {c.name: c for c in checks if not c.ok}


def test_checks_pass_a_good_plan_and_name_each_violation():
    a = ARENA
    assert failing(check_plan([const(0, 0), const(1, 0)], ["a", "b"], a)) == {}
    bad = failing(check_plan([const(0, 0), const(0.2, 0)], ["a", "b"], a))
    assert set(bad) == {"separation"} and bad["separation"].where == "a-b"
    assert abs(bad["separation"].value - 0.2) < 1e-9
    fast = const(0, 0)
    fast.coeffs[0, 0, 1] = 2.0                                  # 2 m/s along x
    bad = failing(check_plan([fast, const(0, 1.5)], ["f", "s"], a))
    assert "speed" in bad and bad["speed"].where == "f" and abs(bad["speed"].value - 2.0) < 1e-9
    acc = const(0, 0)
    acc.coeffs[0, 0, 2] = 1.5                                   # x = 1.5 t^2: 3 m/s^2
    bad = failing(check_plan([acc], ["a"], a))
    assert "acceleration" in bad and abs(bad["acceleration"].value - 3.0) < 1e-9
    bad = failing(check_plan([const(2.5, 0)], ["out"], a))
    assert set(bad) == {"bounds"} and abs(bad["bounds"].value - 0.2) < 1e-9
    bad = failing(check_plan([const(0, 0, pieces=32)], ["long"], a))
    assert set(bad) == {"memory"} and bad["memory"].value == 32 * PIECE_BYTES
    ref_t = np.linspace(0, 2, 201)
    ref = np.zeros((201, 1, 3))
    ref[:, 0, 2] = 1.0
    ref[100, 0, 0] = 0.3
    bad = failing(check_plan([const(0, 0)], ["fit"], a, ref_t, ref))
    assert set(bad) == {"fit_error"} and abs(bad["fit_error"].when - 1.0) < 1e-9


def test_a_plan_that_cannot_fit_the_memory_is_refused_with_the_count():
    with pytest.raises(PlanError, match="needs 50 Poly4D pieces.*compressed"):
        piece_layout(ARENA, 100, 2.0, "poly4d")
    assert len(piece_layout(ARENA, 62, 2.0, "poly4d")) == 31
    assert len(piece_layout(ARENA, 100, 2.0, "compressed")) == 50


# -- plans ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def plan(default_plan):
    return default_plan


@pytest.mark.long(10)
def test_default_plan_passes_and_starts_where_each_drone_stands(plan):
    assert plan.ok and len(plan.polys) == 10 and plan.polys[0].n_pieces == 30
    start = np.array([p.evaluate([0.0])[0, :3] for p in plan.polys])
    want = FLEET.initial_positions.copy()
    want[:, 2] = ARENA.altitude
    assert np.abs(start - want).max() < 1e-6
    m = plan.margins
    assert m["separation"]["value"] >= ARENA.separation.horizontal
    assert m["speed"]["value"] <= ARENA.v_max and m["acceleration"]["value"] <= ARENA.a_max
    assert m["fit_error"]["value"] <= ARENA.fit_tolerance
    # the simulation is the Drake diagram with the arena's speed limit: it never exceeds it
    # (in the swarm's own clock: the ramps only slow it down)
    from drake_mfc.flight.planning.plan import warp
    _, sigma = warp(ARENA, plan.epochs * plan.scenario.avoidance.dt * ARENA.seconds_per_unit)
    v = np.linalg.norm(np.diff(plan.positions, axis=0), axis=2) / np.diff(sigma(plan.times))[:, None]
    assert v.max() <= ARENA.speed_margin * ARENA.v_max + 1e-6


def test_failing_plan_is_refused_with_a_report_and_no_file(tmp_path):
    # a limit that only the fitted pieces break (the standing fleet and the simulation pass):
    # the refusal must come after the simulation, from the checks, and leave no file
    arena = tmp_path / "arena.yaml"
    d = ARENA.to_dict()
    d["j_max"] = 2.0
    d["closed_loop"]["enabled"] = False
    arena.write_text(yaml.safe_dump(d))
    out = tmp_path / "p.mcap"
    assert main(["plan", str(FLIGHT), "--arena", str(arena), "--fleet", str(ROOT / "flight/crazyflies.yaml"),
                 "--out", str(out), "--quiet", "--epochs", "8"]) == 2
    assert not out.exists() and not out.with_suffix(".png").exists()
    with pytest.raises(PlanError) as e:
        make_plan(Scenario.load(FLIGHT), Arena.from_dict(d), FLEET, epochs=8)
    assert [r for r in e.value.report if r.startswith("jerk: cf") and "violated by" in r]
    assert "standing" not in str(e.value) and "unstable" not in str(e.value)


def test_plan_refuses_an_unstable_simulation():
    s = Scenario.load(FLIGHT)
    s = s.replace(avoidance=dataclasses.replace(s.avoidance, c_rep=5.0))
    arena = dataclasses.replace(ARENA, speed_margin=1.0, seconds_per_unit=20.0)   # a lax limit: 40 units/s
    with pytest.raises(PlanError, match="numerically unstable"):
        make_plan(s, arena, FLEET, epochs=2)


def test_mcap_round_trip(plan, tmp_path):
    out = tmp_path / "plan.mcap"
    write_plan(plan, out)
    pf = read_plan(out)
    assert pf.names == FLEET.names
    for name, poly in zip(plan.names, plan.polys):
        assert pf.polys[name].pack() == poly.pack()
        poses = pf.poses[name]
        assert np.diff(poses[:, 0]).max() <= 0.1 + 1e-9                 # 10 Hz or finer
        assert np.abs(poly.evaluate(poses[:, 0])[:, :3] - poses[:, 1:]).max() < 1e-9
        i = plan.names.index(name)
        sim = np.stack([np.interp(poses[:, 0], plan.times, plan.positions[:, i, a]) for a in range(3)], axis=1)
        assert np.abs(sim - poses[:, 1:]).max() <= ARENA.fit_tolerance
    assert pf.margins["pieces_per_drone"] == 30
    from mcap.reader import make_reader
    with open(out, "rb") as f:
        r = make_reader(f)
        topics = {c.topic: r.get_summary().schemas[c.schema_id].name for c in r.get_summary().channels.values()}
        names = [a.name for a in r.iter_attachments()]
    assert topics["/cf01/trajectory"] == "crazyflie_interfaces/msg/TrajectoryPolynomialPiece"
    assert topics["/cf01/pose"] == "geometry_msgs/msg/PoseStamped" and topics["/cf01/path"] == "nav_msgs/msg/Path"
    assert "cf10.csv" in names


@pytest.mark.parametrize("where", [0.3, 0.5, 0.7, "truncate"])
def test_corrupt_or_truncated_mcap_is_a_clear_error(plan, tmp_path, where):
    out = tmp_path / "plan.mcap"
    write_plan(plan, out)
    data = bytearray(out.read_bytes())
    if where == "truncate":
        data = data[: len(data) // 2]
    else:
        k = int(len(data) * where)
        data[k:k + 8] = bytes(b ^ 0xA5 for b in data[k:k + 8])
    out.write_bytes(bytes(data))
    with pytest.raises(PlanFileError, match="plan"):
        read_plan(out)
    assert main(["upload", str(out), "--quiet"]) == 2


# -- fleet and arena files ---------------------------------------------------------
def test_fleet_file_is_crazyswarm2_format(tmp_path):
    f = tmp_path / "crazyflies.yaml"
    f.write_text(yaml.safe_dump({
        "robots": {"cf1": {"enabled": True, "uri": "radio://0/80/2M/E7E7E7E701", "initial_position": [0, 0, 0],
                           "type": "cf21"},
                   "cf2": {"enabled": False, "uri": "radio://0/80/2M/E7E7E7E702", "initial_position": [1, 0, 0],
                           "type": "cf21"}},
        "robot_types": {"cf21": {"motors": "default"}}, "all": {"firmware_params": {}}}))
    fl = Fleet.load(f)
    assert fl.names == ["cf1"]
    with pytest.raises(ConfigError, match="robots.cf1.initial_position"):
        Fleet.from_dict({"robots": {"cf1": {"enabled": True, "uri": "udp://127.0.0.1:1", "initial_position": [0, 0]}}})
    with pytest.raises(ConfigError, match="robots.b.uri"):
        Fleet.from_dict({"robots": {n: {"uri": "udp://127.0.0.1:1", "initial_position": [0, 0, 0]} for n in "ab"}})


def test_arena_validation_names_the_field():
    with pytest.raises(ConfigError, match="min_separation"):
        Arena.from_dict({"min_separation": 0.1})
    with pytest.raises(ConfigError, match="v_max"):
        Arena.from_dict({"v_max": -1})
    with pytest.raises(ConfigError, match="one of the keys"):
        Arena.from_dict({"vmax": 1})
    assert Arena.from_dict(ARENA.to_dict()) == ARENA


def test_every_arena_setting_is_one_field_of_a_section_with_its_check():
    """The arena is nested sections whose fields are the file's keys: the shipped
    file round-trips through them, every leaf of it is a
    field, and a bad value of any leaf is refused naming ``section.key`` (a
    section's check left out, or a key renamed on one side, fails here)."""
    import dataclasses

    import yaml

    data = yaml.safe_load((ROOT / "flight/arena.yaml").read_text())
    arena = Arena.from_dict(data)
    assert arena.to_dict() == data
    for key, value in data.items():
        if isinstance(value, dict):
            sec = getattr(arena, key)
            assert dataclasses.is_dataclass(sec) and [f.name for f in dataclasses.fields(sec)] == list(value), key
            for leaf in value:
                with pytest.raises(ConfigError, match=rf"^{key}\.{leaf}(\[0\])?: "):
                    bad = "x" if leaf != "enabled" else 2
                    Arena.from_dict({**data, key: {**value, leaf: bad if not isinstance(value[leaf], list)
                                                   else ["x", 0, 0]}})
            with pytest.raises(ConfigError, match=rf"^{key}: .*a mapping with the keys {', '.join(value)}$"):
                Arena.from_dict({**data, key: {**value, "no_such_key": 1}})
    # limits between sections stay checked
    with pytest.raises(ConfigError, match="closed_loop.max_tracking_error.*flight.tracking_tolerance"):
        arena.merged({"closed_loop": {"max_tracking_error": 0.4}})
    assert arena.merged({"takeoff": {"duration": 1.5}}).takeoff.duration == 1.5 and arena.takeoff.duration == 3.0
    # a 0.1 script's flat names still read, with a warning
    with pytest.warns(DeprecationWarning, match="closed_loop.max_motor"):
        assert arena.closed_loop_max_motor == arena.closed_loop.max_motor
    with pytest.raises(AttributeError):
        arena.closed_loop_no_such_setting


def test_emulator_binds_loopback_only():
    with pytest.raises(ConfigError, match="loopback"):
        EmulatedFleet([("cf01", "udp://0.0.0.0:29920")])
    d = EmulatedCrazyflie("x", free_udp_block(1))
    try:
        assert d._sock.getsockname()[0] == "127.0.0.1"
    finally:
        d.close()


def test_emulate_command_runs_and_records(tmp_path):
    rec = tmp_path / "rec.json"
    assert main(["emulate", "--drones", "2", "--base-port", str(free_udp_block(2)), "--duration", "0.3", "--record", str(rec)]) == 0
    assert rec.exists()


def test_a_separation_refusal_says_what_would_fix_it():
    from drake_mfc.flight.config import Arena
    from drake_mfc.flight.planning.plan import Check, remedies

    arena = Arena.load(ROOT / "flight/arena.yaml")
    bad = Check("separation", 0.2, arena.separation.horizontal, "cf1-cf2", 3.0, False)
    hint = remedies([bad], arena, c_rep=0.03)
    assert len(hint) == 1 and "avoidance.c_rep, now 0.03" in hint[0] and "initial_position" in hint[0]
    assert f"separation.horizontal (now {arena.separation.horizontal:g} m)" in hint[0]
    for name in ("flown_separation", "separation_budget"):
        assert remedies([Check(name, 0.2, 0.3, "cf1-cf2", 3.0, False)], arena)
    # a limit broken says which setting moves it and by how much (speed scales as 1/time)
    speed = remedies([Check("speed", 2.0, 1.0, "cf1", 3.0, False)], arena)
    assert len(speed) == 1 and "seconds_per_unit from 0.5 to 1 " in speed[0] and "v_max from 1 to 2" in speed[0]
    accel = remedies([Check("acceleration", 4.0, 2.0, "cf1", 3.0, False)], arena)
    assert "seconds_per_unit from 0.5 to 0.708 " in accel[0]     # 1/time^2, rounded up


def test_a_failing_plan_is_refused_with_what_would_fix_it(tmp_path, capsys):
    """The whole path: drake-mfc plan on an arena whose separation the planned
    swarm cannot keep (0.48 m; its closest pair is 0.459 m) exits 2, names the
    pair and the remedy, and writes no file."""
    from drake_mfc.cli import main

    arena = (ROOT / "flight" / "arena.yaml").read_text().replace("horizontal: 0.3 ", "horizontal: 0.48 ")
    assert "horizontal: 0.48 " in arena
    (tmp_path / "arena.yaml").write_text(arena)
    out = tmp_path / "p.mcap"
    rc = main(["plan", str(ROOT / "diagrams" / "moving_gaussian_flight.yaml"), "--arena", str(tmp_path / "arena.yaml"),
               "--fleet", str(ROOT / "flight" / "crazyflies.yaml"), "--epochs", "20", "--no-check", "--out", str(out),
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "nothing was written" in err and "separation: cf07-cf08" in err and "limit >= 0.48 m" in err
    assert "to keep the drones further apart" in err and "now 0.48 m" in err and "avoidance.c_rep, now 0.03" in err
    assert not out.exists() and not out.with_suffix(".png").exists()


@pytest.mark.long(15)
def test_c_rep_auto_finds_the_smallest_repulsion_that_keeps_the_drones_apart(tmp_path, capsys):
    """Too weak a field (0.001) fails only the separation checks: the search doubles
    until every check passes, bisects to 10%, and the plan is that repulsion's;
    a bracket's lower end failed. Other failures, or no repulsion that closes it
    within the doublings, are refused with the report."""
    from drake_mfc.core.errors import PlanError
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import plan_smallest_repulsion

    arena = Arena.load(ROOT / "flight/arena.yaml").merged({"c_rep_min": 0.001})
    fleet = Fleet.load(ROOT / "flight/crazyflies.yaml")
    weak = Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml").with_options(c_rep=0.001)
    plan, tried = plan_smallest_repulsion(weak, arena, fleet, epochs=12, closed_loop=False)
    c = plan.scenario.avoidance.c_rep
    assert plan.ok and tried[0] == (0.001, "separation fails") and (c, "passes") in tried
    below = max(v for v, what in tried if what == "separation fails")
    assert below < c <= below * 1.1 + 1e-12 and all(what == "passes" for v, what in tried if v > c)
    with pytest.raises(PlanError, match="no repulsion up to c_rep 0.002"):
        plan_smallest_repulsion(weak, arena, fleet, epochs=12, closed_loop=False, doublings=1)
    said = []
    with pytest.raises(PlanError, match="jerk") as e:            # not a separation failure: no search
        plan_smallest_repulsion(weak, arena.merged({"j_max": 1.0}), fleet, epochs=12, closed_loop=False,
                                log=said.append)
    assert said == [] and "no repulsion" not in str(e.value)     # refused at the first try, with its own report


def test_c_rep_option_takes_a_number_or_auto(capsys):
    from drake_mfc.cli import build_parser

    assert build_parser().parse_args(["plan", "--c-rep", "auto"]).c_rep == "auto"
    assert build_parser().parse_args(["plan", "--c-rep", "0.05"]).c_rep == 0.05
    for bad in ("abc", "-1"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["plan", "--c-rep", bad])
        assert "give a finite number >= 0, or auto" in capsys.readouterr().err
