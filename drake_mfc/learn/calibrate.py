"""Choosing a policy's prior agents N0 (the mean-field observer's weight of its
prediction, :mod:`drake_mfc.env.observer`) by measurement, and writing it
into the policy file's header (docs/training.md, "The fleet's N").

For every N0 of a grid and every swarm size of a lab's range, the policy
flies closed loop with the observer on the same calibration episodes as the
reference: the open loop where the task's mean-field limit is deterministic
(the decision rules a closed-loop policy should at least match), else the
plain closed loop (N0 = 0). The chosen N0 (:func:`choose`): among those at
least as good as the reference at every size, the largest mean gain relative
to the reference's return (the sizes' returns differ in scale); where none
is, the largest *smallest* gain across the sizes; ties go to the smaller N0
(more feedback). The grid's largest N0 is close to the open loop itself. The calibration episodes are seeded from :data:`CALIBRATION_SEED`, far
from the evaluation seeds (0, 1, ...) that results are reported on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import PolicyError

if TYPE_CHECKING:                                    # (torch stays out of `drake-mfc --help`)
    from ..scenario import Scenario

#: the candidates (agents); 0 is the histogram as measured
GRID = (0.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0, 10000.0)
#: the swarm sizes a lab flies, and the limit's
SIZES = (5, 10, 20, 50, 300)
EPISODES = 20
#: episode k of the calibration has seed CALIBRATION_SEED + k
CALIBRATION_SEED = 1_000_000


@dataclass
class Calibration:
    prior_agents: float
    reference: str                                   # "open loop" or "closed loop (N0 = 0)"
    sizes: tuple[int, ...]
    grid: tuple[float, ...]
    episodes: int
    seed: int
    #: gain[i][j]: mean return with grid[i] minus the reference's, at sizes[j]
    gain: list[list[float]] = field(default_factory=list)
    reference_return: list[float] = field(default_factory=list)

    def header(self) -> dict:
        """What the policy header records (``observer``) beside ``prior_agents``."""
        return {"prior_agents": self.prior_agents, "reference": self.reference, "sizes": list(self.sizes),
                "grid": list(self.grid), "episodes": self.episodes, "seed": self.seed,
                "gain": [[round(g, 5) for g in row] for row in self.gain],
                "reference_return": [round(r, 5) for r in self.reference_return]}

    def table(self) -> str:
        """The gains as a text table (one row a candidate, * the chosen one)."""
        head = "N0".rjust(8) + "".join(f"N={n}".rjust(10) for n in self.sizes) + "   smallest"
        rows = [head]
        for n0, row in zip(self.grid, self.gain):
            mark = "*" if n0 == self.prior_agents else " "
            rows.append(f"{mark}{n0:7g}" + "".join(f"{g:+10.3f}" for g in row) + f"   {min(row):+.3f}")
        return "\n".join(rows)


def calibrate(scenario: "Scenario", policy: str, sizes=SIZES, grid=GRID, episodes: int = EPISODES,
              progress: bool = True) -> Calibration:
    """Measure the gain of every N0 of ``grid`` over the reference at every size and choose N0."""
    from tqdm.auto import tqdm

    from ..env.evaluate import evaluate

    sizes, grid = tuple(int(n) for n in sizes), check_grid(grid)
    if not sizes or not grid or episodes < 1:
        raise PolicyError("calibrate: give at least one swarm size, one N0 and one episode")
    base = scenario.replace(policy=policy, seed=CALIBRATION_SEED, control="closed_loop", prior_agents=None)
    open_ref = base.task_obj.deterministic_limit
    bar = tqdm(total=len(sizes) * (len(grid) + 1), desc="calibrate prior agents", unit="run",
               disable=None if progress else True, leave=False)
    ref, got = [], np.zeros((len(grid), len(sizes)))
    try:
        for j, n in enumerate(sizes):
            s = base.replace(agents=n)
            r0 = evaluate(s.replace(control="open_loop") if open_ref else s.replace(prior_agents=0.0),
                          episodes=episodes, progress=False).returns
            ref.append(float(np.mean(r0)))
            bar.update()
            for i, n0 in enumerate(grid):
                r = evaluate(s.replace(prior_agents=n0), episodes=episodes, progress=False).returns
                got[i, j] = float(np.mean(r - r0))
                bar.update()
    finally:
        bar.close()
    best = choose(got, np.asarray(ref))
    return Calibration(grid[best], "open loop" if open_ref else "closed loop (N0 = 0)", sizes, grid, episodes,
                       CALIBRATION_SEED, got.tolist(), ref)


def choose(gain: np.ndarray, reference: np.ndarray) -> int:
    """The row of ``gain [candidates, sizes]`` (candidates in ascending N0) to take: among the rows with
    no negative gain, the largest mean gain relative to ``|reference [sizes]|``; else the largest
    smallest gain; the first (smallest N0) of equals."""
    gain = np.asarray(gain, dtype=float)
    ok = (gain >= 0).all(axis=1)
    if ok.any():
        rel = (gain / np.maximum(np.abs(np.asarray(reference, dtype=float)), 1e-12)).mean(axis=1)
        score = np.where(ok, rel, -np.inf)
    else:
        score = gain.min(axis=1)
    return int(np.flatnonzero(score == score.max())[0])


def write_prior_agents(path: str | Path, cal: Calibration) -> None:
    """Put ``cal``'s N0 (and how it was chosen, ``observer``) into the policy file's header (atomically)."""
    from .policy import load_policy, save_policy

    pol = load_policy(path)
    if pol.mode != "mfc":
        raise PolicyError(f"policy {str(path)!r} is a {pol.mode} policy: the observer applies to MFC policies")
    save_policy(path, pol.net, {**pol.header, "prior_agents": cal.prior_agents, "observer": cal.header()})


def check_grid(grid) -> tuple[float, ...]:
    g = tuple(sorted(float(x) for x in grid))
    if any(not (math.isfinite(x) and x >= 0) for x in g):
        raise PolicyError(f"calibrate: N0 candidates must be finite numbers >= 0, got {list(grid)}")
    return g
