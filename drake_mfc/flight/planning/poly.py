"""Piecewise polynomials in the Crazyflie high-level commander's Poly4D format.

A piece holds 8 coefficients per axis (x, y, z, yaw) in ascending powers of the
local time (seconds from the piece's start) and its duration: 33 little-endian
float32 values, 132 bytes; 31 pieces fill the 4096-byte trajectory memory.
Crazyswarm's ``uav_trajectories`` CSV keeps the same numbers one row a piece:
``Duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7``.

:func:`fit_piecewise` fits logged samples with pieces that join continuously in
position, velocity, acceleration and jerk (the arena's ``fit_continuity``: the
firmware's high-level commander turns jerk into the controller's angular-rate
setpoint, so a jerk that jumps at a joint kicks the motors; an
equality-constrained least-squares problem solved through its KKT system, in
normalised local time for conditioning).
"""
from __future__ import annotations

import bisect
import functools
import io
import math
import struct
from dataclasses import dataclass

import numpy as np

DEGREE = 7
NCOEF = DEGREE + 1
AXES = ("x", "y", "z", "yaw")
PIECE_FORMAT = "<" + "f" * (4 * NCOEF + 1)
PIECE_BYTES = struct.calcsize(PIECE_FORMAT)          # 132
CSV_HEADER = "Duration," + ",".join(f"{a}^{k}" for a in AXES for k in range(NCOEF))


def _deriv_factors(k: int) -> np.ndarray:
    """j! / (j - k)! for j = 0..7 (0 where j < k)."""
    return np.array([math.perm(j, k) if j >= k else 0 for j in range(NCOEF)], dtype=np.float64)


@functools.lru_cache(maxsize=None)
def _basis_parts(k: int) -> tuple[np.ndarray, np.ndarray]:
    """The factors and powers of ``d^k/ds^k [1, s, ..., s^7]``: row = factors * s ** powers."""
    f, p = _deriv_factors(k), np.clip(np.arange(NCOEF) - k, 0, None)
    f.setflags(write=False)                      # shared by every caller
    p.setflags(write=False)
    return f, p


def _basis(s: np.ndarray, k: int = 0) -> np.ndarray:
    """Rows ``d^k/ds^k [1, s, ..., s^7]`` at ``s`` -> ``[len(s), 8]``."""
    s = np.asarray(s, dtype=np.float64)
    f, p = _basis_parts(k)
    return f * s[:, None] ** p


@dataclass
class PiecewisePoly:
    """``durations [P]`` (s) and ``coeffs [P, 4, 8]`` (x, y, z, yaw; ascending powers of local time)."""

    durations: np.ndarray
    coeffs: np.ndarray

    def __post_init__(self):
        self.durations = np.asarray(self.durations, dtype=np.float64).reshape(-1)
        self.coeffs = np.asarray(self.coeffs, dtype=np.float64).reshape(len(self.durations), 4, NCOEF)

    @property
    def n_pieces(self) -> int:
        return int(len(self.durations))

    @property
    def duration(self) -> float:
        return float(self.durations.sum())

    @property
    def starts(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(self.durations)[:-1]])

    def evaluate(self, t, derivative: int = 0) -> np.ndarray:
        """Values ``[len(t), 4]`` of the ``derivative``-th time derivative at times ``t``
        (s from the start; clamped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=np.float64).reshape(-1), 0.0, self.duration)
        starts = self.starts
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, self.n_pieces - 1)
        tau = t - starts[idx]
        B = _basis(tau, derivative)                       # [T, 8]
        return np.einsum("tj,taj->ta", B, self.coeffs[idx])

    def at(self, t: float, derivative: int = 0) -> np.ndarray:
        """:meth:`evaluate` at one time: ``[4]``, the same numbers, about ten times
        faster for one sample (what a watch loop or an emulated drone asks a hundred
        times a tick: a bisection of the piece starts, kept once, and one product)."""
        cache = self.__dict__.get("_at_cache")
        if cache is None or cache[0] is not self.durations:
            cache = self.__dict__["_at_cache"] = (self.durations, self.starts.tolist(), self.duration)
        _, starts, duration = cache
        t = min(max(float(t), 0.0), duration)
        k = min(max(bisect.bisect_right(starts, t) - 1, 0), len(starts) - 1)
        f, p = _basis_parts(derivative)
        return self.coeffs[k] @ (f * (t - starts[k]) ** p)

    def as_float32(self) -> "PiecewisePoly":
        """The polynomial the drone flies: every number rounded to float32."""
        return PiecewisePoly(self.durations.astype(np.float32).astype(np.float64),
                             self.coeffs.astype(np.float32).astype(np.float64))

    # -- Poly4D bytes ------------------------------------------------------
    def pack(self) -> bytes:
        """The trajectory-memory image: 132 bytes a piece, from address 0."""
        out = bytearray()
        for p in range(self.n_pieces):
            out += struct.pack(PIECE_FORMAT, *self.coeffs[p].reshape(-1), self.durations[p])
        return bytes(out)

    @classmethod
    def unpack(cls, data: bytes) -> "PiecewisePoly":
        if len(data) % PIECE_BYTES:
            raise ValueError(f"{len(data)} bytes is not a whole number of {PIECE_BYTES}-byte Poly4D pieces")
        vals = np.array([struct.unpack_from(PIECE_FORMAT, data, o) for o in range(0, len(data), PIECE_BYTES)])
        return cls(vals[:, -1], vals[:, :-1].reshape(-1, 4, NCOEF))

    # -- uav_trajectories CSV -----------------------------------------------
    def to_csv(self) -> str:
        """Crazyswarm's ``uav_trajectories`` CSV (float32 values written exactly, 9 digits)."""
        rows = [CSV_HEADER]
        for p in range(self.n_pieces):
            vals = [self.durations[p], *self.coeffs[p].reshape(-1)]
            rows.append(",".join(f"{np.float32(v):.9g}" for v in vals))
        return "\n".join(rows) + "\n"

    @classmethod
    def from_csv(cls, text: str) -> "PiecewisePoly":
        arr = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, ndmin=2)
        if arr.shape[1] != 4 * NCOEF + 1:
            raise ValueError(f"a uav_trajectories CSV row has {4 * NCOEF + 1} columns, this one {arr.shape[1]}")
        return cls(arr[:, 0], arr[:, 1:].reshape(-1, 4, NCOEF))


