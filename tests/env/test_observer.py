"""The mean-field observer (drake_mfc/env/observer.py): what a closed-loop policy
decides from at a small N, and the swarm sizes training draws from."""
import math

import pytest
import torch

from drake_mfc.core.errors import ConfigError, PolicyError
from drake_mfc.core.rules import DecisionRules
from drake_mfc.env.controllers import Controller, make_controller
from drake_mfc.env.evaluate import evaluate
from drake_mfc.env.observer import MeanFieldObserver, observer_gain
from drake_mfc.env.resolve import open_loop_rules, resolve_controller
from drake_mfc.env.swarm import SwarmEnv, flying_histogram
from drake_mfc.scenario import Scenario


def test_the_gain_weighs_the_drones_against_the_prior_agents():
    assert observer_gain(10, 30) == pytest.approx(0.25)
    assert observer_gain(300, 0) == 1.0 and observer_gain(5, math.inf) == 0.0 and observer_gain(0, 10) == 0.0
    for bad in (-1, float("nan")):
        with pytest.raises(ValueError, match="prior_agents"):
            observer_gain(5, bad)


class Spy(Controller):
    """The rules controller, remembering every observation it decided from."""

    name = "spy"

    def __init__(self, env):
        super().__init__(env)
        self.rules, self.seen = make_controller("rules", env), []

    def reset(self, env):
        self.seen = []

    def act(self, env):
        o = env.observation()
        self.seen.append(o.clone())
        return self.rules.rules_of(o)


def _run(s, ctl_factory, seeds=(0, 1)):
    env = SwarmEnv(s)
    ctl = ctl_factory(env)
    env.reset(list(seeds))
    ctl.reset(env)
    got = []
    while env.t < env.horizon:
        r = ctl.act(env)
        got.append(r)
        env.step(r)
    return ctl, got


def test_infinite_prior_agents_are_the_open_loop_exactly(small):
    """The prediction alone is the open loop's own rollout: the same seed, particles, moves and noise."""
    s = small("aggregation", agents=8, steps=6, policy="rules", open_loop_agents=500)
    s = s.replace(noise=s.noise.__class__(std=(0.02, 0.02)))
    want = open_loop_rules(s, "rules")
    _, got = _run(s, lambda env: MeanFieldObserver(env, make_controller("rules", env), math.inf))
    for t, (w, g) in enumerate(zip(want, got)):
        assert torch.equal(w.means.expand_as(g.means), g.means), t
        assert torch.equal(w.variances.expand_as(g.variances), g.variances), t
    # and so is the return: evaluate with prior_agents .inf against evaluate --open-loop
    a = evaluate(s.replace(prior_agents=math.inf), episodes=3, progress=False).returns
    b = evaluate(s.replace(control="open_loop"), episodes=3, progress=False).returns
    assert (a == b).all()
    # the open loop's own rollout never runs through the observer, whatever prior_agents says
    c = evaluate(s.replace(control="open_loop", prior_agents=50.0), episodes=3, progress=False).returns
    assert (c == b).all()


def test_zero_prior_agents_are_the_plain_closed_loop(small):
    s = small("aggregation", agents=8, steps=4, policy="rules")
    assert type(resolve_controller("rules", SwarmEnv(s.replace(prior_agents=0.0)))).__name__ == "Rules"
    a = evaluate(s.replace(prior_agents=0.0), episodes=2, progress=False).returns
    b = evaluate(s, episodes=2, progress=False).returns
    assert (a == b).all()


def test_the_estimate_is_the_mixture_of_prediction_and_measurement(small):
    """At epoch 0 the prediction is the rollout's uniform cloud; the estimate moves k of the way to the
    drones' histogram, each drone counted equally, and it changes nothing the swarm draws."""
    s = small("aggregation", agents=4, steps=3, policy="rules", open_loop_agents=2000)
    env = SwarmEnv(s)
    env.reset([7])
    spy_env = SwarmEnv(s)
    obs = MeanFieldObserver(spy_env, Spy(spy_env), 12.0)          # k = 4 / 16 = 1/4: 500 of 2000 particles
    obs.reset(env)
    before = s.space.histogram(obs.particles.clone())
    obs.act(env)
    seen = obs.inner.seen[0][:, :s.space.num_bins]
    measured = env.histogram()
    k = 0.25
    # the replaced block is 500 particles of an exchangeable cloud: the rest is 3/4 of the prediction
    # up to sampling (sd of a bin ~ sqrt(0.75 * 0.03 / 1500) < 0.004)
    assert torch.allclose(seen, (1 - k) * before + k * measured, atol=0.02)
    # a wrong k (no correction, or all of it) is far from that
    assert not torch.allclose(seen, before, atol=0.02) and not torch.allclose(seen, measured, atol=0.02)


