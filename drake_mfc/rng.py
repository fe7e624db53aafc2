"""Counter-based random streams keyed by (seed, stream, step).

Every random number in drake_mfc is a pure function of
``(seed, stream, step, index)``: there is no hidden generator state. So an
episode with seed ``s`` draws the same numbers whether it runs alone, as any
member of a batch, in the batched environment or in the Drake diagram, and in
any evaluation order.

Construction (all arithmetic modulo 2**64, ``mix`` is the splitmix64
finaliser of Steele, Lea and Flood, "Fast splittable pseudorandom number
generators", OOPSLA 2014)::

    key(seed, stream, step) = mix(mix(mix(seed + G) ^ (stream * G)) + step * G)
    bits(key, j)            = mix(key + (j + 1) * G)          j = 0, 1, 2, ...
    uniform                 = (bits >> 11) * 2**-53           in [0, 1)
    normal pair (2m, 2m+1)  = Box-Muller of (1 - U[2m], U[2m+1])

with ``G = 0x9E3779B97F4A7C15``. The element index ``j`` runs over the
flattened per-swarm shape, so a swarm's draws do not depend on the batch.

The arithmetic runs on torch ``int64`` tensors (two's complement wrap-around;
``tests/test_rng.py`` checks it bit for bit against a ``numpy.uint64``
reference), so streams are available on any torch device.
"""
from __future__ import annotations

import enum
import math
from typing import Sequence

import torch

_G = 0x9E3779B97F4A7C15
_M1 = 0xBF58476D1CE4E5B9
_M2 = 0x94D049BB133111EB


def _s64(u: int) -> int:
    """Unsigned 64-bit constant as the signed int64 with the same bits."""
    u &= (1 << 64) - 1
    return u - (1 << 64) if u >= 1 << 63 else u


G, M1, M2 = _s64(_G), _s64(_M1), _s64(_M2)
_MASKS = {k: (1 << (64 - k)) - 1 for k in (11, 27, 30, 31)}


class Stream(enum.IntEnum):
    """Stream ids: one per consumer of randomness, so consumers never share numbers."""

    INIT = 1            # initial positions x_0 ~ Uniform(X)
    INIT_RESAMPLE = 2   # redraws of offending agents (step = attempt number)
    MOVE = 3            # u_t^i ~ h_t(. | x_t^i)
    NOISE = 4           # eps_t^i
    TARGET = 5          # target samples of mu* (formation, moving Gaussian)
    TASK = 6            # task arrivals (count and locations)
    CONTROLLER = 7      # built-in controllers that randomise (``random``)
    TARGET_COMPONENT = 9  # which mixture component each target sample comes from
    TASK_LOCATION = 10  # where arriving tasks appear


def _srl(z: torch.Tensor, k: int) -> torch.Tensor:
    """Logical right shift of int64 bits."""
    return (z >> k) & _MASKS[k]


def mix(z: torch.Tensor) -> torch.Tensor:
    """splitmix64 finaliser on int64 tensors (bitwise a bijection of 64-bit words)."""
    z = (z ^ _srl(z, 30)) * M1
    z = (z ^ _srl(z, 27)) * M2
    return z ^ _srl(z, 31)


def as_seeds(seeds: int | Sequence[int] | torch.Tensor, device=None) -> torch.Tensor:
    """Seeds as an int64 tensor ``[B]``."""
    t = torch.as_tensor(seeds, dtype=torch.int64, device=device)
    return t.reshape(-1)


def keys(seeds: torch.Tensor, stream: int, step: int | torch.Tensor) -> torch.Tensor:
    """Per-swarm stream keys ``[B]`` for ``(seed_b, stream, step_b)``."""
    step = torch.as_tensor(step, dtype=torch.int64, device=seeds.device)
    k = mix(seeds + G)
    k = mix(k ^ _s64(int(stream) * _G))
    return mix(k + step * G)


def bits(key: torch.Tensor, n: int) -> torch.Tensor:
    """``[B, n]`` random int64 words for keys ``[B]``."""
    j = torch.arange(1, n + 1, dtype=torch.int64, device=key.device)
    return mix(key[:, None] + j[None, :] * G)


def uniform(seeds: torch.Tensor, stream: int, step, shape: Sequence[int],
            dtype=torch.float64) -> torch.Tensor:
    """Uniform draws in [0, 1), shape ``[B, *shape]``."""
    n = math.prod(shape)
    k = keys(seeds, stream, step)
    if k.device.type == "cpu":
        from . import _kernels  # fused kernel, bit-identical to the torch path below

        u = torch.empty((k.shape[0], n), dtype=torch.float64)
        _kernels.uniform_bits(k.numpy().view("uint64"), u.numpy())
        u = u.to(dtype)
    else:
        u = uniform_from_bits(bits(k, n), dtype)
    return u.reshape(seeds.shape[0], *shape)


def uniform_from_bits(b: torch.Tensor, dtype=torch.float64) -> torch.Tensor:
    """The top 53 bits of each word as a float in [0, 1)."""
    return _srl(b, 11).to(dtype) * (2.0 ** -53)


def normal(seeds: torch.Tensor, stream: int, step, shape: Sequence[int],
           dtype=torch.float64) -> torch.Tensor:
    """Standard normal draws, shape ``[B, *shape]`` (Box-Muller on pairs of uniforms)."""
    n = math.prod(shape)
    m = (n + 1) // 2
    u = uniform(seeds, stream, step, (m, 2), dtype=dtype)
    r = torch.sqrt(-2.0 * torch.log1p(-u[..., 0]))      # 1 - U in (0, 1]
    a = (2.0 * math.pi) * u[..., 1]
    z = torch.stack((r * torch.cos(a), r * torch.sin(a)), dim=-1).reshape(seeds.shape[0], 2 * m)
    return z[:, :n].reshape(seeds.shape[0], *shape)


def poisson(u: torch.Tensor, rate: float, kmax: int = 64) -> torch.Tensor:
    """Poisson(rate) counts from uniforms ``u`` by inversion of the CDF."""
    k = torch.arange(kmax + 1, dtype=u.dtype, device=u.device)
    logpmf = k * math.log(rate) - rate - torch.lgamma(k + 1.0)
    cdf = torch.cumsum(torch.exp(logpmf), 0)
    return torch.searchsorted(cdf, u.contiguous(), right=True).clamp(max=kmax)
