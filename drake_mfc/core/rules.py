"""Decision rules: per-bin Gaussians over U (docs/model.md, "Decision rules").

A policy emits a raw vector ``a`` of ``M * 4`` numbers (144 for the paper's
6 x 6 grid), laid out bin-major: ``a.reshape(M, 4)[b] = (m_x, m_y, v_x, v_y)``
(3-D spaces: ``M * 6``, means then variances). It is clipped to [-1, 1] and
mapped affinely::

    theta_b = u_max * a_b[:D]                  (mean move of bin b)
    v_b     = max(v_scale * (a_b[D:] + 1), v_min)   (variances; v in (0, 0.25])

The paper writes the covariance as diag(sigma1, sigma2) with sigma in
(0, 0.25]: these are variances, hence ``v_scale = 0.125``. ``v_min`` is the
small positive floor the paper leaves open **[choice: 1e-6]**.
Every agent in bin b draws ``u ~ N(theta_b, diag(v_b))``; the draw is
radially projected onto U.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import _kernels, rng
from .space import Space

V_SCALE = 0.125
V_MIN = 1e-6


@dataclass
class DecisionRules:
    """Gaussian decision rules for B swarms: ``means [B, M, D]``, ``variances [B, M, D]``.

    Variances may be exactly zero (a deterministic rule, e.g. the ``zero`` controller).
    """

    means: torch.Tensor
    variances: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @staticmethod
    def raw_size(space: Space) -> int:
        return space.num_bins * 2 * space.dim

    @classmethod
    def from_raw(cls, raw: torch.Tensor, space: Space, v_scale: float = V_SCALE,
                 v_min: float = V_MIN) -> "DecisionRules":
        """Raw policy output ``[B, M*2D]`` -> rules (clip to [-1, 1], affine map)."""
        D, M = space.dim, space.num_bins
        if raw.shape[-1] != M * 2 * D:
            raise ValueError(f"raw decision rule has {raw.shape[-1]} entries; expected {M * 2 * D}")
        return cls(*raw_to_gaussian(raw.reshape(raw.shape[0], M, 2 * D), space, v_scale, v_min))

    def to_raw(self, space: Space, v_scale: float = V_SCALE) -> torch.Tensor:
        """Inverse of :meth:`from_raw` for rules inside its range, ``[B, M*2D]``."""
        a = torch.cat((self.means / space.u_max, self.variances / v_scale - 1.0), dim=-1)
        return a.reshape(a.shape[0], -1)


def raw_to_gaussian(raw: torch.Tensor, space: Space, v_scale: float = V_SCALE,
                    v_min: float = V_MIN) -> tuple[torch.Tensor, torch.Tensor]:
    """The affine map of docs/model.md on raw parameters ``[..., 2D]`` -> (means, variances) ``[..., D]``."""
    D = space.dim
    a = torch.clamp(raw, -1.0, 1.0)
    return space.u_max * a[..., :D], torch.clamp(v_scale * (a[..., D:] + 1.0), min=v_min)


def gaussian_moves(means: torch.Tensor, variances: torch.Tensor, z: torch.Tensor,
                   space: Space) -> torch.Tensor:
    """Moves ``mean + sqrt(var) * z`` projected onto U (all ``[B, N, D]``)."""
    return space.project(means + torch.sqrt(variances) * z)


def draw_moves(rules: DecisionRules, positions: torch.Tensor, seeds: torch.Tensor,
               step, space: Space, bins: torch.Tensor | None = None) -> torch.Tensor:
    """Every agent's move drawn from the rule of its bin: ``[B, N, D]``.

    The standard normals come from stream MOVE at ``step``, element ``i * D + k``
    for agent i and axis k, so agent i's draw is the same in any batch. ``bins
    [B, N]`` may be passed when the caller has them; rules of batch 1 are shared
    by every swarm (open loop).
    """
    if bins is None:
        bins = space.bin_index(positions)                                 # [B, N]
    return draw_from_bins(rules, bins, seeds, step, space, positions.dtype)


def draw_from_bins(rules: DecisionRules, bins: torch.Tensor, seeds: torch.Tensor, step,
                   space: Space, dtype=torch.float64) -> torch.Tensor:
    """Moves ``[B, N, D]`` for agents whose rule index is ``bins [B, N]``."""
    if bins.device.type != "cpu":
        return draw_moves_reference(rules, bins, seeds, step, space, dtype)
    # fused kernel: the normals of rng.normal (to ~1e-15), the gather and the projection
    B, N = bins.shape
    out = torch.empty((B, N, space.dim), dtype=torch.float64)
    k = rng.keys(seeds, rng.Stream.MOVE, step)
    _kernels.draw_gaussian(bins.contiguous().numpy(), _kernels.as_array(rules.means), _kernels.as_array(rules.variances),
                           rng.cpu_keys(k), float(space.u_max), out.numpy())
    return out.to(dtype)


def draw_moves_reference(rules: DecisionRules, bins: torch.Tensor, seeds: torch.Tensor, step,
                         space: Space, dtype=torch.float64) -> torch.Tensor:
    """Plain torch :func:`draw_moves` (any device; the CPU kernel is tested against it)."""
    B, N = bins.shape
    D = space.dim
    idx = bins[..., None].expand(B, N, D)
    means, variances = rules.means.expand(B, -1, -1), rules.variances.expand(B, -1, -1)
    mu = torch.gather(means, 1, idx)
    var = torch.gather(variances, 1, idx)
    z = rng.normal(seeds, rng.Stream.MOVE, step, (N, D), dtype=dtype)
    return gaussian_moves(mu, var, z, space)


def draw_agent_moves(raw_agents: torch.Tensor, seeds: torch.Tensor, step, space: Space,
                     v_scale: float = V_SCALE, v_min: float = V_MIN) -> torch.Tensor:
    """MARL view: each agent's own raw Gaussian parameters ``[B, N, 2D]`` -> moves
    ``[B, N, D]``, with the same affine map and the same MOVE stream as the MFC view."""
    B, N, _ = raw_agents.shape
    mu, var = raw_to_gaussian(raw_agents, space, v_scale, v_min)
    # agent i uses "rule" i: the same kernel (and numbers) as the MFC view
    own = torch.arange(N, device=raw_agents.device).expand(B, N)
    return draw_from_bins(DecisionRules(mu, var), own, seeds, step, space, raw_agents.dtype)
