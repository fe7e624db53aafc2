"""A controller of your own (docs/extending.md): every bin of the histogram
moves its agents towards the nearest covered cell of the drawing, with a
spread that fills the cell, as per-bin Gaussian decision rules (so it also
runs open loop and can be planned as a flight).

    drake-mfc evaluate cover.yaml --policy cover_ring.py:TowardsRing
"""
from __future__ import annotations

import torch

from drake_mfc.env.controllers import Controller
from drake_mfc.core.rules import DecisionRules


class TowardsRing(Controller):
    name = "towards_ring"

    def __init__(self, env, spread: float = 0.02):
        super().__init__(env)
        task, sp = env.task, env.space
        rows, cols = task.grid
        lo, hi = torch.tensor(sp.low, dtype=torch.float64), torch.tensor(sp.high, dtype=torch.float64)
        w = (hi - lo) / torch.tensor([cols, rows], dtype=torch.float64)
        covered = torch.tensor([[lo[0] + (c + 0.5) * w[0], hi[1] - (r + 0.5) * w[1]]
                                for r in range(rows) for c in range(cols) if task.drawing[r][c] == "#"])
        centres = sp.bin_centers(torch.float64)                                 # [M, 2]
        nearest = covered[torch.cdist(centres, covered).argmin(dim=1)]          # [M, 2]
        step = nearest - centres
        norm = torch.linalg.vector_norm(step, dim=1, keepdim=True).clamp(min=1e-12)
        self.means = step * torch.clamp(sp.u_max / norm, max=1.0)               # at most u_max
        self.variances = torch.full_like(self.means, spread)

    def act(self, env):
        B = env.batch_size
        return DecisionRules(self.means.expand(B, -1, -1).to(env.dtype).clone(),
                             self.variances.expand(B, -1, -1).to(env.dtype).clone())
