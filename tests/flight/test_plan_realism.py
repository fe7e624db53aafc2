"""Plans a flying Crazyflie can follow: the compressed format, the ellipsoid, the
ramp, the closed-loop check, the separation budget, `check`, Crazyswarm2 export."""
import dataclasses
import struct
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import free_udp_block

from drake_mfc.cli import main
from drake_mfc.core.errors import ConfigError, PlanError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import PlanFileError, read_plan, write_plan
from drake_mfc.flight.lab.link import start_spread_allowance
from drake_mfc.flight.planning import compressed as C
from drake_mfc.flight.planning.closedloop import fly, reference
from drake_mfc.flight.planning.plan import (
    Plan,
    check_plan,
    flown_pieces,
    make_plan,
    piece_layout,
    unwarp,
    warp,
)
from drake_mfc.flight.planning.poly import (
    NCOEF,
    PiecewisePoly,
    fit_piecewise,
    rest_to_rest,
)
from drake_mfc.flight.twin.emulator import EmulatedFleet
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
ARENA = Arena.load(ROOT / "flight/arena.yaml")
FLEET = Fleet.load(ROOT / "flight/crazyflies.yaml")
FLIGHT = ROOT / "diagrams/moving_gaussian_flight.yaml"


def smooth_poly(pieces=30, dur=2.0, alt=1.0):
    t = np.linspace(0, pieces * dur, pieces * 100 + 1)
    y = np.stack([0.5 * np.sin(t / 5) - 0.3, 0.8 * np.cos(t / 7)], 1)
    D = np.full(pieces, dur)
    c = fit_piecewise(t, y - y[0] + np.array([-0.3, 0.8]), D, continuity=2)
    full = np.zeros((pieces, 4, NCOEF))
    full[:, :2] = c
    full[:, 2, 0] = alt
    return PiecewisePoly(D, full)


def hover(x, y, z=1.0, pieces=2, dur=1.0):
    c = np.zeros((pieces, 4, NCOEF))
    c[:, 0, 0], c[:, 1, 0], c[:, 2, 0] = x, y, z
    return PiecewisePoly(np.full(pieces, dur), c)


def fleet_of(spots, base_port=27100):
    return Fleet.from_dict({"robots": {f"cf{i + 1:02d}": {"enabled": True, "uri": f"udp://127.0.0.1:{base_port + i}",
                                                          "initial_position": list(p), "type": "cf21"}
                                       for i, p in enumerate(spots)}}, "test fleet")


def handmade_plan(polys, fleet, arena=ARENA, fmt="poly4d"):
    """A Plan of given pieces (for plan files that `make_plan` would never write)."""
    flown = [flown_pieces(p, fmt) for p in polys]
    return Plan(Scenario.load(FLIGHT), arena, fleet, 0, 2, [f[0] for f in flown], np.zeros(1),
                np.zeros((1, len(polys), 3)), trajectory_format=fmt, format_reason="test",
                images=[f[1] for f in flown])


# -- the compressed format ------------------------------------------------------
def test_compressed_image_is_what_cflib_packs_and_the_firmware_rebuilds_within_a_millimetre():
    p = smooth_poly()
    img = C.encode(p)
    # 8 start bytes, 30 segments of header + duration + 7 x and 7 y points (z, yaw constant), terminator
    assert len(img) == 8 + 30 * (3 + 28) + 3 and img.endswith(C.TERMINATOR)
    assert b"".join(e.pack() for e in C.cflib_elements(img)) == img
    q = C.decode(img)
    t = np.linspace(0, p.duration, 6001)
    assert np.abs(q.evaluate(t) - p.evaluate(t))[:, :2].max() <= 0.5e-3 + 1e-6     # rounded, not truncated
    assert np.abs(q.evaluate(t)[:, 2] - 1.0).max() < 1e-6
    assert q.durations.tolist() == [2.0] * 30


