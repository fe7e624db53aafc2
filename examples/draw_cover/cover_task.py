"""A task of your own: cover a region you draw (docs/extending.md walks
through it). Nothing in drake_mfc is edited; a scenario names this class::

    task: cover_task.py:Coverage          # a file path (or a module: mypkg.tasks:Coverage)

The drawing is a list of equal-length strings over the space, first string at
the top: ``#`` cells are to be covered, evenly; anything else is to be left.
With p the drawn density (mass 1/#cells per ``#`` cell) and h the swarm's
histogram on the drawing's cells, the reward of epoch t is::

    r_t = -(1/2) sum_c |h_t(c) - p(c)| - move_cost (1/N) sum_i |u_t^i|

(the fraction of the swarm outside its share, plus what moving costs). The
observation is the MFC histogram (no extras), so the task has no state.

The file also registers the task's ``oracle`` (full information: every agent
assigned once, by an optimal assignment, to a point of an even lattice over
the drawing, then flown there at full speed), which the normalised score of
``drake-mfc train --eval-every`` uses as its 1.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drake_mfc.core import transport
from drake_mfc.env.controllers import OraclePart, oracle_for, towards
from drake_mfc.core.errors import ConfigError
from drake_mfc.core.tasks import StepResult, Task, register

DEFAULT_DRAWING = ("........",
                   "..####..",
                   ".##..##.",
                   ".#....#.",
                   ".#....#.",
                   ".##..##.",
                   "..####..",
                   "........")


@register
@dataclass(frozen=True)
class Coverage(Task):
    name = "coverage"
    default_steps = 40

    drawing: tuple = DEFAULT_DRAWING
    move_cost: float = 0.1

    def __post_init__(self):
        rows = self.drawing
        if (not isinstance(rows, (list, tuple)) or not rows or not all(isinstance(r, str) for r in rows)
                or len({len(r) for r in rows}) != 1 or not rows[0]):
            raise ConfigError("task_params.drawing", rows, "a list of equal-length strings ('#': cover)")
        if not any("#" in r for r in rows):
            raise ConfigError("task_params.drawing", rows, "a drawing with at least one '#' cell")
        if not isinstance(self.move_cost, (int, float)) or self.move_cost < 0:
            raise ConfigError("task_params.move_cost", self.move_cost, "a number >= 0")
        object.__setattr__(self, "drawing", tuple(rows))

    @property
    def grid(self) -> tuple[int, int]:
        return len(self.drawing), len(self.drawing[0])

    def target(self, dtype=torch.float64) -> torch.Tensor:
        """p: the drawn density on the drawing's cells, row-major from the top ``[rows * cols]``."""
        mask = torch.tensor([[c == "#" for c in r] for r in self.drawing], dtype=dtype)
        return (mask / mask.sum()).reshape(-1)

    def cells(self, positions: torch.Tensor, space) -> torch.Tensor:
        """The drawing cell of every agent ``[B, N]`` (row 0 at the top of the space)."""
        rows, cols = self.grid
        lo = torch.as_tensor(space.low, dtype=positions.dtype)
        hi = torch.as_tensor(space.high, dtype=positions.dtype)
        f = (positions - lo) / (hi - lo)
        col = torch.clamp((f[..., 0] * cols).long(), 0, cols - 1)
        row = torch.clamp(((1.0 - f[..., 1]) * rows).long(), 0, rows - 1)
        return row * cols + col

    def step(self, positions, moves, t, seeds, state, space, need_reward=True):
        B, N, _ = positions.shape
        if not need_reward:
            return StepResult(torch.zeros(B, dtype=positions.dtype), state)
        rows, cols = self.grid
        idx = self.cells(positions, space)
        h = torch.zeros((B, rows * cols), dtype=positions.dtype).scatter_add_(
            1, idx, torch.full(idx.shape, 1.0 / N, dtype=positions.dtype))
        miss = 0.5 * (h - self.target(positions.dtype)).abs().sum(dim=1)
        effort = torch.linalg.vector_norm(moves, dim=-1).mean(dim=1)
        return StepResult(-miss - self.move_cost * effort, state)

    def lattice(self, n: int, space) -> np.ndarray:
        """``n`` points spread evenly over the ``#`` cells (the oracle's goals)."""
        rows, cols = self.grid
        lo, hi = np.asarray(space.low, float), np.asarray(space.high, float)
        w = (hi - lo) / np.array([cols, rows])
        cells = [(r, c) for r in range(rows) for c in range(cols) if self.drawing[r][c] == "#"]
        per = np.full(len(cells), n // len(cells))
        per[: n % len(cells)] += 1
        pts = []
        for (r, c), k in zip(cells, per):
            side = int(np.ceil(np.sqrt(k)))
            g = (np.arange(side) + 0.5) / side
            sub = np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)[:k]
            x0 = lo[0] + c * w[0]
            y0 = hi[1] - (r + 1) * w[1]
            pts.append(np.stack([x0 + sub[:, 0] * w[0], y0 + sub[:, 1] * w[1]], 1))
        return np.concatenate(pts)


@oracle_for("coverage")
class CoverageOracle(OraclePart):
    def reset(self, env):
        q = self.task.lattice(env.agents, self.space)
        x = env.positions.cpu().numpy()
        goals = [q[transport.assignment(x[b], q)] for b in range(env.batch_size)]
        self.goals = torch.from_numpy(np.stack(goals)).to(env.dtype)

    def act(self, env):
        return towards(env.positions, self.goals, self.space.u_max)
