"""The policy and value networks of RLlib 1.13's default fully connected model.

- Hidden layers: ``tanh``, weights by RLlib's ``normc`` initialiser (each
  output unit's weight row drawn N(0, 1) and scaled to norm ``std``; std 1 for
  hidden layers, 0.01 for the output layers), biases zero.
- Policy: a diagonal Gaussian whose mean and log standard deviation are both
  outputs of the network (RLlib's ``free_log_std: False``), so the output layer
  has ``2 * act_dim`` units.
- Value: a separate network of the same hidden sizes (``vf_share_layers: False``).

Beside that ``mlp`` policy there is a ``binwise`` one (:class:`BinwisePolicy`,
beyond the paper) for observations that name points, the task slots of
``task_allocation_slots``: one small network shared by every bin computes that
bin's Gaussian from the bin's own view of the observation.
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


def constant_tail(layer: nn.Linear, start: int, value: float) -> None:
    """Make the outputs ``start:`` of ``layer`` the constant ``value`` (the log-std half)."""
    with torch.no_grad():
        layer.weight[start:].zero_()
        layer.bias[start:].fill_(value)


class GaussianPolicy(nn.Module):
    """``obs [..., obs_dim] -> (mean, log_std)`` each ``[..., act_dim]``; the
    observation is multiplied by the constant ``obs_scale`` first (1: as is)."""

    architecture = "mlp"

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], generator: torch.Generator,
                 obs_scale: float = 1.0):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.obs_scale = float(obs_scale)
        self.net = mlp([obs_dim, *hidden, 2 * act_dim], 0.01, generator)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(obs * self.obs_scale if self.obs_scale != 1.0 else obs)
        return out[..., : self.act_dim], out[..., self.act_dim:]

    def set_log_std(self, value: float) -> None:
        """Make the log standard deviation the constant ``value`` (after cloning)."""
        constant_tail(self.net[-1], self.act_dim, value)


class BinwisePolicy(nn.Module):
    """A decision-rule policy that is one network shared by every bin (beyond
    the paper; ``--network binwise``).

    For observations ``[hist (M), ..., K point slots of (x_1..x_D, remaining,
    active) from index slots_at]``, bin b's input is

    - the whole observation times ``obs_scale`` (the same for every bin),
    - the bin's own entries ``M * obs[b]`` and ``M * obs[M + b]`` (its agent and
      task histogram masses, 1 for a uniform histogram) and its centre ``c_b``,
    - the K slots as the bin sees them, nearest active first (inactive slots
      last, all zeros): ``(p_k - c_b, |p_k - c_b|, remaining_k, active_k)``,

    and its output is the bin's ``2D`` raw decision-rule entries ``(means,
    variances)`` and their ``2D`` log standard deviations; bins are laid out
    bin-major as the raw vector (rules.py), so ``(mean, log_std)`` have the
    MLP's shapes and meaning. Sorting by distance makes the input independent
    of the slots' order and continuous in the task positions (two slots tie
    where they swap), and sharing the network over bins gives every bin the
    others' data: a rule such as "move towards the nearest task" is one
    function of a bin's own view instead of M different ones.
    """

    architecture = "binwise"

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], generator: torch.Generator,
                 centres: torch.Tensor, slots_at: int, num_slots: int, obs_scale: float = 1.0):
        super().__init__()
        M, D = centres.shape
        if act_dim != M * 2 * D:
            raise ValueError(f"binwise policy: action size {act_dim} is not {M} bins x {2 * D}")
        if not (2 * M <= slots_at and slots_at + num_slots * (D + 2) == obs_dim):
            raise ValueError(f"binwise policy: {num_slots} slots of {D + 2} from index {slots_at} "
                             f"do not end the observation of {obs_dim}")
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.obs_scale = float(obs_scale)
        self.slots_at, self.num_slots, self.bins, self.dim = int(slots_at), int(num_slots), M, D
        self.register_buffer("centres", centres.to(DTYPE).clone())
        self.in_dim = obs_dim + 2 + D + num_slots * (D + 3)
        self.net = mlp([self.in_dim, *hidden, 4 * D], 0.01, generator)

    def features(self, obs: torch.Tensor, local_only: bool = False) -> torch.Tensor:
        """Every bin's input ``[B, M, in_dim]`` for observations ``[B, obs_dim]``
        (``local_only``: without the leading whole observation)."""
        B, M, D, K = obs.shape[0], self.bins, self.dim, self.num_slots
        c = self.centres.to(obs.dtype)                                      # [M, D]
        slots = obs[:, self.slots_at:].reshape(B, K, D + 2)
        active = (slots[..., D + 1] > 0.5).to(obs.dtype)                    # [B, K]
        rel = slots[:, None, :, :D] - c[None, :, None, :]                    # [B, M, K, D]
        dist = torch.sqrt((rel * rel).sum(-1))                               # [B, M, K]
        key = torch.where(active[:, None, :] > 0, dist, torch.full_like(dist, math.inf))
        order = torch.argsort(key, dim=-1, stable=True)                      # nearest active first
        per = torch.cat((rel, dist[..., None], slots[:, None, :, D:D + 1].expand(B, M, K, 1),
                         active[:, None, :, None].expand(B, M, K, 1)), -1)   # [B, M, K, D + 3]
        per = per * active[:, None, :, None]                                 # a free slot is all zeros
        per = torch.gather(per, 2, order[..., None].expand(B, M, K, D + 3)).reshape(B, M, K * (D + 3))
        own = torch.stack((obs[:, :M], obs[:, M:2 * M]), -1) * M             # [B, M, 2]
        loc = torch.cat((own, c[None].expand(B, M, D), per), -1)
        if local_only:
            return loc
        glob = (obs * self.obs_scale)[:, None, :].expand(B, M, self.obs_dim)
        return torch.cat((glob, loc), -1)

    def local_features(self, obs: torch.Tensor) -> torch.Tensor:
        """The part of :meth:`features` after the whole observation: ``[B, M, in_dim - obs_dim]``."""
        return self.features(obs, local_only=True)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The network on :meth:`features`, with its first layer split in two:
        the whole observation is the same for every bin, so its product with
        the first layer's weight columns is taken once per sample and added to
        each bin's product of the bin's own columns (the same function as
        ``net(features(obs))``, a fraction of the multiplications)."""
        lead = obs.shape[:-1]
        o = obs.reshape(-1, self.obs_dim)
        first = self.net[0]
        w_glob, w_loc = first.weight[:, :self.obs_dim], first.weight[:, self.obs_dim:]
        g = torch.nn.functional.linear(o * self.obs_scale, w_glob, first.bias)            # [B, H]
        h = torch.tanh(torch.nn.functional.linear(self.local_features(o), w_loc) + g[:, None, :])
        out = self.net[2:](h)                                                             # [B, M, 4D]
        n = 2 * self.dim
        mean, log_std = out[..., :n], out[..., n:]
        return mean.reshape(*lead, self.act_dim), log_std.reshape(*lead, self.act_dim)

    def set_log_std(self, value: float) -> None:
        constant_tail(self.net[-1], 2 * self.dim, value)


from .config import NETWORKS  # noqa: E402,F401  (the names live with the settings, torch-free)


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