def test_compressed_decoder_follows_the_firmware_format():
    # start (0.1, -0.2, 1.0) m, yaw 0; one 500-ms segment: x 7th-order Bezier 100..170 mm in 10-mm steps
    # (a straight line at 0.14 m/s), y linear to -0.3 m, z and yaw constant; then the terminator
    body = struct.pack("<hhhh", 100, -200, 1000, 0)
    header = 3 | (1 << 2) | (0 << 4) | (0 << 6)
    body += struct.pack("<BH", header, 500) + struct.pack("<7h", *range(110, 171, 10)) + struct.pack("<h", -300)
    body += b"\x00\x00\x00" + b"\xff" * 20                       # bytes after the terminator are not read
    q = C.decode(body)
    assert q.n_pieces == 1 and abs(q.durations[0] - 0.5) < 1e-7
    x, y, z, yaw = q.evaluate([0.25])[0]
    assert abs(x - 0.135) < 1e-6 and abs(y - (-0.25)) < 1e-6 and abs(z - 1.0) < 1e-6 and yaw == 0.0
    assert abs(q.evaluate([0.25], 1)[0, 0] - 0.14) < 1e-5
    with pytest.raises(C.CompressedError, match="terminating"):
        C.decode(body[:-23])
    # cflib truncates toward zero: the elements are handed values it rounds back to the same integers
    assert [int(C._cflib_value(k, 1000.0) * 1000) for k in (-3, -1, 0, 1, 999)] == [-3, -1, 0, 1, 999]


def test_compressed_needs_whole_milliseconds():
    p = smooth_poly(pieces=2, dur=1.0005)
    with pytest.raises(C.CompressedError, match="whole milliseconds"):
        C.encode(p)


# -- the ellipsoid ------------------------------------------------------------------
def test_separation_is_an_ellipsoid_elongated_vertically():
    a = ARENA
    assert abs(a.ellipsoid_distance(np.array([0.35, 0.0, 0.0])) - 0.35) < 1e-12
    assert abs(a.ellipsoid_distance(np.array([0.0, 0.0, 0.6])) - 0.3 * 0.6 / 0.9) < 1e-12
    # two drones stacked 0.6 m apart are inside each other's downwash ellipsoid; 0.35 m side by side are not
    fails = {c.name for c in check_plan([hover(0, 0, 1.0), hover(0, 0, 1.6)], ["a", "b"], a) if not c.ok}
    assert fails == {"separation"}
    assert all(c.ok for c in check_plan([hover(0, 0), hover(0.35, 0)], ["a", "b"], a))
    with pytest.raises(ConfigError, match="separation.horizontal"):
        Arena.from_dict({**ARENA.to_dict(), "separation": {"horizontal": -0.3, "vertical": 0.9}})
    with pytest.raises(ConfigError, match="separation.vertical"):
        Arena.from_dict({**ARENA.to_dict(), "separation": {"horizontal": 0.3, "vertical": 0.2}})


def test_contradicting_thresholds_are_refused():
    d = ARENA.to_dict()
    d["closed_loop"] = {**d["closed_loop"], "max_tracking_error": 0.4}          # > flight.tracking_tolerance 0.3
    with pytest.raises(ConfigError, match="closed_loop.max_tracking_error.*tracking_tolerance"):
        Arena.from_dict(d)
    d = ARENA.to_dict()
    d["preflight"] = {**d["preflight"], "position_tolerance": 0.4}
    d["separation"] = {"horizontal": 0.35, "vertical": 0.9}
    with pytest.raises(ConfigError, match="position_tolerance"):
        Arena.from_dict(d)
    with pytest.raises(ConfigError, match="trajectory_format"):
        Arena.from_dict({**ARENA.to_dict(), "trajectory_format": "poly7"})


