"""Built-in controllers, registered by name and usable wherever a policy is.

- ``zero``: every agent stays put (decision rules with zero mean and zero
  variance, so the moves are exactly 0 and open-loop use works).
- ``random``: uniformly random raw decision rules, ``a ~ U[-1, 1]^(M*2D)``
  each epoch, from stream CONTROLLER.
- ``rules``: the action-class reference. A hand-written controller that sees
  only what an MFC policy sees, the current observation (histogram of the
  swarm plus the task's extras), and acts only through per-bin Gaussian
  decision rules, so it runs wherever a policy does, open loop included. It is
  memoryless like the policy network: every rule is a function of the current
  observation alone (:meth:`Rules.rules_of`), which is also what behaviour
  cloning imitates (``drake-mfc train --init rules``). All agents of a bin
  share one Gaussian, so a bin moves its agents rigidly; a bin is placed at
  its centre (the observation says nothing finer). Per task, with the gains
  and variances picked on a measured grid (20-50 episodes, N = 300; the
  100-episode scores: ``benchmarks/policy_scores.py``):

  * aggregation: every bin moves by ``0.25 (c - centre_b)`` (at most u_max),
    c the centroid of the histogram; a gain below 1 lets the bins close in
    without overshooting each other (gain 1: 0.89, 0.25: 0.93).
  * formation: a discrete optimal transport plan from the histogram (masses
    at bin centres) to a 200-point quantisation of mu*; bin b moves by
    ``0.3 (T_b - centre_b)``, T_b the barycentre of what it sends, with
    variance 0.015 per axis (the spread refills each target Gaussian that
    rigid bins cannot).
  * moving Gaussian: as formation, towards N(c_{t+1}, variance I) with
    c_{t+1} read from the phase in the observation, plus the feed-forward
    ``v = c_{t+1} - c_t``: ``v + 0.2 (T_b - centre_b - v)``, variance 0.005.
  * task allocation (and its slots variant): every bin moves at full speed
    towards the nearest active task (the centre of the task's bin from the
    task histogram, the exact position with slots); the bin that holds the
    task moves its agents only 0.4 of the way from its centre to the task
    (with slots; at bin resolution the task is at the centre), so they drift
    slowly past it instead of piling on the bin's edge (slots, 50 episodes:
    gain 1: 0.67, 0.5: 0.67, 0.4: 0.70, 0.3: 0.69, 0: 0.47). Variance 0.01
    at bin resolution: the jitter spreads the agents that arrive over the
    task's bin instead of leaving them on its edge (variance 1e-6: 0.24, 0.01:
    0.41). With slots only the task's own bin jitters, with variance 0.007,
    the others stay at the floor 1e-6 (``benchmarks/investigations/rules_grid.py``, 150
    episodes, seeds 1000..: own-bin variance 1e-6: 0.701, 0.005: 0.713, 0.007:
    0.722, 0.01: 0.717, 0.015: 0.708; 0.01 on every bin: 0.67 on 50): arrivals pile on the edge they
    enter by, which is where the agents lose most (their mean distance to
    the task is 0.29 for tasks near their bin's centre against 0.19 near its
    edge). With no task active every bin stays.
- ``oracle``: a centralised controller with full information (positions,
  task state, epoch), the reference that learned policies are scored
  against. It acts with per-agent moves, so it has no decision rules and
  cannot run open loop. Per task:

  * aggregation: every agent moves straight towards the current centroid at
    full speed (stopping on it); at the last epoch nobody moves, since a move
    then costs 0.3 |u| and its benefit would come after the episode.
  * formation: a fixed quantisation of mu* (N points: each component gets
    its share of agents, placed on a sunflower spiral at the radial
    quantiles of its Gaussian) is assigned to the agents by an exact
    optimal-transport assignment at t = 0; agents then fly straight at full
    speed. Straight moves towards assigned targets keep an optimal plan
    optimal (each matched cost drops by the distance flown, no other pairing
    can drop more), so the plan is never recomputed.
  * task allocation: every agent flies at full speed to the nearest active
    task and sits on it (all placements of agents on distinct tasks process
    the same total, so the nearest task minimises the time lost travelling);
    with no task active it flies towards the centre of X, the point closest on
    average to the next uniformly placed arrival.
  * moving Gaussian: the quantisation of N(0, variance I) translated to the
    next centre c_{t+1} is assigned to the agents by an exact assignment
    (recomputed while some agent is still more than one move away from its
    target), and every agent flies straight to its target.
"""
from __future__ import annotations

