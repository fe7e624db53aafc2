"""The plan flown through the Crazyflie firmware's own control chain.

This is where a plan's pieces meet the firmware's use of jerk: the check of
:mod:`.closedloop` flies RotorPy's SE(3) controller, which takes no jerk and
so cannot see a joint whose jerk jumps; the firmware's controller kicks its
motors there.

Written from the firmware's source (bitcraze/crazyflie-firmware at 2a18fc29):

- ``pptraj.c`` ``poly4d_eval``: the high-level commander evaluates the pieces
  (position to jerk) and turns the jerk into an angular-rate setpoint, the
  differential-flatness feed-forward ``h = (j - (j.z_b) z_b) / |a + g e3|``,
  ``omega_x = -h.y_b``, ``omega_y = h.x_b`` (yaw held at 0, so ``omega_z = 0``);
  ``crtp_commander_high_level.c`` hands it to the controller in degrees/s, at
  ``RATE_HL_COMMANDER`` = 100 Hz (the setpoint is held between);
- ``controller_mellinger.c`` at ``ATTITUDE_RATE`` = 500 Hz, every term: the
  position PID with its clamped integrators, the desired axes, the attitude
  error (its "fast version", the legacy pitch sign), the rate error
  ``ew = omega_sp - gyro`` and the **derivative term
  ``kd_omega_rp * ((omega_sp - omega_sp_prev) - (gyro - gyro_prev)) / dt``**,
  which is what a jump of the jerk at a joint turns into a kick: the setpoint's
  rate steps within one controller period (``dt`` = 2 ms); the moment
  integrators, the clamps to +-32000 and ``massThrust * thrust``;
- ``power_distribution_quadrotor.c``: ``powerDistributionLegacy`` (int16
  halves of roll and pitch, int32 motor commands: the *uncapped* commands this
  check reports, full scale 65535), ``motors.c``'s battery compensation (the
  Crazyflie 2.1+ thrust curve of ``platform_defaults_cf2.h``: a command asks for
  ``u / 65535 * THRUST_MAX``, turned into a motor voltage at a 3.7-V battery)
  and ``powerDistributionCap`` (every motor lowered by the largest excess, so a
  saturating command costs thrust, not only attitude); idle thrust 0;
- the stabilizer loop at ``RATE_MAIN_LOOP`` = 1 kHz (setpoint, controller,
  motors, in that order within a tick) and the gyro's 2-pole low-pass at
  80 Hz (``GYRO_LPF_CUTOFF_FREQ``, ``lpf2pApply`` every sample) that the
  controller's rate terms read.

The airframe is the one the SE(3) check flies (:mod:`.quadrotor`: RotorPy's
Crazyflie, its 72-ms motor lag, rotor drag, RK4 at the firmware's 1-kHz tick),
with one change: its yaw moment per newton of thrust is the firmware's
measured ``THRUST2TORQUE`` (7.0 mm) instead of RotorPy's ``k_m / k_eta``
(34 mm, its notes call its drag coefficients "mostly made up"); with RotorPy's,
the firmware's yaw gains, tuned for the real airframe, drive a yaw limit
cycle that saturates the motors of every plan. The firmware's rotor M1..M4 sit
at front right, back right, back left, front left (RotorPy's r2, r3, r4, r1).
The controller sees the true state (no estimator); its ``ctrlMel.mass`` is the
airframe's, the other gains the firmware's defaults. The drones start on the
floor with their motors stopped and stand on it until they lift (as
Crazyswarm2's rigid-body model does).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from .quadrotor import _step

_OPTS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")
GRAVITY = 9.81                    # the firmware's GRAV / GRAVITY_MAGNITUDE and Crazyswarm2's g
UINT16_MAX = 65535
MAIN_RATE = 1000                  # RATE_MAIN_LOOP
ATTITUDE_RATE = 500               # ATTITUDE_RATE: the Mellinger controller
HL_RATE = 100                     # RATE_HL_COMMANDER: the trajectory's setpoints
#: m, the Crazyflie 2.1+'s yaw moment per newton of thrust (platform_defaults_cf2.h)
THRUST2TORQUE = 0.0069928948992470565
GYRO_LPF_CUTOFF = 80.0           # Hz, sensors_bmi088_bmp3xx.c's GYRO_LPF_CUTOFF_FREQ (sampled at 1 kHz)
#: how long after a joint the joint's kick is looked for (s)
JOINT_WINDOW = 0.05


@dataclass(frozen=True)
class Mellinger:
    """``controllerMellinger_t``'s defaults (``controller_mellinger.c``), the
    mass excepted (the airframe's, see the module docstring)."""

    mass: float = 0.034
    massThrust: float = 132000.0
    kp_xy: float = 0.4
    kd_xy: float = 0.2
    ki_xy: float = 0.05
    i_range_xy: float = 2.0
    kp_z: float = 1.25
    kd_z: float = 0.4
    ki_z: float = 0.05
    i_range_z: float = 0.4
    kR_xy: float = 70000.0
    kw_xy: float = 20000.0
    ki_m_xy: float = 0.0
    i_range_m_xy: float = 1.0
    kR_z: float = 60000.0
    kw_z: float = 12000.0
    ki_m_z: float = 500.0
    i_range_m_z: float = 1500.0
    kd_omega_rp: float = 200.0

    def array(self) -> np.ndarray:
        return np.array([getattr(self, f) for f in self.__dataclass_fields__], dtype=np.float64)


#: ``stabilizer.controller`` values (stabilizer_types.h ``ControllerType``; 0 picks the build's default, PID)
CONTROLLER_NAMES = {0: "auto-select", 1: "PID", 2: "Mellinger", 3: "INDI", 4: "Brescianini", 5: "Lee"}
#: the controller a plan's firmware check flies, and so the one the drones must run
PLAN_CONTROLLER = 2
#: the firmware parameters (group ctrlMel) of the gains the check models; the mass is the airframe's, a
#: property of the drone rather than a tuning, so it is recorded but not required on board
MELLINGER_GROUP = "ctrlMel"


def controller_name(value) -> str:
    """``stabilizer.controller``'s value in words (``2 (Mellinger)``)."""
    v = int(value)
    return f"{v} ({CONTROLLER_NAMES.get(v, 'unknown to this tool')})"


def controller_record(gains: Mellinger | None = None) -> dict:
    """What a plan records of the controller its checks modelled: ``stabilizer.controller``,
    its name, and the gains that set-up requires on board (``ctrlMel.*`` as the check flew them),
    with the mass it assumed."""
    if gains is None:
        from .quadrotor import crazyflie

        gains = Mellinger(mass=crazyflie()[1]["mass"])
    params = {f"{MELLINGER_GROUP}.{k}": float(getattr(gains, k)) for k in gains.__dataclass_fields__ if k != "mass"}
    return {"stabilizer.controller": PLAN_CONTROLLER, "name": CONTROLLER_NAMES[PLAN_CONTROLLER],
            "gains": params, "mass_kg": float(gains.mass),
            "model": "controller_mellinger.c with the firmware's default gains (drake_mfc.flight.planning.firmware)"}


@dataclass(frozen=True)
class Motors:
    """The firmware's thrust model of a Crazyflie 2.1+ (``platform_defaults_cf2.h``,
    ``CONFIG_ENABLE_THRUST_BAT_COMPENSATED``, its default): a motor command ``u``
    (0..65535) asks for ``u / 65535 * thrust_max`` N (none below ``thrust_min``);
    ``motorsCompensateBatteryVoltage`` turns that into the motor voltage of the
    cubic fit ``thrust(v)``, as a PWM ratio of the supply voltage."""

    vmotor2thrust: tuple = (-0.02476537915958403, 0.06523793527519485, -0.026792504967750107, 0.006776789303971145)
    thrust_min: float = 0.012817578393224994
    thrust_max: float = 0.12
    #: V: a battery at mid-charge ("3.7V mid-charge", motors.c)
    supply_voltage: float = 3.7

    def array(self) -> np.ndarray:
        return np.array([*self.vmotor2thrust, self.thrust_min, self.thrust_max, self.supply_voltage])


def lpf2p(sample_freq: float, cutoff_freq: float) -> np.ndarray:
    """``lpf2pSetCutoffFreq``'s coefficients b0, b1, b2, a1, a2 (``filter.c``);
    ``cutoff_freq`` 0: no filter."""
    if cutoff_freq <= 0:
        return np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    ohm = math.tan(math.pi / (sample_freq / cutoff_freq))
    c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
    b0 = ohm * ohm / c
    return np.array([b0, 2.0 * b0, b0, 2.0 * (ohm * ohm - 1.0) / c,
                     (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c])


def rate_setpoint(acc: np.ndarray, jerk: np.ndarray) -> np.ndarray:
    """``poly4d_eval``'s angular-rate feed-forward (rad/s, body x and y; yaw 0):
    ``acc``, ``jerk`` ``[..., 3]``."""
    thrust = acc + np.array([0.0, 0.0, GRAVITY])
    mag = np.linalg.norm(thrust, axis=-1, keepdims=True)
    zb = thrust / mag
    yb = np.cross(zb, np.array([1.0, 0.0, 0.0]))
    yb /= np.linalg.norm(yb, axis=-1, keepdims=True)
    xb = np.cross(yb, zb)
    h = (jerk - np.sum(jerk * zb, axis=-1, keepdims=True) * zb) / mag
    return np.stack([-np.sum(h * yb, axis=-1), np.sum(h * xb, axis=-1)], axis=-1)


@nb.njit(**_OPTS)
def _clamp(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@nb.njit(**_OPTS)
def _thrust(v, mo):
    """The cubic fit: N of one motor at ``v`` volts (none below zero)."""
    return max(mo[0] + v * (mo[1] + v * (mo[2] + v * mo[3])), 0.0)


@nb.njit(**_OPTS)
def _cbrt(x):
    return math.copysign(abs(x) ** (1.0 / 3.0), x)


@nb.njit(**_OPTS)
def _compensate(u, mo):
    """``motorsCompensateBatteryVoltage``: the PWM (0..65535 and beyond) that gives
    motor command ``u``'s thrust at the supply voltage (Cardano's inverse of the cubic)."""
    thrust = (u / 65535.0) * mo[5]
    if thrust < mo[4]:
        return 0.0
    c0, c1, c2, c3 = mo[0], mo[1], mo[2], mo[3]
    p = -c2 / (3 * c3)
    q = p * p * p + (c2 * c1 - 3 * c3 * (c0 - thrust)) / (6 * c3 * c3)
    r = c1 / (3 * c3)
    qrp = math.sqrt(q * q + (r - p * p) * (r - p * p) * (r - p * p))
    v = _cbrt(q + qrp) + _cbrt(q - qrp) + p
    return UINT16_MAX * (v / mo[6])


@nb.njit(**_OPTS)
def _gyro(s, lp, lpf):
    """The gyro, sampled and low-passed (lpf2pApply) on each body axis; ``lp`` holds the
    filters' delay elements ``[d1x, d2x, d1y, d2y, d1z, d2z]``."""
    b0, b1, b2, a1, a2 = lpf[0], lpf[1], lpf[2], lpf[3], lpf[4]
    d0 = s[10] - lp[0] * a1 - lp[1] * a2
    gfx = d0 * b0 + lp[0] * b1 + lp[1] * b2
    lp[1], lp[0] = lp[0], d0
    d0 = s[11] - lp[2] * a1 - lp[3] * a2
    gfy = d0 * b0 + lp[2] * b1 + lp[3] * b2
    lp[3], lp[2] = lp[2], d0
    d0 = s[12] - lp[4] * a1 - lp[5] * a2
    gfz = d0 * b0 + lp[4] * b1 + lp[5] * b2
    lp[5], lp[4] = lp[4], d0
    return gfx, gfy, gfz


@nb.njit(**_OPTS)
def _mellinger(s, t_, gfx, gfy, gfz, gains, dt_c, c):
    """controllerMellinger with a yaw setpoint of 0 (modeAbs) and mode.x == modeAbs: the
    thrust and the int16 roll, pitch and yaw commands. ``c`` is the controller's memory
    ``[ie_x, ie_y, ie_z, iem_x, iem_y, iem_z, prev_w_roll, prev_w_pitch, prev_sp_roll, prev_sp_pitch]``."""
    (mass_c, massThrust, kp_xy, kd_xy, ki_xy, i_range_xy, kp_z, kd_z, ki_z, i_range_z, kR_xy, kw_xy, ki_m_xy,
     i_range_m_xy, kR_z, kw_z, ki_m_z, i_range_m_z, kd_omega_rp) = (
        gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], gains[6], gains[7], gains[8], gains[9],
        gains[10], gains[11], gains[12], gains[13], gains[14], gains[15], gains[16], gains[17], gains[18])
    px, py, pz, vx, vy, vz = s[0], s[1], s[2], s[3], s[4], s[5]
    x, yq, z, w = s[6], s[7], s[8], s[9]
    ex, ey, ez = t_[0] - px, t_[1] - py, t_[2] - pz
    evx, evy, evz = t_[3] - vx, t_[4] - vy, t_[5] - vz
    c[2] = _clamp(c[2] + ez * dt_c, -i_range_z, i_range_z)
    c[0] = _clamp(c[0] + ex * dt_c, -i_range_xy, i_range_xy)
    c[1] = _clamp(c[1] + ey * dt_c, -i_range_xy, i_range_xy)
    zx = 2 * (x * z + w * yq)                       # quat2rotmat's third column
    zy = 2 * (yq * z - w * x)
    zz = 1 - 2 * x * x - 2 * yq * yq
    tx = mass_c * t_[6] + kp_xy * ex + kd_xy * evx + ki_xy * c[0]
    ty = mass_c * t_[7] + kp_xy * ey + kd_xy * evy + ki_xy * c[1]
    tz = mass_c * (t_[8] + GRAVITY) + kp_z * ez + kd_z * evz + ki_z * c[2]
    current_thrust = tx * zx + ty * zy + tz * zz
    n = math.sqrt(tx * tx + ty * ty + tz * tz)
    zdx, zdy, zdz = tx / n, ty / n, tz / n
    # y_des = normalize(z_des x (cos 0, sin 0, 0)); x_des = y_des x z_des
    n = math.sqrt(zdz * zdz + zdy * zdy)
    ydx, ydy, ydz = 0.0, zdz / n, -zdy / n
    xdx = ydy * zdz - ydz * zdy
    xdy = ydz * zdx - ydx * zdz
    xdz = ydx * zdy - ydy * zdx
    eRx = ((-1 + 2 * x * x + 2 * yq * yq) * ydz + zdy
           - 2 * (x * ydx * z + yq * ydy * z - x * yq * zdx + x * x * zdy + z * z * zdy - yq * z * zdz)
           + 2 * w * (-(yq * ydx) - z * zdx + x * (ydy + zdz)))
    eRy = (xdz - zdx - 2 * (x * x * xdz + yq * (xdz * yq - xdy * z) - (yq * yq + z * z) * zdx
                            + x * (-(xdx * z) + yq * zdy + z * zdz)
                            + w * (x * xdy + z * zdy - yq * (xdx + zdz))))
    eRz = (ydx - 2 * (yq * (x * xdx + yq * ydx - x * ydy) + w * (x * xdz + yq * ydz))
           + 2 * (-(xdz * yq) + w * (xdx + ydy) + x * ydz) * z - 2 * ydx * z * z
           + xdy * (-1 + 2 * x * x + 2 * z * z))
    eRy = -eRy                                      # the Crazyflie's legacy pitch
    sp_roll, sp_pitch = t_[12], t_[13]
    g_roll, g_pitch, g_yaw = gfx, -gfy, gfz
    ewx = sp_roll - g_roll
    ewy = -sp_pitch - g_pitch
    ewz = 0.0 - g_yaw
    ed_roll = ((sp_roll - c[8]) - (g_roll - c[6])) / dt_c
    ed_pitch = (-(sp_pitch - c[9]) - (g_pitch - c[7])) / dt_c
    c[6], c[7] = g_roll, g_pitch
    c[8], c[9] = sp_roll, sp_pitch
    c[3] = _clamp(c[3] - eRx * dt_c, -i_range_m_xy, i_range_m_xy)
    c[4] = _clamp(c[4] - eRy * dt_c, -i_range_m_xy, i_range_m_xy)
    c[5] = _clamp(c[5] - eRz * dt_c, -i_range_m_z, i_range_m_z)
    Mx = -kR_xy * eRx + kw_xy * ewx + ki_m_xy * c[3] + kd_omega_rp * ed_roll
    My = -kR_xy * eRy + kw_xy * ewy + ki_m_xy * c[4] + kd_omega_rp * ed_pitch
    Mz = -kR_z * eRz + kw_z * ewz + ki_m_z * c[5]
    thrust_cmd = massThrust * current_thrust
    if thrust_cmd > 0:
        return (thrust_cmd, int(_clamp(Mx, -32000.0, 32000.0)),       # int16 fields: truncated
                int(_clamp(My, -32000.0, 32000.0)), int(_clamp(-Mz, -32000.0, 32000.0)))
    for i in range(6):
        c[i] = 0.0
    return thrust_cmd, 0, 0, 0


@nb.njit(**_OPTS)
def _power(thrust_cmd, roll_cmd, pitch_cmd, yaw_cmd, mo, sc, cmd):
    """powerDistributionLegacy (int16 halves, int32 motor commands), batteryCompensation,
    powerDistributionCap (idle thrust 0), then each motor's rotor speed into ``cmd`` (RotorPy's
    rotors r1..r4 are M4, M1, M2, M3); returns the largest uncapped command and whether it
    passed full scale."""
    k_eta, w_min, w_max = sc[2], sc[9], sc[10]
    r = int(roll_cmd / 2.0)
    p = int(pitch_cmd / 2.0)
    m1 = int(thrust_cmd - r + p + yaw_cmd)
    m2 = int(thrust_cmd - r - p - yaw_cmd)
    m3 = int(thrust_cmd + r - p + yaw_cmd)
    m4 = int(thrust_cmd + r + p - yaw_cmd)
    hi = max(max(m1, m2), max(m3, m4))
    c1, c2, c3, c4 = (int(_compensate(m1, mo)), int(_compensate(m2, mo)), int(_compensate(m3, mo)),
                      int(_compensate(m4, mo)))
    top = max(max(c1, c2), max(c3, c4), 0)
    red = top - UINT16_MAX if top > UINT16_MAX else 0
    for j, c in ((0, c4), (1, c1), (2, c2), (3, c3)):
        f = _thrust(mo[6] * max(c - red, 0) / UINT16_MAX, mo)
        cmd[j] = min(max(math.sqrt(f / k_eta), w_min), w_max)
    return float(hi), hi > UINT16_MAX


@nb.njit(parallel=True, **_OPTS)
def _fly(sp, floor, x0, gains, mo, lpf, hl_every, ctl_every, sc, I, Iinv, rotors, dirs, drag,
         peak, error, capped):
    """``sp`` ``[H, B, 14]``: per high-level update, position, velocity,
    acceleration, jerk and the rate setpoint about body x and y (rad/s). One drone
    per batch element, one firmware tick (1 ms) a step; writes per tick the
    largest uncapped motor command, the tracking error and whether a command
    passed full scale. Each tick: the gyro's filter; every ``hl_every`` ticks the
    high-level setpoint; every ``ctl_every`` the Mellinger controller and the power
    distribution; then RotorPy's Crazyflie one RK4 step, standing on the floor."""
    H, B = sp.shape[0], sp.shape[1]
    ticks = peak.shape[0]
    dt_c = ctl_every / float(MAIN_RATE)                       # the controller's period (s)
    dt = 1.0 / MAIN_RATE
    for b in nb.prange(B):
        s = np.zeros(20)
        s[0], s[1], s[2], s[9] = x0[b, 0], x0[b, 1], x0[b, 2], 1.0
        y = np.empty(20)
        k1, k2, k3, k4 = np.empty(20), np.empty(20), np.empty(20), np.empty(20)
        cmd = np.zeros(4)
        R = np.empty((3, 3))
        ctl = np.zeros(10)                                    # the controller's integrals and last rates
        lp = np.zeros(6)                                      # the gyro filters' delay elements
        peak_now, capped_now = 0.0, False
        h = 0
        for k in range(ticks):
            gfx, gfy, gfz = _gyro(s, lp, lpf)
            if k % hl_every == 0:
                h = min(k // hl_every, H - 1)
            t_ = sp[h, b]
            if k % ctl_every == 0:
                thrust_cmd, roll_cmd, pitch_cmd, yaw_cmd = _mellinger(s, t_, gfx, gfy, gfz, gains, dt_c, ctl)
                peak_now, capped_now = _power(thrust_cmd, roll_cmd, pitch_cmd, yaw_cmd, mo, sc, cmd)
            peak[k, b] = peak_now
            capped[k, b] = capped_now
            error[k, b] = math.sqrt((s[0] - t_[0]) ** 2 + (s[1] - t_[1]) ** 2 + (s[2] - t_[2]) ** 2)
            # RotorPy's Crazyflie, one RK4 step of the tick (quadrotor._step, as the SE(3) check steps it)
            _step(s, cmd, dt, sc, I, Iinv, rotors, dirs, drag, y, k1, k2, k3, k4, R)
            if s[2] < floor[b]:                                 # standing on the floor (as Crazyswarm2's model)
                s[2] = floor[b]
                for i in (3, 4, 5, 10, 11, 12):
                    s[i] = 0.0


@dataclass
class FirmwareFlight:
    """The plan flown through the firmware's chain: per tick (1 kHz) the largest
    uncapped motor command and the tracking error, and per-drone figures."""

    names: list[str]
    t: np.ndarray                 # [ticks] s from the take-off command
    peak: np.ndarray              # [ticks, N] largest uncapped motor command (PWM units)
    error: np.ndarray             # [ticks, N] m from the setpoint
    capped: np.ndarray            # [ticks, N] the cap lowered the motors
    joints: np.ndarray            # [J] s from the take-off command: where pieces join (the plan's start too)
    timeline: dict
    hover_command: float          # massThrust * mass * g: the motors' command at hover
    model: str
    joint_window: float = JOINT_WINDOW
    seconds: float = 0.0
    per_drone: list[dict] = field(default_factory=list)

    def summarise(self) -> None:
        near = np.zeros(len(self.t), dtype=bool)
        for tj in self.joints:
            near |= (self.t >= tj) & (self.t < tj + self.joint_window)
        dt = 1.0 / MAIN_RATE
        self.per_drone = []
        for i, n in enumerate(self.names):
            g = int(np.argmax(self.peak[:, i]))
            d = {"name": n, "peak_motor": float(self.peak[g, i]), "peak_motor_t": float(self.t[g]),
                 "saturated_s": float(self.capped[:, i].sum() * dt),
                 "max_error": float(self.error[:, i].max())}
            if near.any():
                gj = int(np.flatnonzero(near)[np.argmax(self.peak[near, i])])
                d["peak_motor_at_joints"], d["peak_motor_at_joints_t"] = float(self.peak[gj, i]), float(self.t[gj])
                d["peak_motor_between_joints"] = float(self.peak[~near, i].max()) if (~near).any() else 0.0
            self.per_drone.append(d)

    def worst(self, key: str) -> dict:
        return max(self.per_drone, key=lambda d: d.get(key, -math.inf))


def airframe() -> tuple:
    """RotorPy's Crazyflie with its yaw moment from the firmware's ``THRUST2TORQUE``
    (see the module docstring): the kernel's parameters and the dict."""
    from .quadrotor import Quadrotor, crazyflie

    _, qp = crazyflie()
    qp = dict(qp, k_m=THRUST2TORQUE * qp["k_eta"])
    return Quadrotor.from_params(qp), qp


def hover_command(gains: Mellinger) -> float:
    """The motor command of a hover with ``gains``: ``massThrust * mass * g``."""
    return gains.massThrust * gains.mass * GRAVITY


def setpoints(polys, standing: np.ndarray, arena, t: np.ndarray) -> np.ndarray:
    """What the high-level commander hands the controller at times ``t``:
    ``[len(t), N, 14]`` position, velocity, acceleration, jerk (m, s) and the
    angular-rate feed-forward about body x and y (rad/s)."""
    from .closedloop import reference

    ref = reference(polys, standing, arena, t, derivatives=4)           # [4, T, N, 3]
    out = np.empty(ref.shape[1:3] + (14,))
    for k in range(4):
        out[..., 3 * k:3 * k + 3] = ref[k]
    out[..., 12:14] = rate_setpoint(ref[2], ref[3])
    return out


def fly(polys, names: list[str], standing: np.ndarray, arena, *, gains: Mellinger | None = None,
        motors: Motors | None = None) -> FirmwareFlight:
    """Fly every drone's take-off, plan and landing (as ``upload --start`` flies
    them, :func:`.closedloop.reference`) through the firmware's chain."""
    from ..timeline import flight_timeline

    t_wall = time.perf_counter()
    model, qp = airframe()
    gains = gains or Mellinger(mass=qp["mass"])
    motors = motors or Motors()
    N = len(polys)
    standing = np.asarray(standing, dtype=np.float64).reshape(N, 3)
    tl = flight_timeline(arena, max(p.duration for p in polys))
    ticks = int(math.ceil(tl["done"] * MAIN_RATE)) + 1
    hl_every, ctl_every = MAIN_RATE // HL_RATE, MAIN_RATE // ATTITUDE_RATE
    H = -(-ticks // hl_every)
    sp = np.ascontiguousarray(setpoints(polys, standing, arena, np.arange(H) / HL_RATE))
    peak = np.empty((ticks, N), dtype=np.float32)
    error = np.empty((ticks, N), dtype=np.float32)
    capped = np.empty((ticks, N), dtype=np.bool_)
    m = model
    _fly(sp, np.ascontiguousarray(standing[:, 2]), np.ascontiguousarray(standing), gains.array(), motors.array(),
         lpf2p(MAIN_RATE, GYRO_LPF_CUTOFF), hl_every, ctl_every, m.scalars, m.inertia, m.inv_inertia, m.rotors,
         m.directions, m.drag, peak, error, capped)
    starts = np.unique(np.concatenate([tl["start"] + np.concatenate([[0.0], np.cumsum(p.durations)[:-1]])
                                       for p in polys]))
    ff = FirmwareFlight(list(names), np.arange(ticks) / MAIN_RATE, peak, error, capped, starts, tl,
                        hover_command(gains), model="the firmware's high-level commander, Mellinger controller and "
                        "power distribution on RotorPy's Crazyflie (yaw moment from THRUST2TORQUE)")
    ff.summarise()
    ff.seconds = time.perf_counter() - t_wall
    return ff


__all__ = ["Motors", "Mellinger", "CONTROLLER_NAMES", "PLAN_CONTROLLER", "controller_name", "controller_record", "hover_command", "FirmwareFlight", "fly", "rate_setpoint", "setpoints", "airframe", "UINT16_MAX"]