# -- the ramp and the layout ----------------------------------------------------------
def test_the_ramp_leaves_and_enters_hover_with_zero_velocity_acceleration_and_jerk():
    T, sigma = warp(ARENA, 60.0)
    assert T == 62.0
    t = np.linspace(0, T, 620001)
    s = sigma(t)
    rate = np.gradient(s, t)
    assert s[0] == 0.0 and abs(s[-1] - 60.0) < 1e-12
    assert rate[0] < 1e-6 and rate[-1] < 1e-6 and np.abs(rate[(t > 2.01) & (t < 59.99)] - 1).max() < 1e-6
    assert np.all(np.diff(s) >= 0)
    # the firmware's rest-to-rest blend: its rate, acceleration and jerk vanish at both ends
    for k in (1, 2, 3):
        assert abs(rest_to_rest(np.array([0.0]), k)[0]) < 1e-12 and abs(rest_to_rest(np.array([1.0]), k)[0]) < 1e-9
    assert np.abs(unwarp(sigma, T, s[::1000]) - t[::1000]).max() < 1e-3
    zero = dataclasses.replace(ARENA, ramp_duration=0.0)
    T0, s0 = warp(zero, 60.0)
    assert T0 == 60.0 and np.allclose(s0(t[t <= 60]), t[t <= 60])


def test_piece_layout_unequal_pieces_in_whole_milliseconds():
    d = piece_layout(ARENA, 61, 2.0, "compressed")              # 31 pieces of 2 epochs, the last of 1
    assert len(d) == 31 and abs(d.sum() - (61 + ARENA.ramp_duration)) < 1e-9
    assert np.all(np.abs(d * 1000 - np.rint(d * 1000)) < 1e-6)
    # the ramps stretch the first piece by R/2 (3 s) and the last one (1 epoch = 1 s) by R/2 (2 s)
    assert d[0] == 3.0 and d[-1] == 2.0 and np.allclose(d[1:-1], 2.0)
    d0 = piece_layout(dataclasses.replace(ARENA, ramp_duration=0.0), 61, 2.0, "compressed")
    assert d0[-1] == 1.0 and np.allclose(d0[:-1], 2.0)


def test_fit_with_pieces_of_unequal_length_uses_each_pieces_duration():
    from test_planning import rest_poly

    T = 5.0
    g = rest_poly(T)
    f = lambda t: np.stack([5e-2 * g(t), 0.5 + 1e-2 * g(t)], axis=1)
    D = np.array([2.0, 2.0, 1.0])
    t = np.linspace(0, T, 2001)
    c = fit_piecewise(t, f(t), D)
    full = np.zeros((3, 4, NCOEF))
    full[:, :2] = c
    pp = PiecewisePoly(D, full)
    assert np.abs(pp.evaluate(t)[:, :2] - f(t)).max() < 1e-8


