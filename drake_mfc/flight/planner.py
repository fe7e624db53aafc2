"""The firmware's high-level planner for ``go_to``: one 7th-order piece from the current
setpoint (crazyflie-firmware planner.c ``plan_go_to_from``, pptraj.c ``poly7_nojerk``,
``piecewise_eval``), vectorised over drones.

The emulator flies these pieces (``twin/emulator.py``) and the closed loop predicts with the
same code the path each drone will fly from a command before it sends it
(``lab/closedloop.py``): the host knows every drone's setpoint exactly, since each piece
starts from the previous one's state at the moment the command arrives.

``go_to(relative, linear, x, y, z, yaw, duration)`` in the firmware:

- from the planner's current goal (position, velocity, acceleration of the piece or
  trajectory being flown; after its end the end point at rest), or, where the planner is
  stopped or disabled, from the state estimate with zero acceleration;
- relative: the target is added to that start position;
- smooth (``linear`` false): position, velocity and acceleration of the start, to the
  target at rest (zero velocity and acceleration), jerk zero at both ends;
- linear: the constant velocity (target - start) / duration at both ends, zero acceleration.

Yaw is left out (the swarm flies at yaw 0).
"""
from __future__ import annotations

import numpy as np

#: the planner's piece size (pptraj.h PP_SIZE: 8 coefficients, degree 7)
PP_SIZE = 8


def poly7_nojerk(T: float, x0, dx0, ddx0, xf, dxf, ddxf) -> np.ndarray:
    """Coefficients ``[..., 8]`` (ascending powers of the piece's time) of pptraj.c's
    ``poly7_nojerk``: position, velocity, acceleration at both ends, jerk zero at both;
    the arguments broadcast (one drone and axis a row). ``T <= 0``: the end state at once."""
    x0, dx0, ddx0, xf, dxf, ddxf = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in
                                                          (x0, dx0, ddx0, xf, dxf, ddxf)))
    c = np.zeros(x0.shape + (PP_SIZE,))
    if T <= 0.0:
        c[..., 0], c[..., 1], c[..., 2] = xf, dxf, ddxf / 2
        return c
    T2, T3 = T * T, T * T * T
    T4, T5, T6, T7 = T3 * T, T3 * T2, T3 * T3, T3 * T3 * T
    c[..., 0] = x0
    c[..., 1] = dx0
    c[..., 2] = ddx0 / 2
    c[..., 4] = -(5 * (14 * x0 - 14 * xf + 8 * T * dx0 + 6 * T * dxf + 2 * T2 * ddx0 - T2 * ddxf)) / (2 * T4)
    c[..., 5] = (84 * x0 - 84 * xf + 45 * T * dx0 + 39 * T * dxf + 10 * T2 * ddx0 - 7 * T2 * ddxf) / T5
    c[..., 6] = -(140 * x0 - 140 * xf + 72 * T * dx0 + 68 * T * dxf + 15 * T2 * ddx0 - 13 * T2 * ddxf) / (2 * T6)
    c[..., 7] = (2 * (10 * x0 - 10 * xf + 5 * T * dx0 + 5 * T * dxf + T2 * ddx0 - T2 * ddxf)) / T7
    return c


_D1 = np.arange(1, PP_SIZE, dtype=float)            # d/dt of sum c_k t^k: c_k k t^(k-1)
_D2 = _D1[1:] * np.arange(1, PP_SIZE - 1, dtype=float)


def _powers(t: np.ndarray) -> np.ndarray:
    return np.asarray(t, dtype=float)[..., None] ** np.arange(PP_SIZE)


def go_to_piece(start_pos, start_vel, start_acc, target, duration: float, relative: bool = False,
                linear: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``plan_go_to_from``'s piece for one drone or many: ``(coefficients [..., 3, 8],
    the absolute target [..., 3])``; positions in metres, ``duration`` s."""
    p0, v0, a0, goal = (np.asarray(v, dtype=float) for v in (start_pos, start_vel, start_acc, target))
    if relative:
        goal = goal + p0
    if linear:
        vel = (goal - p0) / duration if duration > 0 else np.zeros_like(goal)
        return poly7_nojerk(duration, p0, vel, 0.0, goal, vel, 0.0), goal
    return poly7_nojerk(duration, p0, v0, a0, goal, 0.0, 0.0), goal


def evaluate(coeffs: np.ndarray, duration: float, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration ``[..., T, 3]`` of pieces ``[..., 3, 8]`` at
    times ``t`` (s from the piece's start, ``[T]`` or scalar) as ``piecewise_eval`` gives
    them: past the end, the end point at rest."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    tc = np.clip(t, 0.0, max(duration, 0.0))
    P = _powers(tc)                                               # [T, 8]
    pos = np.einsum("...dk,tk->...td", coeffs, P)
    vel = np.einsum("...dk,tk->...td", coeffs[..., 1:] * _D1, P[:, :-1])
    acc = np.einsum("...dk,tk->...td", coeffs[..., 2:] * _D2, P[:, :-2])
    after = t > duration
    if after.any():
        vel[..., after, :] = 0.0
        acc[..., after, :] = 0.0
    return pos, vel, acc


__all__ = ["PP_SIZE", "evaluate", "go_to_piece", "poly7_nojerk"]
