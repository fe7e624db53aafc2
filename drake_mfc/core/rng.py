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
    normal                  = ndtri(((bits >> 11) + 1/2) * 2**-53)

where ``ndtri`` is Wichura's AS241 inverse normal CDF (relative error ~1e-16;
no rejection, one word per normal, and branch-light, so it is several times
cheaper than Box-Muller's log, sqrt, sin and cos).

with ``G = 0x9E3779B97F4A7C15``. The element index ``j`` runs over the
flattened per-swarm shape, so a swarm's draws do not depend on the batch.

The arithmetic runs on torch ``int64`` tensors (two's complement wrap-around;
``tests/core/test_rng.py`` checks it bit for bit against a ``numpy.uint64``
reference), so streams are available on any torch device.
"""
from __future__ import annotations

import enum
import math
from typing import Sequence

import numpy as np
import torch

from . import _kernels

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
    if seeds.device.type == "cpu":  # one fused call instead of ~30 tiny tensor ops
        out = torch.empty(seeds.shape, dtype=torch.int64)
        step_g = (step.expand(seeds.shape) * G).contiguous()
        _kernels.stream_keys(cpu_keys(seeds), np.uint64((int(stream) * _G) % (1 << 64)),
                             cpu_keys(step_g), cpu_keys(out))
        return out
    return keys_reference(seeds, stream, step)


def keys_reference(seeds: torch.Tensor, stream: int, step: torch.Tensor) -> torch.Tensor:
    """Plain torch :func:`keys` (any device)."""
    k = mix(seeds + G)
    k = mix(k ^ _s64(int(stream) * _G))
    return mix(k + step * G)


def bits(key: torch.Tensor, n: int) -> torch.Tensor:
    """``[B, n]`` random int64 words for keys ``[B]``."""
    j = torch.arange(1, n + 1, dtype=torch.int64, device=key.device)
    return mix(key[:, None] + j[None, :] * G)


def _draw(seeds: torch.Tensor, stream: int, step, shape: Sequence[int], dtype, kernel,
          from_bits) -> torch.Tensor:
    """Draws ``[B, *shape]``: a fused numba kernel on CPU, else ``from_bits`` on the words."""
    n = math.prod(shape)
    k = keys(seeds, stream, step)
    if k.device.type == "cpu":
        out = torch.empty((k.shape[0], n), dtype=torch.float64)
        kernel(cpu_keys(k), out.numpy())
    else:
        out = from_bits(bits(k, n))
    return out.to(dtype).reshape(seeds.shape[0], *shape)


def uniform(seeds: torch.Tensor, stream: int, step, shape: Sequence[int],
            dtype=torch.float64) -> torch.Tensor:
    """Uniform draws in [0, 1), shape ``[B, *shape]`` (the kernel is bit-identical)."""
    return _draw(seeds, stream, step, shape, dtype, _kernels.uniform_bits, uniform_from_bits)


def normal(seeds: torch.Tensor, stream: int, step, shape: Sequence[int],
           dtype=torch.float64) -> torch.Tensor:
    """Standard normal draws, shape ``[B, *shape]``: element j is ``ndtri`` of the
    open uniform of word j (the kernel agrees to ~1e-15)."""
    return _draw(seeds, stream, step, shape, dtype, _kernels.normal_bits,
                 lambda b: ndtri(open_uniform_from_bits(b)))


def cpu_keys(k: torch.Tensor):
    """int64 keys as the uint64 array the numba kernels take (same bits)."""
    return k.contiguous().numpy().view("uint64")


def uniform_from_bits(b: torch.Tensor, dtype=torch.float64) -> torch.Tensor:
    """The top 53 bits of each word as a float in [0, 1)."""
    return _srl(b, 11).to(dtype) * (2.0 ** -53)


def open_uniform_from_bits(b: torch.Tensor) -> torch.Tensor:
    """``((bits >> 11) + 1/2) 2^-53``: strictly inside (0, 1), for the inverse CDF."""
    return (_srl(b, 11).to(torch.float64) + 0.5) * (2.0 ** -53)


def _horner(c, r: torch.Tensor) -> torch.Tensor:
    acc = torch.full_like(r, c[-1])
    for a in reversed(c[:-1]):
        acc = acc * r + a
    return acc


def ndtri(p: torch.Tensor) -> torch.Tensor:
    """Inverse standard normal CDF on tensors (AS241, the formula of ``_kernels.ndtri``)."""
    q = p - 0.5
    r = 0.180625 - q * q
    central = q * _horner(_kernels.AS241_A, r) / _horner(_kernels.AS241_B, r)
    t = torch.sqrt(-torch.log(torch.where(q < 0, p, 1.0 - p).clamp(min=1e-300)))
    mid = _horner(_kernels.AS241_C, t - 1.6) / _horner(_kernels.AS241_D, t - 1.6)
    far = _horner(_kernels.AS241_E, t - 5.0) / _horner(_kernels.AS241_F, t - 5.0)
    tail = torch.where(t <= 5.0, mid, far)
    return torch.where(q.abs() <= 0.425, central, torch.where(q < 0, -tail, tail))


def poisson(u: torch.Tensor, rate: float, kmax: int = 64) -> torch.Tensor:
    """Poisson(rate) counts from uniforms ``u`` by inversion of the CDF."""
    k = torch.arange(kmax + 1, dtype=u.dtype, device=u.device)
    logpmf = k * math.log(rate) - rate - torch.lgamma(k + 1.0)
    cdf = torch.cumsum(torch.exp(logpmf), 0)
    return torch.searchsorted(cdf, u.contiguous(), right=True).clamp(max=kmax)