import functools
import math
from typing import Callable

import numpy as np
import torch

from ..core import rng, transport
from .swarm import Action, Moves, SwarmEnv
from ..core.errors import PolicyError
from ..core.rules import V_MIN, DecisionRules
from ..core.space import project_disk

_CONTROLLERS: dict[str, type["Controller"]] = {}
_ORACLES: dict[str, type["OraclePart"]] = {}
_RULES: dict[str, Callable] = {}


def register(cls):
    _CONTROLLERS[cls.name] = cls
    return cls


def controller_names() -> list[str]:
    return sorted(_CONTROLLERS)


def make_controller(name: str, env: SwarmEnv) -> "Controller":
    """Built-in controller ``name`` for the environment's scenario."""
    if name not in _CONTROLLERS:
        raise PolicyError(f"unknown controller {name!r}; built-in controllers: {', '.join(controller_names())}")
    return _CONTROLLERS[name](env)


class Controller:
    """``reset(env)`` at the start of an episode batch, ``act(env)`` once per epoch."""

    name = ""
    #: whether act() returns DecisionRules (needed for open-loop control)
    has_decision_rules = True

    def __init__(self, env: SwarmEnv):
        self.space = env.space
        self.scenario = env.scenario

    def reset(self, env: SwarmEnv) -> None:
        pass

    def act(self, env: SwarmEnv) -> Action:
        raise NotImplementedError


@register
class Zero(Controller):
    name = "zero"

    def act(self, env):
        z = torch.zeros((env.batch_size, self.space.num_bins, self.space.dim), dtype=env.dtype)
        return DecisionRules(z, z.clone())


@register
class Random(Controller):
    name = "random"

    def act(self, env):
        n = DecisionRules.raw_size(self.space)
        u = rng.uniform(env.seeds, rng.Stream.CONTROLLER, env.t, (n,), dtype=env.dtype)
        return DecisionRules.from_raw(2.0 * u - 1.0, self.space)


@register
class Oracle(Controller):
    name = "oracle"
    has_decision_rules = False

    def __init__(self, env):
        super().__init__(env)
        if env.space.dim != 2:
            raise PolicyError("the oracle controllers are written for 2-D spaces")
        if env.task.name not in _ORACLES:
            raise PolicyError(f"task {env.task.name!r} has no oracle: register one with "
                              f"@drake_mfc.env.controllers.oracle_for({env.task.name!r}) (docs/extending.md); "
                              f"tasks with an oracle: {', '.join(sorted(_ORACLES))}")
        self.part = _ORACLES[env.task.name](env)

    def reset(self, env):
        self.part.reset(env)

    def act(self, env):
        return Moves(self.part.act(env))


def oracle_for(task: str) -> Callable:
    def deco(cls):
        _ORACLES[task] = cls
        return cls
    return deco


class OraclePart:
    def __init__(self, env: SwarmEnv):
        self.space, self.task = env.space, env.task

    def reset(self, env: SwarmEnv) -> None:
        pass

    def act(self, env: SwarmEnv) -> torch.Tensor:
        raise NotImplementedError


def towards(positions: torch.Tensor, goals: torch.Tensor, u_max: float) -> torch.Tensor:
    """Straight moves at full speed towards ``goals``, stopping on them."""
    return project_disk(goals - positions, u_max)


def gaussian_quantisation(n: int, mean, variance: float) -> np.ndarray:
    """``n`` points representing N(mean, variance I) in 2-D: a sunflower spiral
    whose k-th point sits at the radial quantile (k + 1/2)/n of the Gaussian."""
    k = np.arange(n)
    r = np.sqrt(-2.0 * variance * np.log1p(-(k + 0.5) / n))
    a = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.asarray(mean, dtype=np.float64) + np.stack((r * np.cos(a), r * np.sin(a)), axis=1)


def mixture_quantisation(n: int, means, weights, variance: float) -> np.ndarray:
    """``n`` points for a Gaussian mixture: largest-remainder shares per component."""
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    share = np.floor(w * n).astype(int)
    for i in np.argsort(-(w * n - share))[: n - share.sum()]:
        share[i] += 1
    return np.concatenate([gaussian_quantisation(s, m, variance) for s, m in zip(share, means) if s > 0])


