"""One decision epoch of the finite swarm (docs/model.md, "Dynamics")::

    x_{t+1}^i = clip_X(x_t^i + u_t^i + eps_t^i)

With collision avoidance the agents instead fly for one epoch towards the
target ``xhat^i = clip_X(x_t^i + u_t^i + eps_t^i)`` under the potential field
(:mod:`drake_mfc.core.avoidance`). **[choice]** the noise perturbs the target, and
the target is clipped into X, so with ``c_rep = 0`` the flight heads for the
same point the plain model jumps to.
"""
from __future__ import annotations

import torch

from . import _kernels, rng
from .avoidance import Avoidance, StepStats, fly_epoch, resample_initial
from .space import Space


def initial_positions(seeds: torch.Tensor, agents: int, space: Space,
                      avoidance: Avoidance | None = None, dtype=torch.float64) -> torch.Tensor:
    """``x_0 ~ Uniform(X)`` from stream INIT, ``[B, N, D]``; with avoidance, offending
    agents are redrawn until every pair is farther apart than ``init_min_distance``."""
    x = space.uniform(rng.uniform(seeds, rng.Stream.INIT, 0, (agents, space.dim), dtype=dtype))
    if avoidance is not None:
        x = resample_initial(x, seeds, space, avoidance.init_min_distance, avoidance.max_resample_rounds)
    return x


def targets(positions: torch.Tensor, moves: torch.Tensor, seeds: torch.Tensor, t, space: Space,
            noise_std: tuple[float, ...] = ()) -> torch.Tensor:
    """``clip_X(x_t + u_t + eps_t)`` with ``eps`` from stream NOISE at step t (if any std > 0)."""
    if positions.device.type == "cpu" and not any(s > 0 for s in noise_std):
        out = torch.empty(positions.shape, dtype=torch.float64)
        lo, hi, _ = space.kernel_geometry
        _kernels.add_clip(_kernels.as_array(positions), _kernels.as_array(moves), lo, hi, out.numpy())
        return out.to(positions.dtype)
    x = positions + moves
    if any(s > 0 for s in noise_std):
        B, N, D = positions.shape
        z = rng.normal(seeds, rng.Stream.NOISE, t, (N, D), dtype=positions.dtype)
        x = x + torch.tensor(noise_std, dtype=positions.dtype, device=positions.device) * z
    return space.clip(x)


def epoch(positions: torch.Tensor, moves: torch.Tensor, seeds: torch.Tensor, t, space: Space,
          noise_std: tuple[float, ...] = (), avoidance: Avoidance | None = None,
          want_min: bool = True, stats: StepStats | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Positions at t+1 ``[B, N, D]`` and, with avoidance, the minimal distance ``[B]``
    seen during the flight (else None; +inf where ``want_min`` is off). ``stats``
    goes to :func:`~drake_mfc.core.avoidance.fly_epoch`."""
    xhat = targets(positions, moves, seeds, t, space, noise_std)
    if avoidance is None:
        return xhat, None
    return fly_epoch(positions, xhat, avoidance, space, want_min, stats)
