"""Which controller a policy name means (a built-in controller, a policy file
or a shipped policy), and the decentralised open-loop controller made from a
policy's decision rules. Below evaluation, the mean-field limit and the Drake
diagram, which all resolve policies through it."""
from __future__ import annotations

import sys

from .controllers import Controller, controller_names, make_controller
from .swarm import SwarmEnv
from ..core.errors import PolicyError
from ..core.rules import DecisionRules
from ..scenario import Scenario
from ..common.shipped import policy_path, shipped_policies


class OpenLoop(Controller):
    """Decentralised open-loop control: the decision rules h_0, h_1, ... fixed
    beforehand; every agent draws from h_t at its own position only."""

    name = "open_loop"

    def __init__(self, env: SwarmEnv, rules: list[DecisionRules]):
        super().__init__(env)
        self.rules = rules

    def act(self, env):
        return self.rules[env.t]


def resolve_controller(policy: str, env: SwarmEnv, observe: bool = True) -> Controller:
    """A built-in controller by name, a trained policy file (checked to fit the
    scenario), or a controller of the user's own code: ``module:Class`` or
    ``path/to/file.py:Class``, a :class:`Controller` subclass made with ``Class(env)``.

    With ``observe``, a controller with decision rules decides from the mean-field
    observer's estimate where the prior agents N0 (:func:`.observer.prior_agents_of`) are > 0
    (:class:`~drake_mfc.env.observer.MeanFieldObserver`)."""
    from .observer import observed

    ctl = _resolve(policy, env)
    return observed(env, ctl) if observe else ctl


def _resolve(policy: str, env: SwarmEnv) -> Controller:
    if policy in controller_names():
        return make_controller(policy, env)
    p = policy_path(policy)
    if p is None and ":" in policy:
        return user_controller(policy, env)
    if p is None:
        raise PolicyError(f"policy {policy!r} is neither a built-in controller "
                          f"({', '.join(controller_names())}), an existing file, nor a shipped policy "
                          f"(policies/<task>: {', '.join(shipped_policies()) or 'none'})")
    from ..learn.policy import LearnedPolicy, load_policy

    pol = load_policy(p)
    pol.check_fits(env)                 # a policy for another task is refused before any notice that it "runs"
    trained_n = pol.header.get("agents")
    if pol.mode == "marl" and trained_n is not None and int(trained_n) != env.agents and not _NOTICED.get(str(p)):
        _NOTICED[str(p)] = True
        print(f"notice: MARL policy {policy} was trained with N = {trained_n} agents; it runs here with "
              f"N = {env.agents} (one per-agent network, so it applies, but it learned another swarm)",
              file=sys.stderr)
    changed = pol.task_params_differ(env)
    if changed and not _NOTICED.get((str(p), tuple(changed))):
        _NOTICED[(str(p), tuple(changed))] = True
        print(f"notice: policy {policy} was trained with other task parameters than "
              f"{env.scenario.name or env.scenario.task} has ({'; '.join(changed)}); it runs, but on a task "
              "it did not learn (train one on this scenario for a fair result)", file=sys.stderr)
    return LearnedPolicy(env, pol)


#: notices already given in this process (policy path, or (path, changes))
_NOTICED: dict[str | tuple[str, tuple[str, ...]], bool] = {}


def open_loop_rules(scenario: Scenario, policy: str) -> list[DecisionRules]:
    """Roll the policy out once on a large swarm (``scenario.open_loop_agents``,
    no avoidance, seed ``-(seed + 1)`` so it shares no numbers with the
    evaluated episodes) and record its decision rules h_0 .. h_{T-1}. Without the observer: at
    N = ``open_loop_agents`` its estimate would be this rollout itself (the same particles)."""
    env = SwarmEnv(scenario, agents=scenario.open_loop_agents, avoidance=False)
    ctl = resolve_controller(policy, env, observe=False)
    if not ctl.has_decision_rules:
        raise PolicyError(f"controller {policy!r} acts with per-agent moves and has no decision rules, "
                          "so it cannot run open loop; use a policy or the zero/random controllers")
    env.reset([-(scenario.seed + 1)])
    ctl.reset(env)
    rules = []
    for _ in range(env.horizon):
        r = ctl.act(env)
        rules.append(DecisionRules(r.means.clone(), r.variances.clone()))
        env.step(r, need_reward=False)
    return rules


def user_controller(spec: str, env: SwarmEnv) -> Controller:
    """``module:Class`` / ``file.py:Class``: the user's Controller subclass, made for ``env``."""
    from ..core.tasks import load_object

    try:
        cls = load_object(spec, "policy")
    except Exception as e:                        # a ConfigError naming the spec; policies raise PolicyError
        raise PolicyError(str(e)) from None
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise PolicyError(f"policy {spec!r} is {cls!r}, not a subclass of drake_mfc.env.controllers.Controller")
    ctl = cls(env)
    ctl.name = ctl.name or spec
    return ctl