@oracle_for("aggregation")
class _Aggregation(OraclePart):
    def act(self, env):
        x = env.positions
        if env.t >= env.horizon - 1:
            return torch.zeros_like(x)
        return towards(x, x.mean(dim=1, keepdim=True).expand_as(x), self.space.u_max)


@oracle_for("formation")
class _Formation(OraclePart):
    def reset(self, env):
        q = self.space.clip(torch.from_numpy(mixture_quantisation(
            env.agents, self.task.means, self.task.weights, self.task.variance)).to(env.dtype))
        x = env.positions.cpu().numpy()
        self.goals = torch.stack([q[transport.assignment(x[b], q.numpy())] for b in range(env.batch_size)])

    def act(self, env):
        return towards(env.positions, self.goals, self.space.u_max)


@oracle_for("task_allocation")
class _TaskAllocation(OraclePart):
    def act(self, env):
        x = env.positions
        tasks = env.task_state["tasks"]
        active = tasks[..., 3] > 0                                         # [B, K]
        d = torch.cdist(x, tasks[..., :2])                                 # [B, N, K]
        d = d.masked_fill(~active[:, None, :], math.inf)
        nearest = d.argmin(dim=2)                                          # [B, N]
        goal = torch.gather(tasks[..., :2], 1, nearest[..., None].expand(-1, -1, 2))
        lo, hi = self.space.bounds(x)
        centre = ((lo + hi) / 2).expand_as(x)
        goal = torch.where(active.any(dim=1)[:, None, None], goal, centre)
        return towards(x, goal, self.space.u_max)


@oracle_for("moving_gaussian")
class _MovingGaussian(OraclePart):
    def reset(self, env):
        self.shape = torch.from_numpy(gaussian_quantisation(env.agents, (0.0, 0.0), self.task.variance)).to(env.dtype)
        self.perm: list[np.ndarray | None] = [None] * env.batch_size

    def act(self, env):
        x = env.positions
        q = self.space.clip(self.shape + self.task.center(env.t + 1, 2, env.dtype))
        goals = []
        for b in range(env.batch_size):
            p = self.perm[b]
            if p is None or float(torch.linalg.vector_norm(q[p] - x[b], dim=1).max()) > self.space.u_max:
                p = self.perm[b] = transport.assignment(x[b].numpy(), q.numpy())
            goals.append(q[p])
        return towards(x, torch.stack(goals), self.space.u_max)


# -- the action-class reference ---------------------------------------------
@register
class Rules(Controller):
    """Memoryless decision rules from the MFC observation (module docstring)."""

    name = "rules"

    def __init__(self, env, **params):
        """``params``: keyword constants of the task's rule (e.g. ``own_gain``,
        ``own_variance`` for task allocation; what benchmarks/investigations/rules_grid.py varies)."""
        super().__init__(env)
        if env.space.dim != 2:
            raise PolicyError("the rules controllers are written for 2-D spaces")
        self.task = env.task
        if env.task.name not in _RULES:
            raise PolicyError(f"task {env.task.name!r} has no rules controller: register one with "
                              f"@drake_mfc.env.controllers.rules_for({env.task.name!r}) (docs/extending.md), or "
                              f"train with --init none (--preset scratch); tasks with rules: "
                              f"{', '.join(sorted(_RULES))}")
        self.rule = functools.partial(_RULES[env.task.name], **params) if params else _RULES[env.task.name]

    def act(self, env):
        return self.rules_of(env.observation())

    def rules_of(self, obs: torch.Tensor) -> DecisionRules:
        """Decision rules for observations ``[B, obs_dim]`` (nothing else is used)."""
        sp = self.space
        means, variance = self.rule(self, obs.to(torch.float64))
        means = sp.project(means)
        if torch.is_tensor(variance):                 # per bin, [B, M, 1]
            return DecisionRules(means, variance.expand_as(means).contiguous())
        return DecisionRules(means, torch.full_like(means, variance))


def rules_for(task: str) -> Callable:
    def deco(fn):
        _RULES[task] = fn
        return fn
    return deco


