"""Artificial-potential-field collision avoidance (docs/model.md, "Collision avoidance").

Between decision epochs t and t+1 (``dt`` = 2 time units) every agent flies
towards its target ``xhat^i = x_t^i + u_t^i`` with velocity::

    v^i = gain * [ (xhat^i - x^i)
                   + c_rep * sum_{j != i, d_ij <= range} (1/d_ij - 1/range) (x^i - x^j) / d_ij^3 ]

(gain 1.5, range 1: the paper's formula), integrated with ``substeps``
explicit Euler steps of ``dt / substeps`` (100 of 0.02), positions clipped to
X after each. With ``max_speed`` V (default None: the formula exactly) the
velocity's norm is saturated at V before each substep, as a real drone's
would be. Pairs at exactly zero distance exert no force **[choice]**:
their direction is undefined. Initial positions are redrawn until the minimal
inter-agent distance exceeds ``init_min_distance`` (0.1), redrawing only the
later agent of each offending pair.

CPU tensors run fused numba kernels (``_kernels``) with O(B N) memory; for
large N (``neighbor_search="auto"`` and N >= ``CELL_THRESHOLD``) a cell list
with cell size >= range visits only neighbouring cells. Other devices use the
chunked torch reference :func:`velocity_reference`.

Stability **[choice]**: the repulsion grows like 1/d^2 while the substep is
fixed, so strong repulsion makes the explicit Euler step jump further than the
distances it should resolve. Every substep's largest *step ratio*
``h |v^i| / min(range, d_i)`` (d_i: agent i's nearest-neighbour distance) is
tracked; a run whose ratio exceeds ``stable_fraction`` (0.5) is unstable
(:class:`StepStats`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from . import _kernels, rng
from .errors import ConfigError, ResamplingError
from .space import Space

CELL_THRESHOLD = 1024
NEIGHBOR_SEARCH = ("auto", "brute", "cells")


@dataclass(frozen=True)
class Avoidance:
    """Potential-field parameters (paper values as defaults; see module docstring)."""

    c_rep: float = 0.001
    gain: float = 1.5
    range: float = 1.0
    substeps: int = 100
    dt: float = 2.0
    init_min_distance: float = 0.1
    max_resample_rounds: int = 2000
    neighbor_search: str = "auto"
    max_speed: float | None = None
    stable_fraction: float = 0.5

    def __post_init__(self):
        def num(name, ok, allowed):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not ok(v):
                raise ConfigError(f"avoidance.{name}", v, allowed)
        num("c_rep", lambda v: v >= 0, "a number >= 0 (0 switches repulsion off)")
        num("gain", lambda v: v > 0, "a number > 0")
        num("range", lambda v: v > 0, "a number > 0")
        num("dt", lambda v: v > 0, "a number > 0")
        num("init_min_distance", lambda v: v >= 0, "a number >= 0 (0: no resampling)")
        num("stable_fraction", lambda v: v > 0, "a number > 0 (largest safe substep / min(range, neighbour distance))")
        if self.max_speed is not None:
            num("max_speed", lambda v: v > 0, "null (no limit) or a number > 0 (swarm units per unit time)")
        for name in ("substeps", "max_resample_rounds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"avoidance.{name}", v, "an integer >= 1")
        if self.neighbor_search not in NEIGHBOR_SEARCH:
            raise ConfigError("avoidance.neighbor_search", self.neighbor_search, ", ".join(NEIGHBOR_SEARCH))

    @property
    def h(self) -> float:
        """Euler substep length (0.02)."""
        return self.dt / self.substeps


def repulsion(xi: torch.Tensor, xj: torch.Tensor, range_: float = 1.0) -> torch.Tensor:
    """Repulsive term on i from j, ``(1/d - 1/range) (x_i - x_j) / d^3`` for
    ``0 < d <= range``, else 0 (without the factor ``gain * c_rep``). Broadcasts."""
    diff = xi - xj
    d = torch.linalg.vector_norm(diff, dim=-1, keepdim=True)
    inside = (d <= range_) & (d > 0)
    ds = torch.where(inside, d, torch.ones_like(d))
    return torch.where(inside, (1.0 / ds - 1.0 / range_) * diff / ds ** 3, torch.zeros_like(diff))


def velocity_reference(positions: torch.Tensor, targets: torch.Tensor, av: Avoidance,
                       chunk: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """Plain torch velocities ``[B, N, D]`` and squared min distances ``[B]``,
    chunked over agents so memory is O(B * chunk * N)."""
    B, N, D = positions.shape
    out = torch.empty_like(positions)
    dmin2 = torch.full((B,), math.inf, dtype=positions.dtype, device=positions.device)
    eye = torch.eye(N, dtype=torch.bool, device=positions.device)
    for s in range(0, N, chunk):
        xi = positions[:, s:s + chunk, None, :]
        rep = repulsion(xi, positions[:, None, :, :], av.range).sum(dim=2)
        out[:, s:s + chunk] = av.gain * ((targets[:, s:s + chunk] - positions[:, s:s + chunk]) + av.c_rep * rep)
        d2 = ((xi - positions[:, None, :, :]) ** 2).sum(-1).masked_fill(eye[None, s:s + chunk], math.inf)
        dmin2 = torch.minimum(dmin2, d2.amin(dim=(1, 2)))
    return out, dmin2


_np = _kernels.as_array


def _use_cells(av: Avoidance, n: int) -> bool:
    return av.neighbor_search == "cells" or (av.neighbor_search == "auto" and n >= CELL_THRESHOLD)


def saturate(vel, max_speed: float | None):
    """Scale every velocity ``[..., D]`` whose norm exceeds ``max_speed`` down to it
    (in place for NumPy arrays; a new tensor for torch). None: unchanged."""
    if max_speed is None:
        return vel
    if isinstance(vel, torch.Tensor):
        n = torch.linalg.vector_norm(vel, dim=-1, keepdim=True)
        return vel * torch.clamp(max_speed / torch.clamp(n, min=1e-300), max=1.0)
    n = np.linalg.norm(vel, axis=-1, keepdims=True)
    np.multiply(vel, np.minimum(1.0, max_speed / np.maximum(n, 1e-300)), out=vel)
    return vel


class StepStats:
    """Running maxima per swarm over substeps: the largest substep length
    ``h |v^i|`` and the largest step ratio ``h |v^i| / min(range, d_i)``."""

    def __init__(self, batch: int):
        self.max_step = np.zeros(batch)
        self.max_ratio = np.zeros(batch)

    def update(self, vel: np.ndarray, dmin2_agent: np.ndarray, av: Avoidance) -> None:
        step, ratio = step_stats(vel, dmin2_agent, av)
        np.maximum(self.max_step, step, out=self.max_step)
        np.maximum(self.max_ratio, ratio, out=self.max_ratio)


def step_stats(vel: np.ndarray, dmin2_agent: np.ndarray, av: Avoidance) -> tuple[np.ndarray, np.ndarray]:
    """Largest substep length ``[B]`` and step ratio ``[B]`` of one substep with
    velocities ``vel [B, N, D]`` and squared nearest-neighbour distances ``[B, N]``."""
    step = av.h * np.sqrt(np.einsum("bnd,bnd->bn", vel, vel))
    scale = np.minimum(av.range, np.sqrt(dmin2_agent))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(step > 0, step / scale, 0.0)
    return step.max(axis=1), ratio.max(axis=1)


def velocities(positions: torch.Tensor, targets: torch.Tensor, av: Avoidance,
               space: Space, want_min: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Velocities ``[B, N, D]`` (saturated at ``max_speed``) and per-swarm squared
    minimal distance ``[B]`` (exact below ``range^2``; with the cell list, +inf when
    no pair is that close; the 2-D brute-force kernel skips it, returning +inf,
    unless ``want_min``)."""
    if positions.device.type != "cpu":
        v, dm = velocity_reference(positions, targets, av)
        return saturate(v, av.max_speed), dm
    vel, dm = velocities_array(_np(positions), _np(targets), av, space, want_min)
    return torch.from_numpy(vel).to(positions.dtype), torch.from_numpy(dm)


