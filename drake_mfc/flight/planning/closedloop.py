"""The closed-loop check: every drone's plan flown through a quadrotor model.

RotorPy (``rotorpy``, Folk et al.) supplies the model and the controller: its
Crazyflie 2.x parameters (mass, inertia, rotor thrust and drag coefficients,
motor time constant, rotor-speed limits), its multirotor dynamics with motor
lag and rotor drag, and its geometric SE(3) tracking controller (Lee et al.),
batched in torch (``BatchedMultirotor``, ``BatchedSE3Control``) and
integrated with fixed-step RK4. This module only builds the reference each
drone follows and reads the results:

- the reference is what ``upload --start`` flies: the firmware's take-off
  (``plan_takeoff``: a 7th-order rest-to-rest polynomial from where the drone
  stands to ``takeoff.height``), ``HOVER_BEFORE_START`` s of hover, the
  plan's pieces (float32, as in memory), ``HOVER_BEFORE_LAND`` s of hover and
  the landing the same way down;
- every drone starts on the ground at rest with its motors at hover speed.

Each drone's tracking is independent of the others (the model has no
downwash), so the flight is cut into windows of ``WINDOW`` s simulated side by
side, each starting ``WARMUP`` s early from the reference state (hover
thrust along the reference acceleration) and kept only after its warm-up;
the first window starts from the ground. The error of a start state decays
long before the kept part; every seam is checked (where window k-1 ends,
window k, still in its warm-up, must be within ``SEAM_TOLERANCE``), and a
flight whose windows disagree (a jump in the plan) is flown straight through.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..timeline import HOVER_BEFORE_LAND, HOVER_BEFORE_START, flight_timeline  # noqa: F401
from .poly import PiecewisePoly, rest_to_rest

WINDOW = 2.0
WARMUP = 2.0
#: largest position difference (m) at a window seam before the flight is redone straight through
SEAM_TOLERANCE = 1e-3
GRAVITY = 9.81


def reference(polys: list[PiecewisePoly], standing: np.ndarray, arena, t: np.ndarray) -> np.ndarray:
    """Position, velocity and acceleration ``[3, len(t), N, 3]`` the drones are
    asked to fly at times ``t`` (s from the take-off command)."""
    N = len(polys)
    tl = flight_timeline(arena, max(p.duration for p in polys))
    out = np.zeros((3, len(t), N, 3))
    for i, p in enumerate(polys):
        last = p.evaluate(np.array([p.duration]))[0, :3]
        up = np.array([standing[i, 0], standing[i, 1], arena.takeoff.height])
        down = np.array([last[0], last[1], arena.landing.height])
        out[0, :, i] = up                                            # hover before the start
        m = (t >= tl["start"]) & (t < tl["start"] + p.duration)
        for k in range(3):
            out[k, m, i] = p.evaluate(t[m] - tl["start"], k)[:, :3]
        out[0, t >= tl["start"] + p.duration, i] = last                # hover after the trajectory
        for m, t0, d, a, b in (((t < arena.takeoff.duration), 0.0, arena.takeoff.duration, standing[i], up),
                               ((t >= tl["land"]), tl["land"], arena.landing.duration, last, down)):
            u = np.clip((t[m] - t0) / d, 0.0, 1.0)
            for k in range(3):
                out[k, m, i] = (a if k == 0 else 0.0) + rest_to_rest(u, k)[:, None] * (b - a) / d ** k
    return out


@dataclass
class ClosedLoop:
    """The flown flight: samples and per-drone figures."""

    names: list[str]
    t: np.ndarray                 # [G] s from the take-off command
    position: np.ndarray          # [G, N, 3] flown
    reference: np.ndarray         # [G, N, 3] asked for
    thrust: np.ndarray            # [G, N] N, from the rotor speeds
    motor: np.ndarray             # [G, N] the largest commanded rotor speed (rad/s, before the limit)
    tilt: np.ndarray              # [G, N] degrees from upright
    timeline: dict
    limits: dict                  # thrust_max (N), hover_thrust (N), rotor_speed_max (rad/s), mass (kg)
    model: str
    seconds: float = 0.0
    per_drone: list[dict] = field(default_factory=list)
    windows: str = ""

    @property
    def error(self) -> np.ndarray:
        return np.linalg.norm(self.position - self.reference, axis=2)

    def summarise(self) -> None:
        e = self.error
        self.per_drone = []
        for i, n in enumerate(self.names):
            d = {"name": n, "rms_error": float(np.sqrt(np.mean(e[:, i] ** 2)))}
            for key, arr in (("max_error", e), ("peak_thrust", self.thrust), ("peak_motor", self.motor),
                             ("peak_tilt", self.tilt)):
                g = int(np.argmax(arr[:, i]))
                d[key], d[f"{key}_t"] = float(arr[g, i]), float(self.t[g])
            self.per_drone.append(d)

    def worst(self, key: str) -> dict:
        return max(self.per_drone, key=lambda d: d[key])

    def error_in(self, t0: float, t1: float) -> float:
        """The largest tracking error over the fleet between ``t0`` and ``t1``."""
        m = (self.t >= t0) & (self.t <= t1)
        return float(self.error[m].max()) if m.any() else 0.0


def _crazyflie():
    try:
        from rotorpy.controllers.quadrotor_control import BatchedSE3Control
        from rotorpy.vehicles.crazyflie_params import quad_params
        from rotorpy.vehicles.multirotor import BatchedMultirotor, BatchedMultirotorParams
    except ImportError as e:                                   # pragma: no cover - a dependency
        raise ImportError(f"the closed-loop check needs RotorPy with its batched extra "
                          f"(pip install 'rotorpy[batched]'): {e}") from None
    return BatchedSE3Control, quad_params, BatchedMultirotor, BatchedMultirotorParams


def fly(polys: list[PiecewisePoly], names: list[str], standing: np.ndarray, arena, *,
        rate: float = 100.0, window: float | None = WINDOW, warmup: float = WARMUP) -> ClosedLoop:
    """Fly every drone's take-off, plan and landing through RotorPy's Crazyflie
    with its SE(3) controller at ``rate`` Hz; ``window`` None flies straight through."""
    import torch

    BatchedSE3Control, qp, BatchedMultirotor, BatchedMultirotorParams = _crazyflie()
    t_wall = time.perf_counter()
    standing = np.asarray(standing, dtype=np.float64).reshape(len(polys), 3)
    N = len(polys)
    dt = 1.0 / rate
    tl = flight_timeline(arena, max(p.duration for p in polys))
    G = int(math.ceil(tl["done"] * rate)) + 1
    tg = np.arange(G) * dt
    if window is None:
        window, warmup = tg[-1] + dt, 0.0
    wn = max(1, int(round(window * rate)))            # kept steps a window
    wu = int(round(warmup * rate))
    K = -(-G // wn)
    # window k keeps steps [k*wn, (k+1)*wn) and starts wu steps earlier (window 0 at step 0)
    first = np.array([max(0, k * wn - wu) for k in range(K)])
    steps = wn + wu
    idx = first[:, None] + np.arange(steps)[None, :]                   # [K, steps] grid steps
    tt = np.minimum(idx, G - 1) * dt
    ref = reference(polys, standing, arena, tt.reshape(-1)).reshape(3, K, steps, N, 3)
    ref = ref.transpose(0, 2, 1, 3, 4).reshape(3, steps, K * N, 3)   # batch b = k * N + i
    B = K * N
    mass, k_eta, w_max = qp["mass"], qp["k_eta"], qp["rotor_speed_max"]
    dev = torch.device("cpu")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                          # small tensors: threads cost more than they give
    try:
        params = BatchedMultirotorParams([qp] * B, B, dev)
        # start state: the reference position and velocity, thrust along the reference acceleration
        p0, v0, a0 = ref[0, 0], ref[1, 0], ref[2, 0]
        f = a0 + np.array([0.0, 0.0, GRAVITY])
        b3 = f / np.linalg.norm(f, axis=1, keepdims=True)
        b2 = np.cross(b3, np.array([1.0, 0.0, 0.0]))
        b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
        b1 = np.cross(b2, b3)
        R = np.stack([b1, b2, b3], axis=-1)
        import roma
        q0 = roma.rotmat_to_unitquat(torch.as_tensor(R, dtype=torch.double))
        w0 = np.sqrt(mass * np.linalg.norm(f, axis=1) / 4 / k_eta)
        D = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.double)
        state = {"x": D(p0), "v": D(v0), "q": q0.clone(), "w": torch.zeros(B, 3, dtype=torch.double),
                 "wind": torch.zeros(B, 3, dtype=torch.double),
                 "rotor_speeds": D(np.repeat(w0[:, None], 4, axis=1))}
        veh = BatchedMultirotor(params, B, {k: v.clone() for k, v in state.items()}, dev,
                                control_abstraction="cmd_motor_speeds", aero=True, integrator="rk4")
        ctl = BatchedSE3Control(params, B, dev)
        refs = [D(ref[k]) for k in range(3)]
        zeros3 = torch.zeros(B, 3, dtype=torch.double)
        zeros1 = torch.zeros(B, dtype=torch.double)
        pos = np.empty((steps, B, 3))
        thrust = np.empty((steps, B))
        motor = np.empty((steps, B))
        tilt = np.empty((steps, B))
        all_idx = list(range(B))
        for s in range(steps):
            pos[s] = state["x"].numpy()
            rs = state["rotor_speeds"]
            thrust[s] = (k_eta * rs ** 2).sum(dim=1).numpy()
            Rm = roma.unitquat_to_rotmat(state["q"])
            tilt[s] = np.degrees(np.arccos(np.clip(Rm[:, 2, 2].numpy(), -1.0, 1.0)))
            flat = {"x": refs[0][s], "x_dot": refs[1][s], "x_ddot": refs[2][s], "x_dddot": zeros3,
                    "x_ddddot": zeros3, "yaw": zeros1, "yaw_dot": zeros1}
            c = ctl.update(0.0, state, flat, all_idx)
            motor[s] = c["cmd_motor_speeds"].abs().max(dim=1).values.numpy()
            state = veh.step(state, c, dt, all_idx)
    finally:
        torch.set_num_threads(threads)
    # keep each window's steps after its warm-up
    out = {}
    for key, arr in (("pos", pos), ("ref", ref[0]), ("thrust", thrust), ("motor", motor), ("tilt", tilt)):
        a = arr.reshape((steps, K, N) + arr.shape[2:])
        rows = []
        for k in range(K):
            lead = k * wn - first[k]
            rows.append(a[lead:lead + wn, k])
        out[key] = np.concatenate(rows, axis=0)[:G]
    # self-check: where window k-1 ends, window k (in its warm-up) must be where k-1 is; a window that
    # started from the reference during a large transient (a jump in the plan) is not: fly straight through
    P = pos.reshape(steps, K, N, 3)
    seam = max((float(np.abs(P[k * wn - 1 - first[k - 1], k - 1] - P[k * wn - 1 - first[k], k]).max())
                for k in range(1, K) if k * wn - 1 - first[k] >= 0), default=0.0)
    if seam > SEAM_TOLERANCE and steps < G:
        cl = fly(polys, names, standing, arena, rate=rate, window=None)
        cl.seconds = time.perf_counter() - t_wall
        cl.windows = f"straight through (windows disagreed by {seam * 1000:.1f} mm at a seam)"
        return cl
    cl = ClosedLoop(list(names), tg, out["pos"], out["ref"], out["thrust"], out["motor"], out["tilt"], tl,
                    {"thrust_max": 4 * k_eta * w_max ** 2, "hover_thrust": mass * GRAVITY,
                     "rotor_speed_max": float(w_max), "mass": mass},
                    model="RotorPy Crazyflie 2.x + SE(3) controller")
    cl.seconds = time.perf_counter() - t_wall
    cl.windows = (f"{K} windows of {wn / rate:g} s after {wu / rate:g} s warm-up, seams within {seam * 1000:.2f} mm"
                  if K > 1 else "straight through")
    cl.summarise()
    return cl


__all__ = ["fly", "reference", "ClosedLoop", "flight_timeline"]
