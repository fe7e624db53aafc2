"""Task allocation, task 3 of docs/model.md, 200 epochs.

Each epoch ``Poisson(rate)`` tasks arrive at Uniform(X) locations, admitted
only while fewer than ``max_tasks`` are active; a new task has ``length``.
An active task l is processed by::

    dL^l = min(1, (1/N) sum_i max(0, 1 - |x^i - x^l| / radius))     (radius 0.5: 1 - 2d)

``L^l <- L^l - dL^l``; it disappears when ``L^l <= 0``. The reward is
``sum_l min(dL^l, L^l)`` **[choice]**: the processed length. Order within an
epoch **[choice]**: reward from x_t and the tasks active at t, then arrivals
(so an episode starts with no task). The observation adds a histogram of the
active task locations weighted by remaining length and divided by
``max_tasks * length`` **[choice]**. With ``observe_slots`` (the
``task_allocation_slots`` scenario, beyond the paper) it also adds the K task
slots, slot-major: ``(x, y, remaining length / length, active flag)`` each, in
slot order (zeros for a free slot), as a lab that knows where its tasks are
would observe them.

State: ``tasks [B, K, 4]`` = (x, y, remaining length, active flag), K = max_tasks;
arrivals fill the lowest free slots. Arrival k of epoch t is placed at
elements (2k, 2k+1) of stream TASK_LOCATION at step t; the count is drawn
by inversion from element 0 of stream TASK.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import _kernels, rng
from ..errors import ConfigError
from .base import StepResult, Task, positive_int, positive_number, register


@register
@dataclass(frozen=True)
class TaskAllocation(Task):
    name = "task_allocation"
    default_steps = 200
    deterministic_limit = False
    record_key = "tasks"

    rate: float = 0.4
    max_tasks: int = 5
    length: float = 10.0
    radius: float = 0.5
    #: add the task slots (position, remaining / length, active) to the observation
    observe_slots: bool = False

    def __post_init__(self):
        if not isinstance(self.observe_slots, bool):
            raise ConfigError("task_params.observe_slots", self.observe_slots, "true or false")
        positive_number(self.name, "rate", self.rate, allow_zero=True)
        positive_int(self.name, "max_tasks", self.max_tasks)
        positive_number(self.name, "length", self.length)
        positive_number(self.name, "radius", self.radius)

    def extra_dim(self, space):
        return space.num_bins + (4 * self.max_tasks if self.observe_slots else 0)

    def extras_bounds(self, space):
        if not self.observe_slots:
            return (0.0, 1.0)
        return (min(0.0, *space.low), max(1.0, *space.high))

    def point_slots(self, space):
        return (space.num_bins, self.max_tasks) if self.observe_slots else None

    def observed_tasks(self, extras: torch.Tensor, space) -> tuple[torch.Tensor, torch.Tensor]:
        """What the observation extras ``[B, extra_dim]`` tell of the tasks:
        places ``[B, P, 2]`` and an active mask ``[B, P]``. From the histogram
        (P = M) a task is known only by its bin, placed at the bin's centre; with
        slots (P = K) by its exact position."""
        B, M = extras.shape[0], space.num_bins
        if self.observe_slots:
            slots = extras[:, M:].reshape(B, self.max_tasks, 4)
            return slots[..., :2], slots[..., 3] > 0.5
        return space.bin_centers(extras.dtype).expand(B, M, 2), extras[:, :M] > 0

    def reset(self, seeds, space, dtype=torch.float64):
        if space.dim != 2:
            raise ConfigError("space.low", space.low, "2-D spaces for task_allocation")
        return {"tasks": torch.zeros((seeds.shape[0], self.max_tasks, 4), dtype=dtype, device=seeds.device)}

    def extras(self, state, t, space, batch, dtype=torch.float64):
        tasks = state["tasks"]
        w = tasks[..., 2] * tasks[..., 3] / (self.max_tasks * self.length)
        hist = space.histogram(tasks[..., :2], weights=w, normalise=False).to(dtype)
        if not self.observe_slots:
            return hist
        slots = torch.cat((tasks[..., :2], tasks[..., 2:3] / self.length, tasks[..., 3:4]), dim=-1)
        return torch.cat((hist, slots.reshape(slots.shape[0], -1).to(dtype)), dim=1)

    def processing(self, positions: torch.Tensor, tasks: torch.Tensor) -> torch.Tensor:
        """``dL [B, K]`` for every slot (active or not) from ``positions [B, N, 2]``."""
        if positions.device.type == "cpu":
            out = torch.empty(tasks.shape[:2], dtype=torch.float64)
            _kernels.task_processing(_kernels.as_array(tasks), _kernels.as_array(positions),
                                     float(self.radius), out.numpy())
            return out.to(positions.dtype)
        return self.processing_reference(positions, tasks)

    def processing_reference(self, positions: torch.Tensor, tasks: torch.Tensor) -> torch.Tensor:
        """Plain torch :meth:`processing` (any device; the CPU kernel is tested against it)."""
        d = torch.cdist(tasks[..., :2], positions)                       # [B, K, N]
        return torch.clamp(torch.clamp(1.0 - d / self.radius, min=0.0).mean(dim=2), max=1.0)

    def step(self, positions, moves, t, seeds, state, space, need_reward=True):
        tasks = state["tasks"]
        record = tasks.clone()
        active = tasks[..., 3] > 0
        remaining = tasks[..., 2]
        dl = self.processing(positions, tasks) * active
        reward = torch.minimum(dl, remaining).sum(dim=1)
        left = remaining - dl
        alive = active & (left > 0)
        new = torch.where(alive[..., None], torch.cat((tasks[..., :2], left[..., None], alive[..., None].to(tasks.dtype)), -1),
                          torch.zeros_like(tasks))
        new = self._arrivals(new, alive, t, seeds, space)
        return StepResult(reward.to(positions.dtype), {"tasks": new}, {"tasks": record})

    def _arrivals(self, tasks, alive, t, seeds, space):
        B, K, _ = tasks.shape
        u = rng.uniform(seeds, rng.Stream.TASK, t, (1,), dtype=tasks.dtype)[:, 0]
        count = rng.poisson(u, self.rate) if self.rate > 0 else torch.zeros(B, dtype=torch.int64)
        admit = torch.minimum(count, K - alive.sum(dim=1))                # [B]
        loc = space.uniform(rng.uniform(seeds, rng.Stream.TASK_LOCATION, t, (K, 2), dtype=tasks.dtype))
        # rank of each free slot among the free slots: the k-th free slot takes arrival k
        free = ~alive
        rank = torch.cumsum(free.to(torch.int64), dim=1) - 1
        take = free & (rank < admit[:, None])
        idx = rank.clamp(min=0)[..., None].expand(B, K, 2)
        placed = torch.cat((torch.gather(loc, 1, idx),
                            torch.full((B, K, 1), self.length, dtype=tasks.dtype),
                            torch.ones((B, K, 1), dtype=tasks.dtype)), -1)
        return torch.where(take[..., None], placed, tasks)
