"""The closed-loop check: every drone's plan flown through a quadrotor model.

RotorPy (``rotorpy``, Folk et al.) supplies the model and the controller: its
Crazyflie 2.x parameters (mass, inertia, rotor thrust and drag coefficients,
motor time constant, rotor-speed limits), its multirotor dynamics with motor
lag and rotor drag, and its geometric SE(3) tracking controller (Lee et al.),
integrated with fixed-step RK4. RotorPy's batched torch classes
(``BatchedMultirotor``, ``BatchedSE3Control``) are flown as the same equations
in one compiled loop (:mod:`.quadrotor`, pinned equal to them), since their
per-operation cost on a CPU made this check most of a plan's time.
This module only builds the reference each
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


def reference(polys: list[PiecewisePoly], standing: np.ndarray, arena, t: np.ndarray,
              derivatives: int = 3) -> np.ndarray:
    """Position, velocity and acceleration (``derivatives`` 4: and jerk)
    ``[derivatives, len(t), N, 3]`` the drones are asked to fly at times ``t``
    (s from the take-off command)."""
    N = len(polys)
    tl = flight_timeline(arena, max(p.duration for p in polys))
    out = np.zeros((derivatives, len(t), N, 3))
    for i, p in enumerate(polys):
        last = p.evaluate(np.array([p.duration]))[0, :3]
        up = np.array([standing[i, 0], standing[i, 1], arena.takeoff.height])
        down = np.array([last[0], last[1], arena.landing.height])
        out[0, :, i] = up                                            # hover before the start
        m = (t >= tl["start"]) & (t < tl["start"] + p.duration)
        for k in range(derivatives):
            out[k, m, i] = p.evaluate(t[m] - tl["start"], k)[:, :3]
        out[0, t >= tl["start"] + p.duration, i] = last                # hover after the trajectory
        for m, t0, d, a, b in (((t < arena.takeoff.duration), 0.0, arena.takeoff.duration, standing[i], up),
                               ((t >= tl["land"]), tl["land"], arena.landing.duration, last, down)):
            u = np.clip((t[m] - t0) / d, 0.0, 1.0)
            for k in range(derivatives):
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
    firmware: object = None       # firmware.FirmwareFlight: the same flight through the firmware's controller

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


@dataclass
class Windows:
    """The flights the check flies side by side: window k keeps grid steps
    ``[k*wn, (k+1)*wn)`` and starts ``wu`` steps earlier (window 0 at step 0);
    batch element ``b = k * N + i`` is drone i's window k."""

    tl: dict                      # the flight's timeline
    tg: np.ndarray                # [G] s, the grid the results are on
    wn: int                       # kept steps a window
    wu: int                       # warm-up steps
    first: np.ndarray             # [K] the grid step each window starts at
    ref: np.ndarray               # [3, steps, K * N, 3] position, velocity, acceleration asked for
    state0: np.ndarray            # [K * N, 20] the quadrotor's start state (see quadrotor.py)

    @property
    def K(self) -> int:
        return len(self.first)

    @property
    def steps(self) -> int:
        return self.wn + self.wu


def windows(polys: list[PiecewisePoly], standing: np.ndarray, arena, qp: dict, rate: float = 100.0,
            window: float | None = WINDOW, warmup: float = WARMUP) -> Windows:
    """The windows (``window`` None: one, straight through) and each one's start:
    the reference position and velocity, thrust along the reference acceleration
    (motors at the speed that gives it, for RotorPy's parameters ``qp``), no rotation rate."""
    from .quadrotor import rotmat_to_quat

    N, dt = len(polys), 1.0 / rate
    tl = flight_timeline(arena, max(p.duration for p in polys))
    G = int(math.ceil(tl["done"] * rate)) + 1
    tg = np.arange(G) * dt
    if window is None:
        window, warmup = tg[-1] + dt, 0.0
    wn = max(1, int(round(window * rate)))
    wu = int(round(warmup * rate))
    K = -(-G // wn)
    first = np.array([max(0, k * wn - wu) for k in range(K)])
    idx = first[:, None] + np.arange(wn + wu)[None, :]                 # [K, steps] grid steps
    tt = np.minimum(idx, G - 1) * dt
    ref = reference(polys, standing, arena, tt.reshape(-1)).reshape(3, K, wn + wu, N, 3)
    ref = ref.transpose(0, 2, 1, 3, 4).reshape(3, wn + wu, K * N, 3)
    f = ref[2, 0] + np.array([0.0, 0.0, GRAVITY])
    b3 = f / np.linalg.norm(f, axis=1, keepdims=True)
    b2 = np.cross(b3, np.array([1.0, 0.0, 0.0]))
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    state0 = np.zeros((K * N, 20))
    state0[:, 0:3], state0[:, 3:6] = ref[0, 0], ref[1, 0]
    state0[:, 6:10] = rotmat_to_quat(np.stack([np.cross(b2, b3), b2, b3], axis=-1))
    state0[:, 16:20] = np.sqrt(qp["mass"] * np.linalg.norm(f, axis=1) / 4 / qp["k_eta"])[:, None]
    return Windows(tl, tg, wn, wu, first, ref, state0)


def fly(polys: list[PiecewisePoly], names: list[str], standing: np.ndarray, arena, *,
        rate: float = 100.0, window: float | None = WINDOW, warmup: float = WARMUP) -> ClosedLoop:
    """Fly every drone's take-off, plan and landing through RotorPy's Crazyflie
    with its SE(3) controller at ``rate`` Hz; ``window`` None flies straight through."""
    from .quadrotor import crazyflie, fly_batch

    model, qp = crazyflie()
    t_wall = time.perf_counter()
    standing = np.asarray(standing, dtype=np.float64).reshape(len(polys), 3)
    N = len(polys)
    w = windows(polys, standing, arena, qp, rate, window, warmup)
    tl, tg, wn, wu, first, K, steps, ref = w.tl, w.tg, w.wn, w.wu, w.first, w.K, w.steps, w.ref
    G = len(tg)
    mass, k_eta, w_max = qp["mass"], qp["k_eta"], qp["rotor_speed_max"]
    pos, thrust, motor, tilt = fly_batch(model, ref, w.state0, 1.0 / rate)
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


__all__ = ["fly", "reference", "windows", "Windows", "ClosedLoop", "flight_timeline"]