# -- the closed loop ----------------------------------------------------------------
@pytest.mark.long(12)
@pytest.mark.parametrize("aero", ["crazyflie", "every_term"])
def test_the_closed_loop_kernel_flies_rotorpys_model_and_controller(aero):
    """The compiled loop is RotorPy's BatchedMultirotor (rk4, aero) under its
    BatchedSE3Control, step for step: smooth tracking, a 0.8-m step that
    and a 2.5-m drop that saturate the rotors at both limits, a tilted start; with RotorPy's Crazyflie
    (no parasitic drag, lift or flapping) and with every aerodynamic term on."""
    from rotorpy.vehicles.crazyflie_params import quad_params

    from drake_mfc.flight.planning.quadrotor import Quadrotor, fly_batch, fly_rotorpy, rotmat_to_quat

    qp = dict(quad_params)
    if aero == "every_term":
        qp.update(c_Dx=0.5e-3, c_Dy=0.7e-3, c_Dz=1.1e-3, k_h=2e-3, k_flap=3e-9, Ixy=1e-7)
    rng = np.random.default_rng(1)
    B, steps, dt = 4, 250, 0.01
    t = np.arange(steps) * dt
    ref = np.zeros((3, steps, B, 3))
    for b in range(B):
        A, w = rng.uniform(0.1, 0.4, 3), rng.uniform(0.5, 2.0, 3)
        ref[0, :, b] = A * np.sin(w * t[:, None]) + [0, 0, 1]
        ref[1, :, b] = A * w * np.cos(w * t[:, None])
        ref[2, :, b] = -A * w * w * np.sin(w * t[:, None])
    ref[0, 100:, 3] += [0.8, 0.0, 1.5]                       # steps up and down: the rotors saturate
    ref[0, 170:, 3] -= [0.0, 0.0, 2.5]
    s0 = np.zeros((B, 20))
    s0[:, 0:3], s0[:, 3:6] = ref[0, 0] + rng.normal(0, 0.05, (B, 3)), ref[1, 0] + [0.3, -0.2, 0.1]
    c, sn = np.cos(0.3), np.sin(0.3)
    s0[:, 6:10] = rotmat_to_quat(np.array([[1, 0, 0], [0, c, -sn], [0, sn, c]]))
    s0[:, 10:13] = [0.5, -0.3, 0.2]
    s0[:, 16:20] = 1800.0
    got = fly_batch(Quadrotor.from_params(qp), ref, s0, dt)
    want = fly_rotorpy(qp, ref, s0, dt)
    for name, a, b, tol in zip(("position", "thrust", "motor", "tilt"), got, want, (1e-12, 1e-12, 1e-8, 1e-8)):
        assert np.abs(a - b).max() <= tol, (name, np.abs(a - b).max())
    assert want[2][:, 3].max() > quad_params["rotor_speed_max"] and want[1][:, 3].min() < 0.01   # both limits met


def test_rotmat_to_quat_is_the_rotation():
    from drake_mfc.flight.planning.quadrotor import rotmat_to_quat
    import roma
    import torch

    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q[:5] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0.7, 0.7, 0, 0.1]]   # each branch
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = roma.unitquat_to_rotmat(torch.as_tensor(q)).numpy()
    back = rotmat_to_quat(R)
    assert np.allclose(roma.unitquat_to_rotmat(torch.as_tensor(back)).numpy(), R, atol=1e-12)
    assert np.all(back[:, 3] >= 0) and np.allclose(np.linalg.norm(back, axis=1), 1)