def velocities_array(pos: np.ndarray, tgt: np.ndarray, av: Avoidance, space: Space,
                     want_min: bool = True, stats: StepStats | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`velocities` on float64 NumPy arrays ``[B, N, D]`` (the CPU kernels;
    callers holding arrays, like the Drake systems, skip the tensor round trip).
    ``stats`` (with ``want_min``) is updated with this substep's step lengths."""
    B, N, D = pos.shape
    dmin2 = np.empty((B, N))
    if _use_cells(av, N):
        vel = np.empty_like(pos)
        lo, hi, _ = space.kernel_geometry
        ncell = max(1, int(math.floor(min(h - l for l, h in zip(space.low, space.high)) / av.range)))
        order = np.empty((B, N), dtype=np.int64)
        starts = np.empty((B, ncell ** D + 1), dtype=np.int64)
        cell_of = np.empty((B, N), dtype=np.int64)
        _kernels.build_cells(pos, lo, hi, ncell, order, starts, cell_of)
        _kernels.velocity_cells(pos, tgt, av.gain, av.c_rep, av.range, ncell, order, starts, cell_of, vel, dmin2)
    elif D == 2:
        p, t = np.ascontiguousarray(pos.transpose(2, 0, 1)), np.ascontiguousarray(tgt.transpose(2, 0, 1))
        v = np.empty_like(p)                                                     # [2, B, N]
        _kernels.velocity_2d(p[0], p[1], t[0], t[1], av.gain, av.c_rep, av.range, want_min, v[0], v[1], dmin2)
        vel = np.ascontiguousarray(v.transpose(1, 2, 0))
    else:
        vel = np.empty_like(pos)
        _kernels.velocity_brute(pos, tgt, av.gain, av.c_rep, av.range, vel, dmin2)
    saturate(vel, av.max_speed)
    if stats is not None and want_min:
        stats.update(vel, dmin2 if N > 1 else np.full((B, N), math.inf), av)
    dm = dmin2.min(axis=1) if N > 1 else np.full(B, math.inf)
    return vel, dm


def euler(positions: torch.Tensor, vel: torch.Tensor, av: Avoidance, space: Space) -> torch.Tensor:
    """One explicit Euler step of length ``av.h``: ``clip_X(x + h v)`` (a new tensor)."""
    if positions.device.type != "cpu":
        return euler_reference(positions, vel, av, space)
    x = _np(positions).copy()
    euler_array(x, _np(vel), av, space)
    return torch.from_numpy(x).to(positions.dtype)


def euler_reference(positions: torch.Tensor, vel: torch.Tensor, av: Avoidance, space: Space) -> torch.Tensor:
    """Plain torch :func:`euler` (any device; the CPU kernel is tested against it)."""
    return space.clip(positions + av.h * vel)


def euler_array(x: np.ndarray, vel: np.ndarray, av: Avoidance, space: Space) -> None:
    """:func:`euler` in place on float64 NumPy arrays ``[B, N, D]``."""
    lo, hi, _ = space.kernel_geometry
    _kernels.euler_clip(x, vel, av.h, lo, hi)


def substep(positions: torch.Tensor, targets: torch.Tensor, av: Avoidance,
            space: Space, want_min: bool = True, stats: StepStats | None = None
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """One explicit Euler substep: ``clip_X(x + h v)``; returns the new positions
    and the squared minimal distance ``[B]`` at the positions before the step.
    ``stats`` (CPU, with ``want_min``) takes this substep's step lengths."""
    if stats is not None and want_min and positions.device.type == "cpu":
        vel, dm = velocities_array(_np(positions), _np(targets), av, space, want_min, stats)
        vel, dmin2 = torch.from_numpy(vel).to(positions.dtype), torch.from_numpy(dm)
    else:
        vel, dmin2 = velocities(positions, targets, av, space, want_min)
    return euler(positions, vel, av, space), dmin2


def fly_epoch(positions: torch.Tensor, targets: torch.Tensor, av: Avoidance,
              space: Space, want_min: bool = True, stats: StepStats | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """All substeps of one epoch. Returns positions ``[B, N, D]`` and the minimal
    inter-agent distance ``[B]`` seen at the start of any substep (+inf where not
    ``want_min`` and the kernel skipped it). ``stats`` collects the step lengths."""
    x = positions
    dmin2 = torch.full((x.shape[0],), math.inf, dtype=torch.float64, device=x.device)
    for _ in range(av.substeps):
        x, d2 = substep(x, targets, av, space, want_min, stats)
        dmin2 = torch.minimum(dmin2, d2.to(dmin2.device))
    return x, torch.sqrt(dmin2)


def min_distance(positions: torch.Tensor) -> torch.Tensor:
    """Exact minimal inter-agent distance of each swarm ``[B]`` (+inf for N < 2)."""
    B, N, D = positions.shape
    if N < 2:
        return torch.full((B,), math.inf, dtype=torch.float64)
    pos = positions.detach().cpu().to(torch.float64).contiguous()
    out = np.empty((B, N))
    _kernels.min_dist2(_np(pos), out)
    return torch.sqrt(torch.from_numpy(out).amin(dim=1)).to(positions.device)


def resample_initial(positions: torch.Tensor, seeds: torch.Tensor, space: Space,
                     min_distance_: float, max_rounds: int = 2000) -> torch.Tensor:
    """Redraw offending agents (the later of each pair closer than or at
    ``min_distance_``) from Uniform(X) until every pair is farther apart.

    Round k redraws agent i from stream INIT_RESAMPLE at step k, element i, so
    the result for a swarm does not depend on the rest of the batch.
    """
    if min_distance_ <= 0:
        return positions
    B, N, D = positions.shape
    x = positions.detach().cpu().to(torch.float64).contiguous().clone()
    bad = np.empty((B, N), dtype=np.bool_)
    for k in range(max_rounds):
        _kernels.offending(_np(x), float(min_distance_) ** 2, bad)
        if not bad.any():
            return x.to(positions.device, positions.dtype)
        fresh = space.uniform(rng.uniform(seeds.cpu(), rng.Stream.INIT_RESAMPLE, k, (N, D)))
        x = torch.where(torch.from_numpy(bad)[..., None], fresh, x).contiguous()
    worst = int(bad.sum(axis=1).max())
    raise ResamplingError(
        f"could not place {N} agents with minimal distance > {min_distance_} in {max_rounds} rounds "
        f"({worst} agents still too close); lower avoidance.init_min_distance or the number of agents")
