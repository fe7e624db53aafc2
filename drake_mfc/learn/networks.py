"""The policy and value networks of RLlib 1.13's default fully connected model.

- Hidden layers: ``tanh``, weights by RLlib's ``normc`` initialiser (each
  output unit's weight row drawn N(0, 1) and scaled to norm ``std``; std 1 for
  hidden layers, 0.01 for the output layers), biases zero.
- Policy: a diagonal Gaussian whose mean and log standard deviation are both
  outputs of the network (RLlib's ``free_log_std: False``), so the output layer
  has ``2 * act_dim`` units.
- Value: a separate network of the same hidden sizes (``vf_share_layers: False``).
"""
from __future__ import annotations

import math

import torch
from torch import nn

DTYPE = torch.float32


def normc_(weight: torch.Tensor, std: float, generator: torch.Generator) -> None:
    with torch.no_grad():
        w = torch.randn(weight.shape, generator=generator, dtype=weight.dtype)
        weight.copy_(w * (std / torch.sqrt((w * w).sum(dim=1, keepdim=True))))


def mlp(sizes: list[int], out_std: float, generator: torch.Generator) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1], dtype=DTYPE)
        last = i == len(sizes) - 2
        normc_(lin.weight, out_std if last else 1.0, generator)
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class GaussianPolicy(nn.Module):
    """``obs [..., obs_dim] -> (mean, log_std)`` each ``[..., act_dim]``; the
    observation is multiplied by the constant ``obs_scale`` first (1: as is)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], generator: torch.Generator,
                 obs_scale: float = 1.0):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.obs_scale = float(obs_scale)
        self.net = mlp([obs_dim, *hidden, 2 * act_dim], 0.01, generator)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(obs * self.obs_scale if self.obs_scale != 1.0 else obs)
        return out[..., : self.act_dim], out[..., self.act_dim:]


class ValueNet(nn.Module):
    def __init__(self, obs_dim: int, hidden: tuple[int, ...], generator: torch.Generator, obs_scale: float = 1.0):
        super().__init__()
        self.obs_scale = float(obs_scale)
        self.net = mlp([obs_dim, *hidden, 1], 0.01, generator)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs * self.obs_scale if self.obs_scale != 1.0 else obs)[..., 0]


LOG_2PI = math.log(2.0 * math.pi)


def log_prob(mean: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Log density of the diagonal Gaussian, summed over the last axis."""
    z = (action - mean) * torch.exp(-log_std)
    return (-0.5 * z * z - log_std - 0.5 * LOG_2PI).sum(dim=-1)


def kl_divergence(mean0, log_std0, mean1, log_std1) -> torch.Tensor:
    """KL(N0 || N1) of diagonal Gaussians, summed over the last axis."""
    var0, var1 = torch.exp(2 * log_std0), torch.exp(2 * log_std1)
    return (log_std1 - log_std0 + (var0 + (mean0 - mean1) ** 2) / (2.0 * var1) - 0.5).sum(dim=-1)


def entropy(log_std: torch.Tensor) -> torch.Tensor:
    return (log_std + 0.5 * (1.0 + LOG_2PI)).sum(dim=-1)