def test_every_drone_gets_an_equal_share_of_the_replaced_particles(small):
    s = small("aggregation", agents=4, steps=2, policy="rules", open_loop_agents=1000)
    env = SwarmEnv(s)
    env.reset([3])
    obs = MeanFieldObserver(env, make_controller("rules", env), 4.0)       # k = 1/2: 500 particles
    obs.reset(env)
    obs._correct(env)
    counts = [int((obs.particles[0] == xi).all(1).sum()) for xi in env.positions[0]]
    assert counts == [125, 125, 125, 125]


def test_a_drone_that_has_left_is_out_of_the_histogram_and_the_estimate(small):
    s = small("aggregation", agents=4, steps=2, policy="rules", open_loop_agents=1000)
    env = SwarmEnv(s)
    env.reset([3])
    x = env.positions.clone()
    flying = torch.tensor([[True, True, False, True]])
    env.set_state(env.seeds, 0, x, {}, flying=flying)
    h = env.histogram()
    want = s.space.histogram(x[:, [0, 1, 3]])
    assert torch.allclose(h, want) and env.flying_count().tolist() == [3]
    assert torch.allclose(flying_histogram(env.bins, flying, s.space.num_bins), want)
    obs = MeanFieldObserver(env, make_controller("rules", env), 3.0)       # 3 flying: k = 1/2
    obs.reset(env)
    obs._correct(env)
    counts = [int((obs.particles[0] == xi).all(1).sum()) for xi in x[0]]
    assert counts[2] == 0 and sorted(counts[:2] + counts[3:]) == [166, 167, 167]


def test_the_observer_steps_one_epoch_at_a_time(small):
    s = small("aggregation", agents=4, steps=4, policy="rules", open_loop_agents=200)
    env = SwarmEnv(s)
    env.reset([0])
    obs = MeanFieldObserver(env, make_controller("rules", env), 10.0)
    obs.reset(env)
    env.step(obs.act(env))
    env.step(make_controller("rules", env).act(env))              # an epoch the observer did not see
    with pytest.raises(PolicyError, match="epoch 1 and asked for epoch 2"):
        obs.act(env)


def test_prior_agents_come_from_the_scenario_else_the_policy_header(small, tmp_path):
    s = small("aggregation", agents=6, steps=2, policy="rules")
    env = SwarmEnv(s.replace(prior_agents=20.0))
    ctl = resolve_controller("rules", env)
    assert isinstance(ctl, MeanFieldObserver) and ctl.prior_agents == 20.0
    assert not isinstance(resolve_controller("rules", env, observe=False), MeanFieldObserver)
    with pytest.raises(PolicyError, match="per-agent moves"):
        resolve_controller("oracle", SwarmEnv(s.replace(prior_agents=5.0)))
    assert type(resolve_controller("oracle", SwarmEnv(s.replace(prior_agents=0.0)))).__name__ == "Oracle"


def test_a_policy_header_sets_the_prior_agents(small, tmp_path):
    from drake_mfc.learn.policy import load_policy, save_policy

    s = Scenario.load("aggregation").replace(agents=6, steps=2)
    src = load_policy(_shipped("aggregation"))
    out = tmp_path / "p.safetensors"
    save_policy(out, src.net, {**src.header, "prior_agents": 40.0})
    ctl = resolve_controller(str(out), SwarmEnv(s))
    assert isinstance(ctl, MeanFieldObserver) and ctl.prior_agents == 40.0
    # the scenario's own value wins, 0 included
    assert not isinstance(resolve_controller(str(out), SwarmEnv(s.replace(prior_agents=0.0))), MeanFieldObserver)


def _shipped(task):
    from drake_mfc.common.shipped import policy_path

    return policy_path(f"policies/{task}")


@pytest.mark.parametrize("bad", [-1, "many", True, float("nan")])
def test_a_bad_prior_agents_is_refused_naming_the_key(small, bad):
    with pytest.raises(ConfigError, match="prior_agents"):
        Scenario.from_dict({"task": "aggregation", "prior_agents": bad})


def test_prior_agents_read_and_written_with_the_scenario():
    s = Scenario.from_dict({"task": "aggregation", "prior_agents": 30})
    assert s.prior_agents == 30.0 and Scenario.from_dict(s.to_dict()).prior_agents == 30.0
    assert "prior_agents" not in Scenario.from_dict({"task": "aggregation"}).to_dict()
    assert Scenario.from_dict({"task": "aggregation", "prior_agents": float("inf")}).prior_agents == math.inf