@pytest.mark.long(8)
def test_windowed_closed_loop_equals_the_straight_flight():
    fleet = fleet_of([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    polys = [flown_pieces(smooth_poly(pieces=4), "poly4d")[0], hover(0.5, 0.0, pieces=8)]
    shift = np.array([0.2, 0.8, 0, 0])[None, :, None] * (np.arange(NCOEF) == 0)[None, None, :]
    polys[0] = PiecewisePoly(polys[0].durations, polys[0].coeffs - shift)       # start above cf01's spot
    st = fleet.initial_positions
    a = fly(polys, fleet.names, st, ARENA, window=2.0)
    b = fly(polys, fleet.names, st, ARENA, window=None)
    assert np.abs(a.position - b.position).max() < 5e-4 and "windows" in a.windows
    # a plan that jumps 1.6 m: the windows disagree at a seam, and the flight is redone straight through
    jump = [PiecewisePoly(polys[0].durations, polys[0].coeffs + 2 * shift), polys[1]]
    c = fly(jump, fleet.names, st, ARENA, window=2.0)
    d = fly(jump, fleet.names, st, ARENA, window=None)
    assert "straight through" in c.windows and np.abs(c.position - d.position).max() < 1e-9
    assert abs(a.worst("max_error")["max_error"] - b.worst("max_error")["max_error"]) < 5e-4
    # the reference is the take-off from the spot, the pieces, the landing
    ref = reference(polys, st, ARENA, np.array([0.0, a.timeline["start"] - 0.1, a.timeline["done"]]))[0]
    assert np.allclose(ref[0], st) and np.allclose(ref[1, :, 2], ARENA.takeoff.height)
    assert np.allclose(ref[2, :, 2], ARENA.landing.height)
    assert a.worst("max_error")["max_error"] < 0.05 and a.worst("peak_tilt")["peak_tilt"] < 15


@pytest.mark.long(28)
def test_default_plan_closed_loop_and_budget_agree_with_the_fleet(default_plan):
    p = default_plan
    names = {c.name: c for c in p.checks}
    assert {"tracking", "motors", "tilt", "flown_separation", "separation_budget", "jerk"} <= set(names)
    assert all(c.ok for c in p.checks)
    b = p.budget
    assert b.ok and b.remaining >= ARENA.separation.horizontal
    assert abs(b.tracking - 2 * p.closed.worst("max_error")["max_error"]) < 1e-12
    assert abs(b.start - ARENA.flight.max_start_spread * b.start_speed) < 1e-12      # udp fleet: no broadcast
    # the departure is no longer the worst part of the flight
    tl = p.closed.timeline
    assert p.closed.error_in(tl["start"], tl["start"] + 2.0) < 0.6 * p.closed.worst("max_error")["max_error"]
    # the pieces start and end at rest, and the last point is a hover above the landing spot
    for poly in p.polys:
        for k in (1, 2):
            assert np.abs(poly.evaluate([0.0, poly.duration], k)[:, :3]).max() < 1e-4
    m = p.margins
    assert m["closed_loop"]["drones"][0]["name"] == "cf01" and m["budget"]["ok"]


@pytest.mark.long
def test_plan_checks_are_the_ones_of_the_pieces_the_drone_flies(default_plan, tmp_path):
    p = default_plan
    out = tmp_path / "p.mcap"
    write_plan(p, out)
    pf = read_plan(out, with_poses=False)
    for n, poly, im in zip(p.names, p.polys, p.images):
        assert np.array_equal(poly.coeffs, poly.coeffs.astype(np.float32)) and pf.images[n] == im == poly.pack()
    again = check_plan([pf.polys[n] for n in pf.names], pf.names, ARENA, images=list(pf.images.values()))
    want = {c.name: c.value for c in p.checks}
    for c in again:
        assert c.value == want[c.name], c.name                 # the same float32 numbers, not a float64 cousin


def test_check_rate_sees_an_extreme_between_coarse_samples():
    c = np.zeros((1, 4, NCOEF))
    c[0, 2, 0] = 1.0
    c[0, 0, 4:] = [27.0, -270.0, 900.0, -1000.0]                # x = 1e3 t^4 (0.3 - t)^3: v peaks inside, at 0.232 s
    p = PiecewisePoly([0.3], c)
    tt = np.linspace(0, 0.3, 300001)
    true = np.abs(p.evaluate(tt, 1)[:, 0]).max()
    got = {x.name: x.value for x in check_plan([p], ["a"], ARENA)}["speed"]
    coarse = np.abs(p.evaluate(np.linspace(0, 0.3, 4), 1)[:, 0]).max()          # 10 Hz
    assert abs(got - true) < 0.005 * true and abs(coarse - true) > 0.1 * true


def test_altitude_scale_and_origin_are_applied():
    arena = ARENA.merged({"altitude": 1.5, "takeoff": {"height": 1.5}, "metres_per_unit": 0.8, "origin": [0.2, -0.1],
                          "bounds": {"high": [2.3, 2.3, 2.5]}, "closed_loop": {"enabled": False}})
    fleet = fleet_of([[0.2 - 0.4, -0.1, 0.0], [0.2 + 0.4, -0.1, 0.0]], 27150)
    p = make_plan(Scenario.load(FLIGHT), arena, fleet, epochs=4)
    for poly, st in zip(p.polys, fleet.initial_positions):
        s = poly.evaluate(np.linspace(0, poly.duration, 50))
        assert np.allclose(s[0, :2], st[:2], atol=1e-5) and np.allclose(s[:, 2], 1.5)
    # the simulated swarm positions map through origin + metres_per_unit * p
    sw = arena.to_swarm(p.positions[0])
    assert np.allclose(sw, (fleet.initial_positions[:, :2] - np.array([0.2, -0.1])) / 0.8)
    assert np.allclose(arena.to_arena(np.array([[1.0, 1.0]])), [[1.0, 0.7, 1.5]])


def test_plan_refuses_a_fleet_standing_too_close():
    fleet = fleet_of([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], 27160)
    with pytest.raises(PlanError, match="inside the separation ellipsoid"):
        make_plan(Scenario.load(FLIGHT), ARENA, fleet, epochs=4, closed_loop=False)


def test_a_budget_that_does_not_close_is_refused(tmp_path):
    arena = ARENA.merged({"flight": {"max_start_spread": 1.0}})
    with pytest.raises(PlanError) as e:
        make_plan(Scenario.load(FLIGHT), arena, FLEET, epochs=8, closed_loop=False)
    assert any(r.startswith("separation budget:") and "short by" in r for r in e.value.report)
    assert "1000 ms" in str(e.value)


def test_start_spread_allowance_is_the_broadcast_repeats_on_one_radio():
    radio = Fleet.from_dict({"robots": {f"cf{i}": {"uri": f"radio://0/80/2M/E7E7E7E70{i}",
                                                   "initial_position": [i, 0, 0]} for i in range(3)},
                             "all": {"broadcasts": {"num_repeats": 15, "delay_between_repeats_ms": 2}}})
    s, why = start_spread_allowance(radio, radio.names, ARENA)
    assert abs(s - 0.028) < 1e-12 and "broadcast" in why
    s, why = start_spread_allowance(FLEET, FLEET.names, ARENA)
    assert s == ARENA.flight.max_start_spread
    # on several radios the broadcast may add up to TIGHTEN_EXTRA rounds to close its last copy
    two = Fleet.from_dict({"robots": {f"cf{i}": {"uri": f"radio://{i % 2}/{80 + 10 * (i % 2)}/2M/E7E7E7E70{i}",
                                                 "initial_position": [i, 0, 0]} for i in range(4)},
                           "all": {"broadcasts": {"num_repeats": 15, "delay_between_repeats_ms": 2}}})
    s, why = start_spread_allowance(two, two.names, ARENA)
    assert abs(s - 0.038) < 1e-12 and "2 radios" in why and "up to 5" in why


# -- check PLAN.mcap -----------------------------------------------------------------
@pytest.mark.long(10)
def test_check_passes_a_hover_and_refuses_a_5m_jump(tmp_path, capsys):
    fleet = fleet_of([[-1.8, -1.8, 0.0], [1.0, 1.8, 0.0]], 27170)
    ok = tmp_path / "hover.mcap"
    write_plan(handmade_plan([hover(-1.8, -1.8, pieces=3), hover(1.0, 1.8, pieces=3)], fleet), ok)
    assert main(["check", str(ok), "--figure", str(tmp_path / "hover.png")]) == 0
    out = capsys.readouterr().out
    assert "every check passed" in out and "separation budget" in out and (tmp_path / "hover.png").stat().st_size
    jump = hover(-1.8, -1.8, pieces=3)
    jump.coeffs[1:, 0, 0], jump.coeffs[1:, 1, 0] = 1.8, 1.8       # 5.09 m between two pieces
    bad = tmp_path / "jump.mcap"
    write_plan(handmade_plan([jump, hover(1.0, 1.8, pieces=3)], fleet), bad)
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "motors: cf01" in err and "violated" in err


def test_plan_file_with_valid_crcs_but_altered_pieces_or_csv_is_refused(tmp_path, monkeypatch):
    fleet = fleet_of([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 27180)
    plan = handmade_plan([hover(-1.0, 0.0), hover(1.0, 0.0)], fleet)
    altered = dataclasses.replace(plan, polys=[hover(-1.0, 0.001).as_float32(), plan.polys[1]])
    f = tmp_path / "altered.mcap"
    write_plan(altered, f)                                     # CRCs valid, SHA of the original image
    with pytest.raises(PlanFileError, match="SHA-256"):
        read_plan(f)
    orig = PiecewisePoly.to_csv
    monkeypatch.setattr(PiecewisePoly, "to_csv", lambda self: orig(self).replace("1,0,0", "1.5,0,0", 1))
    g = tmp_path / "csv.mcap"
    write_plan(plan, g)
    with pytest.raises(PlanFileError, match="csv attachment .* disagree"):
        read_plan(g)


def test_compressed_plan_round_trips_with_its_image(tmp_path):
    fleet = fleet_of([[-0.3, 0.8, 0.0], [1.0, 0.0, 0.0]], 27190)
    plan = handmade_plan([smooth_poly(pieces=40, dur=0.5), hover(1.0, 0.0, pieces=40, dur=0.5)], fleet,
                         fmt="compressed")
    f = tmp_path / "c.mcap"
    write_plan(plan, f)
    pf = read_plan(f)
    assert pf.trajectory_format == "compressed" and pf.images["cf01"] == plan.images[0]
    assert pf.polys["cf01"].pack() == C.decode(plan.images[0]).pack()
    # an image that does not rebuild the recorded pieces is refused
    other = dataclasses.replace(plan, images=[C.encode(hover(-0.3, 0.8, pieces=40, dur=0.5)), plan.images[1]])
    write_plan(other, tmp_path / "d.mcap")
    with pytest.raises(PlanFileError, match="disagree"):
        read_plan(tmp_path / "d.mcap")


@pytest.mark.long(18)
def test_compressed_plan_uploads_byte_exact_and_flies_on_the_emulator(tmp_path):
    base = free_udp_block(2)
    fleet_file = tmp_path / "fleet.yaml"
    spots = [[-0.3, 0.8, 0.0], [1.0, 0.0, 0.0]]
    fleet_file.write_text(yaml.safe_dump({"robots": {
        f"cf{i + 1:02d}": {"enabled": True, "uri": f"udp://127.0.0.1:{base + i}", "initial_position": s,
                           "type": "cf21"} for i, s in enumerate(spots)}}))
    fleet = Fleet.load(fleet_file)
    arena = ARENA.merged({"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}})
    plan = handmade_plan([smooth_poly(pieces=40, dur=0.05), hover(1.0, 0.0, pieces=40, dur=0.05)], fleet, arena,
                         fmt="compressed")
    f = tmp_path / "c.mcap"
    write_plan(plan, f)
    afile = tmp_path / "arena.yaml"
    afile.write_text(yaml.safe_dump(arena.to_dict()))
    with EmulatedFleet.for_fleet(fleet, rate=1000.0) as emu:
        rc = main(["upload", str(f), "--fleet", str(fleet_file), "--arena", str(afile), "--toc-cache",
                   str(tmp_path / "toc"), "--quiet", "--start"])
        for i, n in enumerate(fleet.names):
            d = emu.drones[n]
            assert bytes(d.memory[:len(plan.images[i])]) == plan.images[i]
            assert d.trajectories[1]["type"] == 1                 # TRAJECTORY_TYPE_POLY4D_COMPRESSED
            assert not d.errors, d.errors
            sm = d.summary()
            assert sm["events"].get("start_trajectory") == 1 and sm["state"] == "landed"
    assert rc == 0


# -- export for Crazyswarm2 ---------------------------------------------------------------
def test_export_crazyswarm2_writes_its_formats_and_a_script_on_its_api(tmp_path, monkeypatch):
    fleet = fleet_of([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 27210)
    plan = handmade_plan([hover(-1.0, 0.0, pieces=3), hover(1.0, 0.0, pieces=3)], fleet)
    f = tmp_path / "p.mcap"
    write_plan(plan, f)
    out = tmp_path / "cs2"
    assert main(["export", str(f), "--crazyswarm2", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["cf01.csv", "cf02.csv", "crazyflies.yaml", "fly_plan.py"]
    # Crazyswarm2's uav_trajectory.Trajectory.loadcsv: skip the header, 33 columns a row
    data = np.loadtxt(out / "cf01.csv", delimiter=",", skiprows=1, usecols=range(33), ndmin=2)
    assert data.shape == (3, 33) and np.allclose(data[:, 0], 1.0) and np.allclose(data[:, 1], -1.0)
    assert np.allclose(data[:, 17], 1.0)                       # z^0
    y = yaml.safe_load((out / "crazyflies.yaml").read_text())
    assert list(y["robots"]) == ["cf01", "cf02"] and set(y["robots"]["cf01"]) >= {"enabled", "uri",
                                                                                   "initial_position", "type"}
    assert set(y) >= {"robots", "robot_types", "all"} and "cf21" in y["robot_types"]
    assert Fleet.from_dict(y).names == ["cf01", "cf02"]
    # the script on a stand-in for crazyflie_py: takes off, uploads each CSV, starts them together, lands
    calls = []

    class Traj:
        def loadcsv(self, path):
            d = np.loadtxt(path, delimiter=",", skiprows=1, usecols=range(33), ndmin=2)
            self.duration = d[:, 0].sum()

    class Cf:
        def __init__(self, n):
            self.n = n

        def uploadTrajectory(self, tid, offset, traj):
            calls.append(("upload", self.n, tid, offset, traj.duration))

    class All:
        crazyfliesByName = {"cf01": Cf("cf01"), "cf02": Cf("cf02")}

        def takeoff(self, targetHeight, duration):
            calls.append(("takeoff", targetHeight, duration))

        def startTrajectory(self, tid, timescale, reverse, relative):
            calls.append(("start", tid, timescale, reverse, relative))

        def land(self, targetHeight, duration):
            calls.append(("land", targetHeight, duration))

    swarm = types.SimpleNamespace(timeHelper=types.SimpleNamespace(sleep=lambda s: calls.append(("sleep", s))),
                                  allcfs=All())
    monkeypatch.setitem(sys.modules, "crazyflie_py", types.SimpleNamespace(Crazyswarm=lambda: swarm))
    monkeypatch.setitem(sys.modules, "crazyflie_py.uav_trajectory", types.SimpleNamespace(Trajectory=Traj))
    ns = {"__name__": "not_main", "__file__": str(out / "fly_plan.py")}
    exec(compile((out / "fly_plan.py").read_text(), "fly_plan.py", "exec"), ns)
    ns["main"]()
    kinds = [c[0] for c in calls if c[0] != "sleep"]
    assert kinds == ["upload", "upload", "takeoff", "start", "land"]
    assert calls[0][1:] == ("cf01", 1, 0, 3.0) and ("start", 1, 1.0, False, False) in calls
    assert ("takeoff", ARENA.takeoff.height, ARENA.takeoff.duration) in calls
    # an existing folder is refused and left as it was; so is a plan Crazyswarm2 cannot upload
    assert main(["export", str(f), "--crazyswarm2", str(out)]) == 2
    long = handmade_plan([hover(-1.0, 0.0, pieces=40, dur=0.5), hover(1.0, 0.0, pieces=40, dur=0.5)], fleet,
                         fmt="compressed")
    g = tmp_path / "long.mcap"
    write_plan(long, g)
    assert main(["export", str(g), "--crazyswarm2", str(tmp_path / "cs2b")]) == 2
    assert not (tmp_path / "cs2b").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".cs2")]
