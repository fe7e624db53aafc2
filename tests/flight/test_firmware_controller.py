"""The closed-loop check's second flight: the plan through the firmware's own
chain (jerk-to-rate feed-forward, Mellinger controller, power distribution),
which kicks the motors where a joint's jerk jumps (flight/planning/firmware.py)."""
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.polynomial import polynomial as P

from drake_mfc.core.errors import PlanError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.planning import firmware as F
from drake_mfc.flight.planning.plan import make_plan
from drake_mfc.flight.planning.poly import NCOEF, PiecewisePoly
from drake_mfc.flight.timeline import flight_timeline
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
ARENA = Arena.load(ROOT / "flight/arena.yaml")
FLEET = Fleet.load(ROOT / "flight/crazyflies.yaml")
FLIGHT = ROOT / "diagrams/moving_gaussian_flight.yaml"
FLOOR = np.array([[0.0, 0.0, 0.0]])


def bumped(jerk_x: float, jerk_y: float, pieces: int = 4, k: int = 1) -> PiecewisePoly:
    """A hover at 1 m whose piece ``k`` (1 s) carries ``c tau^3 (1 - tau)^3`` in x and
    y: position, velocity and acceleration stay continuous at its joints, the jerk
    jumps there by ``jerk_x``, ``jerk_y`` (m/s^3)."""
    c = np.zeros((pieces, 4, NCOEF))
    c[:, 2, 0] = 1.0
    base = P.polymul(P.polypow([0, 1], 3), P.polypow([1, -1], 3))       # tau^3 (1 - tau)^3: jerk 6 at tau = 0
    c[k, 0, :len(base)] = jerk_x / 6.0 * base
    c[k, 1, :len(base)] = jerk_y / 6.0 * base
    return PiecewisePoly(np.full(pieces, 1.0), c).as_float32()


def kick(ff: F.FirmwareFlight, joint: float) -> float:
    """How far the largest motor command rises in the 30 ms after ``joint`` (s from
    the trajectory start) over where it stood just before."""
    t = ff.t - ff.timeline["start"]
    before = ff.peak[(t >= joint - 0.02) & (t < joint - 0.005), 0].max()
    return float(ff.peak[(t >= joint) & (t < joint + 0.03), 0].max() - before)


def test_the_rate_feed_forward_is_poly4d_evals():
    """``omega_x = -h.y_b``, ``omega_y = h.x_b`` with ``h`` the jerk normal to the
    thrust over its magnitude: a forward jerk pitches (+y), a leftward one rolls (-x)."""
    g = F.GRAVITY
    w = F.rate_setpoint(np.zeros((3, 3)), np.array([[2.0, 0, 0], [0, 2.0, 0], [0, 0, 5.0]]))
    np.testing.assert_allclose(w, [[0, 2 / g], [-2 / g, 0], [0, 0]], atol=1e-12)
    # tilted thrust: the jerk along the thrust contributes nothing (x_b and y_b are normal to it), the
    # thrust's magnitude divides
    acc = np.array([[g, 0.0, 0.0]])
    zb = np.array([1.0, 0, 1.0]) / math.sqrt(2)
    w = F.rate_setpoint(acc, 3.0 * zb[None])
    np.testing.assert_allclose(w, [[0, 0]], atol=1e-12)
    w = F.rate_setpoint(acc, np.array([[0.0, 1.0, 0.0]]))
    np.testing.assert_allclose(w, [[-1 / (g * math.sqrt(2)), 0]], atol=1e-12)


def test_setpoints_carry_the_jerk_and_the_rate_at_the_high_level_rate():
    p = bumped(12.0, 0.0)
    t0 = flight_timeline(ARENA, p.duration)["start"]
    sp = F.setpoints([p], FLOOR, ARENA, np.array([t0 + 0.99, t0 + 1.0, t0 + 1.5]))[:, 0]
    np.testing.assert_allclose(sp[:, 9], [0.0, 12.0, 0.0], atol=1e-3)       # the jerk jumps at the joint
    np.testing.assert_allclose(sp[1, 13], 12.0 / F.GRAVITY, rtol=1e-3)      # and so does the pitch rate
    assert sp[0, 13] == 0.0