def fit_piecewise(t: np.ndarray, y: np.ndarray, durations: np.ndarray, *, start_rest: bool = True,
                  end_rest: bool = True, smoothing: float = 0.0, continuity: int = 3) -> np.ndarray:
    """Least-squares piecewise degree-7 fit of samples ``y [S, A]`` at times ``t [S]``
    (s, from 0) with pieces of ``durations [P]``: coefficients ``[P, A, 8]`` in
    ascending powers of local time.

    Constraints: position and its derivatives up to ``continuity`` (2:
    acceleration, 3: jerk, 4: snap) continuous at every joint; the first sample
    is matched exactly; with ``start_rest`` / ``end_rest`` those derivatives are
    zero at the start / end (hovering drones: no step in the angular-rate
    setpoint when the trajectory takes over from hover, or hands back to it).
    ``smoothing`` > 0 adds that weight times the integral of the squared
    acceleration (per unit of sample count) to the objective.
    """
    if continuity not in (2, 3, 4):
        raise ValueError(f"continuity: got {continuity!r}; allowed: 2, 3 or 4 (acceleration, jerk, snap)")
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).reshape(len(t), -1)
    D = np.asarray(durations, dtype=np.float64)
    P, A = len(D), y.shape[1]
    starts = np.concatenate([[0.0], np.cumsum(D)[:-1]])
    idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, P - 1)
    s = np.clip((t - starts[idx]) / D[idx], 0.0, 1.0)
    n = P * NCOEF
    H = np.zeros((n, n))
    g = np.zeros((n, A))
    for p in range(P):
        m = idx == p
        if not m.any():
            continue
        B = _basis(s[m])
        sl = slice(p * NCOEF, (p + 1) * NCOEF)
        H[sl, sl] += B.T @ B
        g[sl] += B.T @ y[m]
    if smoothing > 0:
        # integral over the piece of (d^2/dtau^2)^2 = D^-3 * integral_0^1 (d^2/ds^2)^2 ds
        f = _deriv_factors(2)
        e = np.clip(np.arange(NCOEF) - 2, 0, None)
        Q = np.outer(f, f) / np.maximum(e[:, None] + e[None, :] + 1, 1)
        Q[f == 0] = 0
        Q[:, f == 0] = 0
        w = smoothing * len(t) / max(D.sum(), 1e-12)
        for p in range(P):
            sl = slice(p * NCOEF, (p + 1) * NCOEF)
            H[sl, sl] += w * Q / D[p] ** 3
    rows, rhs = [], []

    def row(p: int, s_: float, k: int) -> np.ndarray:
        r = np.zeros(n)
        r[p * NCOEF:(p + 1) * NCOEF] = _basis(np.array([s_]), k)[0] / D[p] ** k
        return r

    for p in range(P - 1):
        for k in range(continuity + 1):
            rows.append(row(p, 1.0, k) - row(p + 1, 0.0, k))
            rhs.append(np.zeros(A))
    rows.append(row(0, 0.0, 0))
    rhs.append(y[int(np.argmin(t))])
    for flag, p, s_ in ((start_rest, 0, 0.0), (end_rest, P - 1, 1.0)):
        if flag:
            for k in range(1, continuity + 1):
                rows.append(row(p, s_, k))
                rhs.append(np.zeros(A))
    C, d = np.array(rows), np.array(rhs)
    K = np.block([[2 * H, C.T], [C, np.zeros((len(C), len(C)))]])
    sol = np.linalg.lstsq(K, np.vstack([2 * g, d]), rcond=None)[0][:n]     # [n, A] in normalised time
    c = sol.reshape(P, NCOEF, A).transpose(0, 2, 1)                       # [P, A, 8]
    return c / D[:, None, None] ** np.arange(NCOEF)                       # to powers of seconds


__all__ = ["PiecewisePoly", "fit_piecewise", "rest_to_rest", "PIECE_BYTES", "CSV_HEADER", "AXES", "NCOEF"]


def rest_to_rest(u, k: int = 0) -> np.ndarray:
    """The firmware's take-off and landing blend (``poly7_nojerk`` from rest to rest):
    ``35 u^4 - 84 u^5 + 70 u^6 - 20 u^7`` on ``u`` in [0, 1] (velocity, acceleration
    and jerk zero at both ends) and its ``k``-th derivative per unit ``u``."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
    c = np.array([0, 0, 0, 0, 35, -84, 70, -20], dtype=np.float64)
    for _ in range(k):
        c = c[1:] * np.arange(1, len(c))
    return sum(ci * u ** j for j, ci in enumerate(c)) if len(c) else np.zeros_like(u)
