"""The objective J(pi) of the infinite swarm (the mean-field limit, docs/model.md
mu_{t+1} = T(mu_t)) for the tasks whose limit is deterministic.

Method ``particles``: ``replicas`` independent swarms of ``agents`` particles
(100,000 by default) stand in for mu_t, stepped by the same core as every
finite swarm (the policy observes their histograms). The reward of an epoch is
the task's reward of the limit:

- aggregation: the task's own reward on the particles (its limit is an
  average over agents, so the particle value converges at rate 1/sqrt(agents));
- formation and moving Gaussian: W1(mu_t, target) between the particles'
  distribution and the *exact* target measure (the Gaussian mixture, not 300
  samples of it), both quantised on a ``grid`` x ``grid`` grid over X (cell
  masses of the target from the normal CDF), solved exactly (POT).

``error_estimate``: the 95% Student-t half-width over the replicas plus, for the
W1 tasks, the change of the return when the grid is halved (the quantisation
error shrinks with the cell width, so the difference bounds it from above up
to the constant).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import ConfigError
from ..env.memory import available_memory, check_memory, memory_estimate  # noqa: F401  (re-exported)
from ..scenario import Scenario

DEFAULT_AGENTS = 100_000
DEFAULT_REPLICAS = 4
DEFAULT_GRID = 48


@dataclass
class LimitResult:
    ret: float
    method: str
    error_estimate: float
    agents: int
    replicas: int
    per_replica: list[float] = field(default_factory=list)
    grid: int | None = None
    coarse_grid_return: float | None = None

    def to_dict(self) -> dict:
        d = {"return": self.ret, "method": self.method, "error_estimate": self.error_estimate,
             "agents": self.agents, "replicas": self.replicas, "per_replica": self.per_replica}
        if self.grid:
            d.update(grid=self.grid, coarse_grid_return=self.coarse_grid_return)
        return d


def _cell_masses(edges: np.ndarray, means: np.ndarray, weights: np.ndarray, var: float) -> np.ndarray:
    """Mass of each grid cell ``[G, G]`` under ``sum_k w_k N(m_k, var I)`` (renormalised to the box)."""
    s = math.sqrt(var)
    erf = np.vectorize(math.erf)
    out = np.zeros((len(edges) - 1, len(edges) - 1))
    for m, w in zip(means, weights):
        px = np.diff(0.5 * (1 + erf((edges - m[0]) / (s * math.sqrt(2)))))
        py = np.diff(0.5 * (1 + erf((edges - m[1]) / (s * math.sqrt(2)))))
        out += w * np.outer(px, py)
    return out / out.sum()


def grid_w1(x: np.ndarray, means, weights, var: float, low: float, high: float, grid: int,
            tiny: float = 1e-10) -> float:
    """W1 between the empirical measure of ``x [M, 2]`` and a Gaussian mixture, both
    quantised on a ``grid`` x ``grid`` grid over ``[low, high]^2`` (exact transport
    between the cell centres, Euclidean cost)."""
    import ot

    edges = np.linspace(low, high, grid + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    a, _, _ = np.histogram2d(x[:, 0], x[:, 1], bins=[edges, edges])
    a = a / a.sum()
    b = _cell_masses(edges, np.asarray(means, float), np.asarray(weights, float), var)
    b[b < tiny] = 0.0
    b = b / b.sum()
    cx, cy = np.meshgrid(centres, centres, indexing="ij")
    pts = np.stack([cx.ravel(), cy.ravel()], axis=1)
    ia, ib = np.flatnonzero(a.ravel()), np.flatnonzero(b.ravel())
    cost = ot.dist(pts[ia], pts[ib], metric="euclidean")
    return float(ot.emd2(a.ravel()[ia], b.ravel()[ib], cost, numItermax=10_000_000))


def _target(task, t: int):
    """(means [K, 2], weights [K], variance) of the W1 task's target at epoch t."""
    if task.name == "formation":
        m = task.mixture
        return np.asarray(m.means, float), np.asarray(m.weights, float), float(m.variance)
    if task.name == "moving_gaussian":
        c = task.center(t, 2).numpy().reshape(1, 2)
        return c, np.ones(1), float(task.variance)
    raise ConfigError("task", task.name, "a task with a W1 reward (formation, moving_gaussian)")


def limit_return(scenario: Scenario, agents: int = DEFAULT_AGENTS, replicas: int = DEFAULT_REPLICAS,
                 grid: int = DEFAULT_GRID, progress: bool = False) -> LimitResult:
    """J(pi) of the mean-field limit of ``scenario`` with its policy (closed or open loop)."""
    from tqdm.auto import tqdm

    from ..env.swarm import SwarmEnv
    from ..env.resolve import OpenLoop, open_loop_rules, resolve_controller

    s = scenario
    task = s.task_obj
    if not task.deterministic_limit:
        raise ConfigError("limit", s.task, "a task whose mean-field limit is deterministic (aggregation, "
                          "formation, moving_gaussian); task allocation's is random")
    if s.space.dim != 2:
        raise ConfigError("limit", f"{s.space.dim}-D space", "a 2-D space")
    w1_task = task.name in ("formation", "moving_gaussian")
    big = s.replace(agents=int(agents), avoidance_enabled=False)
    env = SwarmEnv(big)
    ctl = OpenLoop(env, open_loop_rules(big, big.policy)) if big.open_loop else resolve_controller(big.policy, env)
    T = env.horizon
    fine, coarse = [], []
    bar = tqdm(total=replicas * T, desc=f"limit {s.name or s.task}", unit="epoch", disable=None if progress else True,
               leave=False)
    for k in range(replicas):
        env.reset([-(10_000 + 7919 * k + s.seed)])           # seeds no evaluation episode uses
        ctl.reset(env)
        jf = jc = 0.0
        for t in range(T):
            act = ctl.act(env)
            if w1_task:
                x = env.positions[0].numpy()
                mu, w, var = _target(task, t)
                lo, hi = s.space.low[0], s.space.high[0]
                jf -= grid_w1(x, mu, w, var, lo, hi, grid)
                jc -= grid_w1(x, mu, w, var, lo, hi, max(4, grid // 2))
                env.step(act, need_reward=False)
            else:
                jf += float(env.step(act).reward[0])
            bar.update(1)
        fine.append(jf)
        coarse.append(jc)
    bar.close()
    ret = float(np.mean(fine))
    se = float(np.std(fine, ddof=1) / math.sqrt(replicas)) if replicas > 1 else 0.0
    from scipy.stats import t as student_t
    err = float(student_t.ppf(0.975, replicas - 1)) * se if replicas > 1 else float("nan")
    res = LimitResult(ret, "particles" + ("+grid-W1" if w1_task else ""), err, int(agents), int(replicas),
                      [float(v) for v in fine])
    if w1_task:
        res.grid, res.coarse_grid_return = grid, float(np.mean(coarse))
        res.error_estimate = err + abs(ret - res.coarse_grid_return)
    return res