def test_a_hover_holds_its_spot_below_full_scale():
    ff = F.fly([bumped(0.0, 0.0)], ["cf01"], FLOOR, ARENA)
    d = ff.per_drone[0]
    t = ff.t - ff.timeline["start"]
    m = (t > 0) & (t < 4)
    assert ff.error[m, 0].max() < 0.015                     # the integrators close the massThrust gap
    assert d["saturated_s"] == 0.0 and d["peak_motor"] < 0.75 * F.UINT16_MAX
    # hovering, the commands sit a little above massThrust * mass * g (the thrust curve's shortfall)
    assert F.hover_command(F.Mellinger(mass=0.03)) == pytest.approx(132000 * 0.03 * 9.81)
    assert ff.hover_command < float(np.median(ff.peak[m, 0])) < 1.1 * ff.hover_command


def test_a_jerk_jump_at_a_joint_kicks_the_motors_by_the_rate_derivative():
    """A jump of 12 m/s^3 along x and y at once: the rate setpoint steps by 1.2
    rad/s about both axes within one 2-ms controller period, ``kd_omega_rp`` (200)
    turns that into moments past the +-32000 clamp, and the legacy power
    distribution adds half of each to a motor: 32000 over where it stood, past
    full scale from a hover. The same piece with no jump at its start does not."""
    ff = F.fly([bumped(12.0, 12.0)], ["cf01"], FLOOR, ARENA)
    d = ff.per_drone[0]
    assert 31000 < kick(ff, 1.0) < 33000                 # where the bump starts (it kicks where it ends too)
    assert d["peak_motor"] > F.UINT16_MAX and 0 < d["saturated_s"] < 0.1
    at = d["peak_motor_at_joints_t"] - ff.timeline["start"]
    assert min(abs(at - 1.0), abs(at - 2.0)) < 0.02
    assert d["peak_motor_at_joints"] == d["peak_motor"] > d["peak_motor_between_joints"]
    one = F.fly([bumped(12.0, 0.0)], ["cf01"], FLOOR, ARENA)             # one axis: 16000, the clamp's half
    assert 15000 < kick(one, 1.0) < 17000 and one.per_drone[0]["saturated_s"] == 0.0
    small = F.fly([bumped(1.0, 0.0)], ["cf01"], FLOOR, ARENA)            # below the clamp: proportional
    k1 = kick(small, 1.0)
    expect = 200 * (1.0 / F.GRAVITY) / 0.002 / 2 + 20000 * (1.0 / F.GRAVITY) / 2
    assert 0.8 * expect < k1 < 1.2 * expect


def test_the_check_refuses_acceleration_continuous_pieces_and_passes_jerk_continuous_ones(default_plan):
    """The default plan's pieces joined through acceleration only jump in jerk by up
    to 13 m/s^3: the firmware's controller commands past full scale at a joint, and
    the plan is refused (the SE(3) check alone passes it); the shipped
    jerk-continuous pieces stay well below."""
    fw = default_plan.closed.firmware
    c = next(c for c in default_plan.checks if c.name == "firmware_motors")
    assert c.ok and c.value < 0.75 and "at the joints" in c.describe()
    assert max(d["peak_motor_at_joints"] for d in fw.per_drone) < 0.7 * F.UINT16_MAX
    assert default_plan.margins["closed_loop"]["firmware"]["drones"][0]["saturated_s"] == 0.0
    with pytest.raises(PlanError) as e:
        make_plan(Scenario.load(FLIGHT), ARENA.merged({"fit_continuity": "acceleration"}), FLEET)
    failed = [c for c in e.value.plan.checks if not c.ok]
    assert [c.name for c in failed] == ["firmware_motors"]
    assert failed[0].value > 1.0 and "fit pieces continuous through jerk" in failed[0].describe()
    fw2 = e.value.plan.closed.firmware
    w = fw2.worst("peak_motor")
    assert w["peak_motor"] == w["peak_motor_at_joints"]       # the kick is at a joint
