"""The state box X, the action disk U and the histogram of the swarm (docs/model.md, "Spaces").

Shapes: positions ``[B, N, D]`` (D = 2, or 3 where cheap), moves ``[B, N, D]``.
Bins are numbered row-major over the axes, ``b = ix * G + iy`` in 2-D, which is
the order of ``numpy.histogram2d(x, y, ...)[0].ravel()``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from . import _kernels
from .errors import ConfigError


@dataclass(frozen=True)
class Space:
    """Box ``X = [low, high]`` (per axis), disk ``U`` of radius ``u_max``, ``bins`` per axis.

    Defaults are the paper's: X = [-2, 2]^2, u_max = 0.2, 6 x 6 bins.
    """

    low: tuple[float, ...] = (-2.0, -2.0)
    high: tuple[float, ...] = (2.0, 2.0)
    u_max: float = 0.2
    bins: int = 6

    def __post_init__(self):
        for name in ("low", "high"):
            v = getattr(self, name)
            if not (isinstance(v, (list, tuple)) and all(
                    isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) for e in v)):
                raise ConfigError(f"space.{name}", v, "a list of 2 or 3 finite numbers")
            object.__setattr__(self, name, tuple(float(e) for e in v))
        if len(self.low) not in (2, 3) or len(self.high) != len(self.low):
            raise ConfigError("space.low/high", (self.low, self.high),
                              "two lists of equal length 2 or 3")
        if any(h <= l for l, h in zip(self.low, self.high)):
            raise ConfigError("space.high", self.high, f"each entry greater than space.low {self.low}")
        if isinstance(self.u_max, bool) or not (isinstance(self.u_max, (int, float)) and self.u_max > 0):
            raise ConfigError("space.u_max", self.u_max, "a number > 0")
        if not (isinstance(self.bins, int) and not isinstance(self.bins, bool) and self.bins >= 1):
            raise ConfigError("space.bins", self.bins, "an integer >= 1")

    @property
    def dim(self) -> int:
        return len(self.low)

    @property
    def num_bins(self) -> int:
        """M = bins ** dim (36 for the paper)."""
        return self.bins ** self.dim

    @property
    def widths(self) -> tuple[float, ...]:
        return tuple((h - l) / self.bins for l, h in zip(self.low, self.high))

    def bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.tensor(self.low, dtype=like.dtype, device=like.device)
        hi = torch.tensor(self.high, dtype=like.dtype, device=like.device)
        return lo, hi

    def clip(self, x: torch.Tensor) -> torch.Tensor:
        """Positions clipped into X, componentwise."""
        lo, hi = self.bounds(x)
        return torch.clamp(x, min=lo, max=hi)

    def project(self, u: torch.Tensor) -> torch.Tensor:
        """Radial projection onto U: ``u * min(1, u_max / |u|)`` (u = 0 stays 0)."""
        return project_disk(u, self.u_max)

    def bin_index(self, x: torch.Tensor) -> torch.Tensor:
        """Bin of each point, ``[..., D] -> [...]`` int64. Points outside X are
        clipped first; a point on an upper edge belongs to the last bin."""
        if x.device.type == "cpu" and x.dim() == 3:
            return self.bins_and_histogram(x)[0]
        return self.bin_index_reference(x)

    def bin_index_reference(self, x: torch.Tensor) -> torch.Tensor:
        """Plain torch :meth:`bin_index` (any device and shape)."""
        # numpy.histogram's left-closed bins on numpy.linspace edges; bucketizing on
        # the inner edges also sends points outside X to the first or last bin
        idx = torch.stack([torch.bucketize(x[..., k].contiguous(), self._inner_edges(k, x), right=True)
                           for k in range(self.dim)], dim=-1)
        flat = idx[..., 0]
        for k in range(1, self.dim):
            flat = flat * self.bins + idx[..., k]
        return flat

    def bins_and_histogram(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bins ``[B, N]`` and histogram ``[B, M]`` (fractions) of points ``[B, N, D]``
        in one pass (a fused kernel on CPU)."""
        if x.device.type != "cpu":
            b = self.bin_index(x)
            return b, histogram_of_bins(b, self.num_bins, dtype=x.dtype)
        pos = x.detach().to(torch.float64).contiguous()
        B, N, _ = pos.shape
        bins = torch.empty((B, N), dtype=torch.int64)
        hist = torch.empty((B, self.num_bins), dtype=torch.float64)
        lo, hi, edges = self.kernel_geometry
        _kernels.bin_histogram(pos.numpy(), lo, hi, edges, bins.numpy(), hist.numpy())
        return bins, hist.to(x.dtype)

    @functools.cached_property
    def kernel_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``low [D]``, ``high [D]`` and ``edges [D, bins+1]`` as arrays for the kernels."""
        return (np.asarray(self.low), np.asarray(self.high),
                np.stack([self.edges(k) for k in range(self.dim)]))

    def edges(self, axis: int) -> np.ndarray:
        """Bin edges of one axis, ``numpy.linspace(low, high, bins + 1)``."""
        return np.linspace(self.low[axis], self.high[axis], self.bins + 1)

    def _inner_edges(self, axis: int, like: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.edges(axis)[1:-1], dtype=like.dtype, device=like.device)

    def bin_centers(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """Centres of the bins in bin order, ``[M, D]``."""
        axes = [torch.linspace(l + w / 2, h - w / 2, self.bins, dtype=dtype, device=device)
                for l, h, w in zip(self.low, self.high, self.widths)]
        grid = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([g.reshape(-1) for g in grid], dim=-1)

    def histogram(self, x: torch.Tensor, weights: torch.Tensor | None = None,
                  normalise: bool = True) -> torch.Tensor:
        """Histogram ``[B, M]`` of points ``[B, N, D]``.

        Without weights, entries are fractions of the N points (they sum to 1).
        With ``weights [B, N]`` the weighted counts, divided by N when ``normalise``.
        """
        if weights is None and normalise:
            return self.bins_and_histogram(x)[1]
        return histogram_of_bins(self.bin_index(x), self.num_bins, weights, normalise, x.dtype)

    def uniform(self, u01: torch.Tensor) -> torch.Tensor:
        """Map uniforms in [0, 1)^D to points of X."""
        lo, hi = self.bounds(u01)
        return lo + (hi - lo) * u01


def histogram_of_bins(bins: torch.Tensor, num_bins: int, weights: torch.Tensor | None = None,
                      normalise: bool = True, dtype=torch.float64) -> torch.Tensor:
    """Histogram ``[B, M]`` from bin indices ``[B, N]`` (one scatter over the batch)."""
    B, N = bins.shape
    offset = torch.arange(B, device=bins.device)[:, None] * num_bins
    w = torch.ones((B, N), dtype=dtype, device=bins.device) if weights is None else weights.to(dtype)
    h = torch.zeros(B * num_bins, dtype=dtype, device=bins.device)
    h.index_add_(0, (bins + offset).reshape(-1), w.reshape(-1))
    h = h.reshape(B, num_bins)
    return h / N if normalise and N > 0 else h


def project_disk(u: torch.Tensor, radius: float) -> torch.Tensor:
    """Radial projection of vectors ``[..., D]`` onto the closed disk of ``radius``."""
    norm = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
    scale = torch.clamp(radius / torch.clamp(norm, min=1e-300), max=1.0)
    return u * scale
