"""RotorPy's batched Crazyflie and SE(3) controller as one compiled loop.

The closed-loop check (:mod:`.closedloop`) flies every drone through RotorPy's
model (``rotorpy.vehicles.multirotor.BatchedMultirotor`` with
``control_abstraction="cmd_motor_speeds"``, ``aero=True``,
``integrator="rk4"``) under its geometric controller
(``rotorpy.controllers.quadrotor_control.BatchedSE3Control``). Those are torch
code written for GPUs: on a CPU with a batch of tens of drones every one of
their hundreds of tensor operations a step costs its dispatch, and a 70-s
flight at 100 Hz took 16-27 ms a step. This module is the same equations, in
the same order, as one numba loop per drone (a few microseconds a step):

- state ``[x (3), v (3), q (4, x y z w), w (3), wind (3), rotor speeds (4)]``;
- the controller's motor speeds, clipped to the rotor limits, held over the step;
- the derivative: motor lag ``(cmd - rotor) / tau_m``; ``q' = G(q)^T w / 2``
  minus the norm-keeping term ``2 q (|q|^2 - 1)``; the body wrench of rotor
  thrust ``k_eta rotor^2`` (plus translational lift ``k_h``), rotor drag
  ``-rotor K_d (v_body + w x r_k)``, flapping ``k_flap``, parasitic drag
  ``c_D``, yaw torque ``k_m rotor^2``; ``v' = (weight + R F) / m``,
  ``w' = I^-1 (M - w x I w)``;
- torchdiffeq's fixed-step ``rk4`` (its 3/8-rule variant), one step of ``dt``;
  then the quaternion is renormalised and the rotor speeds clipped (RotorPy's
  motor noise is zero for the Crazyflie).

Parameters come from RotorPy's ``crazyflie_params.quad_params`` (or any dict of
that shape). ``tests/flight/test_plan_realism.py`` flies the same flight
through RotorPy's torch classes and this kernel and pins them equal. One
difference is on RotorPy's side: it builds a few derivative buffers with
torch's default dtype, so in a process whose default is float32 (the command
line) its derivatives are rounded to float32; this kernel is float64 throughout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

_OPTS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")
GRAVITY = 9.81              # RotorPy's g (the model's and the controller's)
#: the SE(3) controller's position gains (BatchedSE3Control's defaults)
KP_POS = (6.5, 6.5, 15.0)
KD_POS = (4.0, 4.0, 9.0)


@dataclass(frozen=True)
class Quadrotor:
    """A multirotor's parameters in the kernel's arrays (from RotorPy's dict)."""

    scalars: np.ndarray        # mass, g, k_eta, k_m, k_d, k_z, k_h, k_flap, tau_m, w_min, w_max, kp_att, kd_att
    inertia: np.ndarray        # [3, 3]
    inv_inertia: np.ndarray    # [3, 3]
    rotors: np.ndarray         # [4, 3] rotor positions (m, body frame)
    directions: np.ndarray     # [4] yaw torque sign
    drag: np.ndarray           # [3] parasitic drag c_Dx, c_Dy, c_Dz
    tm_to_f: np.ndarray        # [4, 4] (thrust, moments) -> rotor thrusts
    kp_pos: np.ndarray         # [3]
    kd_pos: np.ndarray         # [3]

    @classmethod
    def from_params(cls, qp: dict) -> "Quadrotor":
        """RotorPy's parameter dict (e.g. ``crazyflie_params.quad_params``); the
        control allocation as BatchedMultirotorParams builds it."""
        rotors = np.array([np.asarray(qp["rotor_pos"][k], dtype=float) for k in qp["rotor_pos"]])
        if rotors.shape != (4, 3) or qp["num_rotors"] != 4:
            raise ValueError(f"the closed-loop kernel flies quadrotors: {qp['num_rotors']} rotors given")
        dirs = np.asarray(qp["rotor_directions"], dtype=float)
        inertia = np.array([[qp["Ixx"], qp["Ixy"], qp["Ixz"]], [qp["Ixy"], qp["Iyy"], qp["Iyz"]],
                            [qp["Ixz"], qp["Iyz"], qp["Izz"]]], dtype=float)
        k = qp["k_m"] / qp["k_eta"]
        f_to_tm = np.vstack((np.ones((1, 4)),
                             np.hstack([np.cross(r, np.array([0, 0, 1])).reshape(-1, 1)[0:2] for r in rotors]),
                             (k * dirs).reshape(1, -1)))
        sc = np.array([qp["mass"], GRAVITY, qp["k_eta"], qp["k_m"], qp["k_d"], qp["k_z"], qp["k_h"], qp["k_flap"],
                       qp["tau_m"], qp["rotor_speed_min"], qp["rotor_speed_max"], qp.get("kp_att", 3000.0),
                       qp.get("kd_att", 360.0)], dtype=float)
        return cls(sc, inertia, np.linalg.inv(inertia), rotors, dirs,
                   np.array([qp["c_Dx"], qp["c_Dy"], qp["c_Dz"]], dtype=float), np.linalg.inv(f_to_tm),
                   np.array(KP_POS), np.array(KD_POS))


def crazyflie() -> tuple[Quadrotor, dict]:
    """RotorPy's Crazyflie 2.x: the kernel's parameters and RotorPy's dict."""
    try:
        from rotorpy.vehicles.crazyflie_params import quad_params
    except ImportError as e:                                   # pragma: no cover - a dependency
        raise ImportError(f"the closed-loop check needs RotorPy's Crazyflie parameters (pip install rotorpy): {e}") \
            from None
    return Quadrotor.from_params(quad_params), quad_params


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[..., 4]`` (x y z w, w >= 0) of rotation matrices ``[..., 3, 3]``."""
    R = np.asarray(R, dtype=float)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cand = np.stack([1 + 2 * R[..., 0, 0] - tr, 1 + 2 * R[..., 1, 1] - tr, 1 + 2 * R[..., 2, 2] - tr, 1 + tr], -1)
    best = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    flat_R, flat_q, flat_b = R.reshape(-1, 3, 3), q.reshape(-1, 4), best.reshape(-1)
    for n in range(len(flat_b)):
        m, i = flat_R[n], flat_b[n]
        if i == 3:
            v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], 1 + m[0, 0] + m[1, 1] + m[2, 2]])
        else:
            j, k = (i + 1) % 3, (i + 2) % 3
            v = np.empty(4)
            v[i] = 1 - m[j, j] - m[k, k] + m[i, i]
            v[j] = m[j, i] + m[i, j]
            v[k] = m[k, i] + m[i, k]
            v[3] = m[k, j] - m[j, k]
        v /= np.linalg.norm(v)
        flat_q[n] = v if v[3] >= 0 else -v
    return q


@nb.njit(inline="always", **_OPTS)
def _rot(s, R):
    """roma.unitquat_to_rotmat of s[6:10] (no normalisation, as RotorPy calls it)."""
    x, y, z, w = s[6], s[7], s[8], s[9]
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    R[0, 0], R[0, 1], R[0, 2] = x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2


@nb.njit(**_OPTS)
def _deriv(s, cmd, sc, I, Iinv, rotors, dirs, drag, out, R):
    """BatchedMultirotor._s_dot_fn for one drone (cmd already clipped)."""
    mass, g, k_eta, k_m, k_d, k_z, k_h, k_flap, tau = sc[0], sc[1], sc[2], sc[3], sc[4], sc[5], sc[6], sc[7], sc[8]
    _rot(s, R)
    for k in range(4):
        out[16 + k] = (1.0 / tau) * (cmd[k] - s[16 + k])
    for i in range(3):
        out[i] = s[3 + i]
    q0, q1, q2, q3 = s[6], s[7], s[8], s[9]
    wx, wy, wz = s[10], s[11], s[12]
    # G^T w / 2 with G = [[q3, q2, -q1, -q0], [-q2, q3, q0, -q1], [q1, -q0, q3, -q2]]
    qd0 = 0.5 * (q3 * wx + -q2 * wy + q1 * wz)
    qd1 = 0.5 * (q2 * wx + q3 * wy + -q0 * wz)
    qd2 = 0.5 * (-q1 * wx + q0 * wy + q3 * wz)
    qd3 = 0.5 * (-q0 * wx + -q1 * wy + -q2 * wz)
    err = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3 - 1
    out[6] = qd0 - err * (2 * q0)
    out[7] = qd1 - err * (2 * q1)
    out[8] = qd2 - err * (2 * q2)
    out[9] = qd3 - err * (2 * q3)
    # airspeed in the body frame: R^T (v - wind)
    ax, ay, az = s[3] - s[13], s[4] - s[14], s[5] - s[15]
    bx = R[0, 0] * ax + R[1, 0] * ay + R[2, 0] * az
    by = R[0, 1] * ax + R[1, 1] * ay + R[2, 1] * az
    bz = R[0, 2] * ax + R[1, 2] * ay + R[2, 2] * az
    speed = math.sqrt(bx * bx + by * by + bz * bz)
    fx, fy, fz = -speed * (drag[0] * bx), -speed * (drag[1] * by), -speed * (drag[2] * bz)
    mx, my, mz = 0.0, 0.0, 0.0
    for k in range(4):
        rho = s[16 + k]
        rx, ry, rz = rotors[k, 0], rotors[k, 1], rotors[k, 2]
        lx = bx + (wy * rz - wz * ry)                # local airspeed: v_body + w x r_k
        ly = by + (wz * rx - wx * rz)
        lz = bz + (wx * ry - wy * rx)
        tx, ty, tz = 0.0, 0.0, k_eta * rho * rho + k_h * (lx * lx + ly * ly)
        hx, hy, hz = -rho * (k_d * lx), -rho * (k_d * ly), -rho * (k_z * lz)
        Fx, Fy, Fz = tx + hx, ty + hy, tz + hz
        fx += Fx
        fy += Fy
        fz += Fz
        mx += ry * Fz - rz * Fy                     # r_k x F_k
        my += rz * Fx - rx * Fz
        mz += rx * Fy - ry * Fx
        # flapping: -k_flap rho (l x e3); yaw torque: dir k_m rho^2 about z
        mx += -k_flap * rho * ly
        my += -k_flap * rho * (-lx)
        mz += dirs[k] * k_m * rho * rho
    for i in range(3):
        out[3 + i] = ((-mass * g if i == 2 else 0.0) + (R[i, 0] * fx + R[i, 1] * fy + R[i, 2] * fz)) / mass
    Iw0 = I[0, 0] * wx + I[0, 1] * wy + I[0, 2] * wz
    Iw1 = I[1, 0] * wx + I[1, 1] * wy + I[1, 2] * wz
    Iw2 = I[2, 0] * wx + I[2, 1] * wy + I[2, 2] * wz
    r0 = mx - (wy * Iw2 - wz * Iw1)
    r1 = my - (wz * Iw0 - wx * Iw2)
    r2 = mz - (wx * Iw1 - wy * Iw0)
    for i in range(3):
        out[10 + i] = Iinv[i, 0] * r0 + Iinv[i, 1] * r1 + Iinv[i, 2] * r2
        out[13 + i] = 0.0


@nb.njit(**_OPTS)
def _se3(s, p, v, a, sc, I, tm_to_f, kp, kd, cmd, R, Rd):
    """BatchedSE3Control.update for one drone, yaw 0: the commanded motor speeds
    (signed square roots, before the rotor limits)."""
    mass, g, k_eta, kp_att, kd_att = sc[0], sc[1], sc[2], sc[11], sc[12]
    F = np.empty(3)
    for i in range(3):
        F[i] = mass * (-kp[i] * (s[i] - p[i]) - kd[i] * (s[3 + i] - v[i]) + a[i] + (g if i == 2 else 0.0))
    _rot(s, R)
    u1 = F[0] * R[0, 2] + F[1] * R[1, 2] + F[2] * R[2, 2]
    n = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
    b3x, b3y, b3z = F[0] / n, F[1] / n, F[2] / n
    cx, cy, cz = b3y * 0.0 - b3z * 0.0, b3z * 1.0 - b3x * 0.0, b3x * 0.0 - b3y * 1.0      # b3 x (1, 0, 0)
    n = math.sqrt(cx * cx + cy * cy + cz * cz)
    b2x, b2y, b2z = cx / n, cy / n, cz / n
    Rd[0, 0], Rd[1, 0], Rd[2, 0] = b2y * b3z - b2z * b3y, b2z * b3x - b2x * b3z, b2x * b3y - b2y * b3x
    Rd[0, 1], Rd[1, 1], Rd[2, 1] = b2x, b2y, b2z
    Rd[0, 2], Rd[1, 2], Rd[2, 2] = b3x, b3y, b3z
    S = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            x = 0.0
            y = 0.0
            for k in range(3):
                x += Rd[k, i] * R[k, j]
                y += R[k, i] * Rd[k, j]
            S[i, j] = 0.5 * (x - y)
    e0, e1, e2 = -S[1, 2], S[0, 2], -S[0, 1]
    wx, wy, wz = s[10], s[11], s[12]
    t0, t1, t2 = -kp_att * e0 - kd_att * wx, -kp_att * e1 - kd_att * wy, -kp_att * e2 - kd_att * wz
    Iw0 = I[0, 0] * wx + I[0, 1] * wy + I[0, 2] * wz
    Iw1 = I[1, 0] * wx + I[1, 1] * wy + I[1, 2] * wz
    Iw2 = I[2, 0] * wx + I[2, 1] * wy + I[2, 2] * wz
    TM = np.empty(4)
    TM[0] = u1
    TM[1] = I[0, 0] * t0 + I[0, 1] * t1 + I[0, 2] * t2 + (wy * Iw2 - wz * Iw1)
    TM[2] = I[1, 0] * t0 + I[1, 1] * t1 + I[1, 2] * t2 + (wz * Iw0 - wx * Iw2)
    TM[3] = I[2, 0] * t0 + I[2, 1] * t1 + I[2, 2] * t2 + (wx * Iw1 - wy * Iw0)
    for k in range(4):
        f = 0.0
        for j in range(4):
            f += tm_to_f[k, j] * TM[j]
        c = f / k_eta
        cmd[k] = math.copysign(math.sqrt(abs(c)), c) if c != 0.0 else 0.0


@nb.njit(**_OPTS)
def _step(s, cmd, dt, sc, I, Iinv, rotors, dirs, drag, y, k1, k2, k3, k4, R):
    """One step of ``dt`` with the motors held at ``cmd``: torchdiffeq's rk4 (the 3/8
    rule), then the quaternion renormalised and the rotor speeds clipped; ``y``,
    ``k1``..``k4``, ``R`` are scratch."""
    w_min, w_max = sc[9], sc[10]
    _deriv(s, cmd, sc, I, Iinv, rotors, dirs, drag, k1, R)
    for i in range(20):
        y[i] = s[i] + dt * k1[i] * (1.0 / 3.0)
    _deriv(y, cmd, sc, I, Iinv, rotors, dirs, drag, k2, R)
    for i in range(20):
        y[i] = s[i] + dt * (k2[i] - k1[i] * (1.0 / 3.0))
    _deriv(y, cmd, sc, I, Iinv, rotors, dirs, drag, k3, R)
    for i in range(20):
        y[i] = s[i] + dt * (k1[i] - k2[i] + k3[i])
    _deriv(y, cmd, sc, I, Iinv, rotors, dirs, drag, k4, R)
    for i in range(20):
        s[i] = s[i] + (k1[i] + 3 * (k2[i] + k3[i]) + k4[i]) * dt * 0.125
    n = math.sqrt(s[6] ** 2 + s[7] ** 2 + s[8] ** 2 + s[9] ** 2)
    for i in range(6, 10):
        s[i] = s[i] / n
    for i in range(16, 20):
        s[i] = min(max(s[i], w_min), w_max)


@nb.njit(parallel=True, **_OPTS)
def _fly(ref, s0, dt, sc, I, Iinv, rotors, dirs, drag, tm_to_f, kp, kd, pos, thrust, motor, tilt):
    steps, B = ref.shape[1], ref.shape[2]
    k_eta, w_min, w_max = sc[2], sc[9], sc[10]
    for b in nb.prange(B):
        s = s0[b].copy()
        y = np.empty(20)
        k1, k2, k3, k4 = np.empty(20), np.empty(20), np.empty(20), np.empty(20)
        cmd = np.empty(4)
        R, Rd = np.empty((3, 3)), np.empty((3, 3))
        for t in range(steps):
            pos[t, b, 0], pos[t, b, 1], pos[t, b, 2] = s[0], s[1], s[2]
            thrust[t, b] = k_eta * (s[16] ** 2 + s[17] ** 2 + s[18] ** 2 + s[19] ** 2)
            _rot(s, R)
            tilt[t, b] = math.degrees(math.acos(min(1.0, max(-1.0, R[2, 2]))))
            _se3(s, ref[0, t, b], ref[1, t, b], ref[2, t, b], sc, I, tm_to_f, kp, kd, cmd, R, Rd)
            m = 0.0
            for k in range(4):
                m = max(m, abs(cmd[k]))
                cmd[k] = min(max(cmd[k], w_min), w_max)
            motor[t, b] = m
            _step(s, cmd, dt, sc, I, Iinv, rotors, dirs, drag, y, k1, k2, k3, k4, R)


def fly_batch(model: Quadrotor, ref: np.ndarray, state0: np.ndarray, dt: float):
    """Fly ``B`` drones for ``steps`` steps of ``dt``: ``ref`` ``[3, steps, B, 3]``
    (position, velocity, acceleration asked for), ``state0`` ``[B, 20]`` (see the
    module docstring). Returns position ``[steps, B, 3]``, thrust ``[steps, B]``
    (N, from the rotor speeds), motor ``[steps, B]`` (the largest commanded rotor
    speed before the limit, rad/s) and tilt ``[steps, B]`` (degrees), each sampled
    at the start of its step."""
    ref = np.ascontiguousarray(ref, dtype=np.float64)
    state0 = np.ascontiguousarray(state0, dtype=np.float64)
    _, steps, B, _ = ref.shape
    if state0.shape != (B, 20):
        raise ValueError(f"state0: shape {state0.shape}, expected ({B}, 20)")
    pos = np.empty((steps, B, 3))
    thrust, motor, tilt = np.empty((steps, B)), np.empty((steps, B)), np.empty((steps, B))
    m = model
    _fly(ref, state0, float(dt), m.scalars, m.inertia, m.inv_inertia, m.rotors, m.directions, m.drag, m.tm_to_f,
         m.kp_pos, m.kd_pos, pos, thrust, motor, tilt)
    return pos, thrust, motor, tilt


def fly_rotorpy(qp: dict, ref: np.ndarray, state0: np.ndarray, dt: float):
    """The reference of :func:`fly_batch`: the same flight through RotorPy's own
    torch classes (``BatchedMultirotor`` + ``BatchedSE3Control``), as the
    closed-loop check flew it before the kernel; same arguments and results."""
    import roma
    import torch
    from rotorpy.controllers.quadrotor_control import BatchedSE3Control
    from rotorpy.vehicles.multirotor import BatchedMultirotor, BatchedMultirotorParams

    _, steps, B, _ = ref.shape
    dev = torch.device("cpu")
    params = BatchedMultirotorParams([qp] * B, B, dev)
    D = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.double)
    s0 = D(state0)
    state = {"x": s0[:, 0:3].clone(), "v": s0[:, 3:6].clone(), "q": s0[:, 6:10].clone(), "w": s0[:, 10:13].clone(),
             "wind": s0[:, 13:16].clone(), "rotor_speeds": s0[:, 16:20].clone()}
    veh = BatchedMultirotor(params, B, {k: v.clone() for k, v in state.items()}, dev,
                            control_abstraction="cmd_motor_speeds", aero=True, integrator="rk4")
    ctl = BatchedSE3Control(params, B, dev)
    refs = [D(ref[k]) for k in range(3)]
    zeros3, zeros1 = torch.zeros(B, 3, dtype=torch.double), torch.zeros(B, dtype=torch.double)
    pos, thrust, motor, tilt = np.empty((steps, B, 3)), np.empty((steps, B)), np.empty((steps, B)), np.empty((steps, B))
    k_eta = qp["k_eta"]
    every = list(range(B))
    for s in range(steps):
        pos[s] = state["x"].numpy()
        thrust[s] = (k_eta * state["rotor_speeds"] ** 2).sum(dim=1).numpy()
        Rm = roma.unitquat_to_rotmat(state["q"])
        tilt[s] = np.degrees(np.arccos(np.clip(Rm[:, 2, 2].numpy(), -1.0, 1.0)))
        flat = {"x": refs[0][s], "x_dot": refs[1][s], "x_ddot": refs[2][s], "x_dddot": zeros3,
                "x_ddddot": zeros3, "yaw": zeros1, "yaw_dot": zeros1}
        c = ctl.update(0.0, state, flat, every)
        motor[s] = c["cmd_motor_speeds"].abs().max(dim=1).values.numpy()
        state = veh.step(state, c, dt, every)
    return pos, thrust, motor, tilt


__all__ = ["Quadrotor", "crazyflie", "fly_batch", "fly_rotorpy", "rotmat_to_quat"]