@rules_for("aggregation")
def _aggregation_rules(ctl: Rules, obs: torch.Tensor, gain: float = 0.25):
    sp = ctl.space
    c = sp.bin_centers(obs.dtype)                                       # [M, 2]
    centroid = obs[:, :sp.num_bins] @ c                                 # [B, 2]
    return gain * (centroid[:, None, :] - c[None]), V_MIN


def _transport_targets(hist: np.ndarray, centres: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Barycentre ``[M, 2]`` of where each occupied bin sends its mass under the
    exact OT plan from ``hist`` (masses at ``centres``) to uniform ``targets``;
    empty bins get their own centre."""
    import ot

    out = centres.copy()
    nz = hist > 0
    a = hist[nz] / hist[nz].sum()
    b = np.full(len(targets), 1.0 / len(targets))
    plan = ot.emd(a, b, ot.dist(centres[nz], targets, metric="euclidean"))
    out[nz] = plan @ targets / plan.sum(1, keepdims=True)
    return out


def _transport_rules(ctl: Rules, obs, targets_of, gain: float):
    sp = ctl.space
    c = sp.bin_centers(torch.float64).numpy()
    h = obs[:, :sp.num_bins].numpy()
    means = np.empty((obs.shape[0], sp.num_bins, 2))
    for b in range(obs.shape[0]):
        q, v = targets_of(obs[b])
        q = np.clip(q, sp.low, sp.high)
        means[b] = v + gain * (_transport_targets(h[b], c, q) - c - v)
    return torch.from_numpy(means)


RULE_TARGET_POINTS = 200


@functools.lru_cache(maxsize=16)
def _target_points(task) -> np.ndarray:
    """The rules' quantisation of a task's target (formation: mu*; moving
    Gaussian: its shape at the origin), computed once per task."""
    if task.name == "formation":
        return mixture_quantisation(RULE_TARGET_POINTS, task.means, task.weights, task.variance)
    return gaussian_quantisation(RULE_TARGET_POINTS, (0.0, 0.0), task.variance)


@rules_for("formation")
def _formation_rules(ctl: Rules, obs, gain: float = 0.3, variance: float = 0.015):
    q = _target_points(ctl.task)
    return _transport_rules(ctl, obs, lambda o: (q, np.zeros(2)), gain), variance


@rules_for("moving_gaussian")
def _moving_gaussian_rules(ctl: Rules, obs, gain: float = 0.2, variance: float = 0.005):
    t, M = ctl.task, ctl.space.num_bins
    shape = _target_points(t)
    step = 2.0 * math.pi / t.period

    def targets(o):
        a = math.atan2(float(o[M + 1]), float(o[M]))                    # phase 2 pi t / period
        now = t.radius * np.array([math.cos(a), math.sin(a)])
        nxt = t.radius * np.array([math.cos(a + step), math.sin(a + step)])
        return shape + nxt, nxt - now

    return _transport_rules(ctl, obs, targets, gain), variance


@rules_for("task_allocation")
def _task_allocation_rules(ctl: Rules, obs, own_gain: float = 0.4, own_variance: float | None = None,
                           other_variance: float | None = None):
    """Variances (None: the defaults): the task's own bin ``own_variance``, the
    others ``other_variance``; 0.007 / V_MIN with slots, 0.01 / 0.01 at bin resolution."""
    slots = ctl.task.observe_slots
    own_variance = (0.007 if slots else 0.01) if own_variance is None else own_variance
    other_variance = (V_MIN if slots else 0.01) if other_variance is None else other_variance
    sp, M = ctl.space, ctl.space.num_bins
    c = sp.bin_centers(obs.dtype)                                       # [M, 2]
    places, active = ctl.task.observed_tasks(obs[:, M:], sp)           # [B, K, 2], [B, K]
    d = torch.cdist(c.expand(obs.shape[0], M, 2), places).masked_fill(~active[:, None, :], math.inf)
    nearest = d.argmin(2)                                               # [B, M]
    goal = torch.gather(places, 1, nearest[..., None].expand(-1, -1, 2))
    own = sp.bin_index(goal) == torch.arange(M)                         # [B, M]: the task lies in the bin
    gain = torch.where(own, own_gain, 1.0)[..., None] * active.any(1)[:, None, None]
    variance = torch.where(own & active.any(1)[:, None], own_variance, other_variance)[..., None]
    return gain * (goal - c[None]), variance

_OraclePart = OraclePart          # the name before it was public
