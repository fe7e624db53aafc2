"""The mean-field observer: what a closed-loop policy observes of a small swarm
(docs/model.md, "Closed loop at a small N").

A policy trained for the mean-field limit reads the histogram of mu_t. The
histogram of N drones is that of N samples: at N = 5 every bin holds 0, 1/5,
2/5, ... and the policy, which never saw such a histogram, decides worse from
it than the open loop does from the mean-field prediction (the decision rules
of one large-swarm rollout). The observer gives the policy the best of both::

    mu_hat_t = (1 - k) Phi(mu_hat_{t-1}, h_{t-1}) + k mu^N_t,   k = N / (N + N0)

a mixture of the mean-field prediction (the last estimate carried one epoch
by the rules the policy chose: what the open loop assumes) and the swarm's
empirical measure (what it sees). ``N0``, the *prior agents*, is the weight
of the prediction counted in agents: the histogram of N agents has per-bin
variance ~ mu_b / N, so the measurement weighs N against the prediction's N0.
N0 = 0 is the plain closed loop (the histogram as measured); N0 -> infinity
is the open loop exactly (the same rollout, the same rules). Between, the
estimate follows the swarm where it leaves the prediction (a drone that
lands, a gust, a drift: each epoch moves the estimate k of the way to what is
measured), so feedback keeps what it is for.

**[choice]** The estimate is a cloud of P = ``open_loop_agents`` particles,
the open loop's own rollout (seed ``-(seed + 1)``, no avoidance, the model's
noise). Each epoch, round(k P) of them (a block that rotates through the
indices, so every particle is refreshed in turn and the choice is independent
of where they are) are put on the drones' positions, each drone taking an
equal share; the histogram of the cloud is then exactly the mixture above (to
one particle in P), the policy decides from it, and the cloud is carried to
the next epoch by the same rules, each particle drawing its own move (stream
MOVE of the rollout's seed) as the open loop's rollout does. No random number
of the observer is drawn from the episode's streams, so the swarm draws
exactly what it draws without it.
"""
from __future__ import annotations

import math

import torch

from ..core import dynamics
from ..core.errors import PolicyError
from ..core.rules import DecisionRules, draw_moves
from ..scenario import Scenario
from .controllers import Controller
from .swarm import SwarmEnv


def observer_gain(agents: int, prior_agents: float) -> float:
    """``k = N / (N + N0)``: the measurement's weight (1 for N0 = 0; 0 for no agents)."""
    if not prior_agents >= 0:                                   # negative or NaN
        raise ValueError(f"prior_agents must be >= 0 (or inf), got {prior_agents!r}")
    if agents <= 0 or prior_agents == math.inf:
        return 0.0
    return agents / (agents + prior_agents)


class MeanFieldObserver(Controller):
    """``inner`` (a controller with decision rules) deciding from the observer's
    estimate ``mu_hat_t`` in place of the measured histogram (module docstring).
    ``prior_agents`` is N0; the gain uses the agents the swarm has
    (:attr:`SwarmEnv.flying` where some have left)."""

    def __init__(self, env: SwarmEnv, inner: Controller, prior_agents: float):
        super().__init__(env)
        if not inner.has_decision_rules:
            raise PolicyError(f"controller {inner.name!r} acts with per-agent moves: the mean-field observer "
                              "needs decision rules (prior_agents applies to MFC policies and rule controllers)")
        observer_gain(1, prior_agents)                      # refuses a bad N0 here, not at the first epoch
        self.inner, self.prior_agents = inner, float(prior_agents)
        self.name = inner.name
        self.particles_count = int(env.scenario.open_loop_agents)
        self.particles: torch.Tensor | None = None          # [B, P, D]
        self._seeds: torch.Tensor | None = None
        self._t = -1

    def reset(self, env: SwarmEnv) -> None:
        self.inner.reset(env)
        s = env.scenario
        seeds = torch.full((env.batch_size,), -(s.seed + 1), dtype=torch.int64)
        x0 = dynamics.initial_positions(seeds[:1], self.particles_count, self.space, None, env.dtype)
        self.particles = x0.expand(env.batch_size, -1, -1).clone()
        self._seeds, self._t = seeds, 0

    def gain(self, env: SwarmEnv) -> torch.Tensor:
        """``k`` of every swarm of the batch ``[B]``."""
        n = env.flying_count()
        return torch.tensor([observer_gain(int(c), self.prior_agents) for c in n.tolist()], dtype=torch.float64)

    def _correct(self, env: SwarmEnv) -> None:
        """Put round(k P) particles of each swarm on its drones' positions (equal shares)."""
        P, t = self.particles_count, env.t
        x, flying = env.positions, env.flying
        for b, k in enumerate(self.gain(env).tolist()):
            n_rep = int(round(k * P))
            if n_rep == 0:
                continue
            idx = torch.nonzero(flying[b]).flatten() if flying is not None else torch.arange(env.agents)
            if idx.numel() == 0:
                continue
            j = (t * n_rep + torch.arange(n_rep)) % P                        # the rotating block
            who = idx[(t * n_rep + torch.arange(n_rep)) % idx.numel()]       # every drone an equal share
            self.particles[b, j] = x[b, who].to(self.particles.dtype)

    def act(self, env: SwarmEnv):
        if self.particles is None or env.t == 0 and self._t != 0:
            self.reset(env)
        if env.t != self._t:
            raise PolicyError(f"the mean-field observer was stepped at epoch {self._t} and asked for epoch {env.t}: "
                              "it carries its estimate one epoch at a time (call reset() for a new episode)")
        self._correct(env)
        estimate = self.space.histogram(self.particles)
        env.observed_histogram = estimate.to(env.dtype)
        try:
            rules = self.inner.act(env)
        finally:
            env.observed_histogram = None
        if not isinstance(rules, DecisionRules):
            raise PolicyError(f"controller {self.inner.name!r} returned {type(rules).__name__}, not DecisionRules")
        u = draw_moves(rules, self.particles, self._seeds, env.t, self.space)
        self.particles = dynamics.targets(self.particles, u, self._seeds, env.t, self.space,
                                          env.scenario.noise.std)
        self._t = env.t + 1
        return rules


def prior_agents_of(scenario: Scenario, ctl: Controller) -> float:
    """The observer's N0 for ``ctl`` on ``scenario``: the scenario's ``prior_agents`` where
    set, else a learned MFC policy's header ``prior_agents`` (0 where it has none: the
    histogram as measured; built-in and user controllers likewise)."""
    if scenario.prior_agents is not None:
        if scenario.prior_agents > 0 and not ctl.has_decision_rules:
            raise PolicyError(f"prior_agents {scenario.prior_agents:g}: controller {ctl.name!r} acts with per-agent "
                              "moves, which the mean-field observer cannot carry (it needs decision rules); "
                              "give prior_agents 0 or a policy with decision rules")
        return scenario.prior_agents
    header = getattr(getattr(ctl, "policy", None), "header", None) or {}
    if not ctl.has_decision_rules:
        return 0.0
    return float(header.get("prior_agents", 0.0) or 0.0)


def observed(env: SwarmEnv, ctl: Controller) -> Controller:
    """``ctl`` deciding through the observer where its prior agents (:func:`prior_agents_of`) are > 0."""
    n0 = prior_agents_of(env.scenario, ctl)
    return MeanFieldObserver(env, ctl, n0) if n0 > 0 else ctl
