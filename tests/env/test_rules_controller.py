"""The ``rules`` controller (the action-class reference), the task-slot
observation, behaviour cloning and the shipped policies."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from drake_mfc.env.controllers import make_controller
from drake_mfc.env.swarm import SwarmEnv
from drake_mfc.env.evaluate import evaluate
from drake_mfc.core.rules import V_MIN, V_SCALE, DecisionRules
from drake_mfc.scenario import Scenario

SCENARIOS = ("aggregation", "formation", "moving_gaussian", "task_allocation", "task_allocation_slots")


def _valid(rules: DecisionRules, env: SwarmEnv) -> None:
    sp = env.space
    assert isinstance(rules, DecisionRules)
    assert rules.means.shape == rules.variances.shape == (env.batch_size, sp.num_bins, sp.dim)
    assert torch.isfinite(rules.means).all() and torch.isfinite(rules.variances).all()
    assert (torch.linalg.vector_norm(rules.means, dim=-1) <= sp.u_max * (1 + 1e-12)).all()
    assert (rules.variances >= V_MIN).all() and (rules.variances <= 2 * V_SCALE).all()
    # inside the policy's action class: the raw vector of a policy gives exactly these rules
    back = DecisionRules.from_raw(rules.to_raw(sp), sp)
    assert torch.allclose(back.means, rules.means, atol=1e-12)
    assert torch.allclose(back.variances, rules.variances, atol=1e-12)


@pytest.mark.parametrize("name", SCENARIOS)
def test_rules_emit_valid_decision_rules_from_the_observation_only(name):
    s = Scenario.load(f"diagrams/{name}.yaml").replace(agents=60)
    env = SwarmEnv(s)
    ctl = make_controller("rules", env)
    assert ctl.has_decision_rules
    env.reset([3, 4])
    ctl.reset(env)
    for t in range(12):
        r = ctl.act(env)
        _valid(r, env)
        if t == 6:
            # agents moved inside their own bins (same histogram, same task state):
            # the rules cannot change, they see only the observation
            before = env.observation().clone()
            keep = env.positions.clone()
            sp = env.space
            w = torch.tensor(sp.widths, dtype=keep.dtype)
            lo = torch.tensor(sp.low, dtype=keep.dtype)
            cell = torch.floor((keep - lo) / w).clamp(0, sp.bins - 1)
            env.set_state(env.seeds, env.t, lo + (cell + 0.5) * w, env.task_state)
            assert torch.equal(env.observation(), before)
            r2 = ctl.act(env)
            assert torch.equal(r2.means, r.means) and torch.equal(r2.variances, r.variances)
            env.set_state(env.seeds, env.t, keep, env.task_state)
        env.step(r, need_reward=False)


@pytest.mark.parametrize("name", ("aggregation", "formation", "moving_gaussian"))
def test_rules_run_open_loop_like_a_policy(name):
    s = Scenario.load(f"diagrams/{name}.yaml").replace(agents=50, open_loop_agents=500, steps=8, policy="rules")
    res = evaluate(s.with_options(open_loop=True), episodes=2, progress=False)
    assert np.isfinite(res.returns).all()
    closed = evaluate(s, episodes=2, progress=False)
    assert np.isfinite(closed.returns).all()


def test_rules_beat_zero_and_stay_below_the_oracle():
    """Short check of the reference itself (measured scores at N = 300, 100
    episodes: RESULTS.md)."""
    for name in ("aggregation", "task_allocation"):
        s = Scenario.load(f"diagrams/{name}.yaml").replace(agents=100, steps=40 if name == "task_allocation" else None)
        j = {p: evaluate(s.replace(policy=p), episodes=4, progress=False).returns.mean()
             for p in ("zero", "rules", "oracle")}
        assert j["zero"] < j["rules"] < j["oracle"] + 1e-9, (name, j)


def test_slots_observation_layout_and_values():
    s = Scenario.load("diagrams/task_allocation_slots.yaml")
    plain = Scenario.load("diagrams/task_allocation.yaml")
    env, env0 = SwarmEnv(s.replace(agents=4)), SwarmEnv(plain.replace(agents=4))
    sp = s.space
    assert env.obs_dim == sp.num_bins * 2 + 5 * 4 == 92 and env0.obs_dim == 72
    tasks = torch.zeros((1, 5, 4), dtype=torch.float64)
    tasks[0, 0] = torch.tensor([1.5, -0.5, 10.0, 1.0])        # new task
    tasks[0, 2] = torch.tensor([-1.9, 1.9, 2.5, 1.0])         # a quarter left
    x = torch.tensor([[[0.1, 0.1], [0.2, 0.2], [-1.0, -1.0], [1.9, 1.9]]], dtype=torch.float64)
    for e in (env, env0):
        e.set_state([0], 5, x, {"tasks": tasks.clone()})
    o, o0 = env.observation()[0], env0.observation()[0]
    M = sp.num_bins
    assert torch.equal(o[:2 * M], o0)                          # histograms first, as in the paper's task
    assert math.isclose(float(o[:M].sum()), 1.0)
    hist = o[M:2 * M]
    assert math.isclose(float(hist[sp.bin_index(tasks[0, 0, :2]).item()]), 10.0 / 50.0)
    assert math.isclose(float(hist[sp.bin_index(tasks[0, 2, :2]).item()]), 2.5 / 50.0)
    slots = o[2 * M:].reshape(5, 4)
    assert torch.equal(slots[0], torch.tensor([1.5, -0.5, 1.0, 1.0], dtype=torch.float64))
    assert torch.equal(slots[2], torch.tensor([-1.9, 1.9, 0.25, 1.0], dtype=torch.float64))
    assert torch.equal(slots[1], torch.zeros(4, dtype=torch.float64))
    assert torch.equal(slots[3:], torch.zeros((2, 4), dtype=torch.float64))
    # what the rules controller reads back from each observation
    places, active = s.task_obj.observed_tasks(o[None, M:], sp)
    assert active[0].tolist() == [True, False, True, False, False]
    assert torch.equal(places[0, 0], tasks[0, 0, :2]) and torch.equal(places[0, 2], tasks[0, 2, :2])
    places0, active0 = plain.task_obj.observed_tasks(o0[None, M:], sp)
    assert active0[0].sum() == 2
    centres = sp.bin_centers(torch.float64)
    assert torch.equal(places0[0, active0[0]], centres[(hist > 0)])


def test_task_allocation_rules_on_a_hand_built_observation():
    """Every bin heads for its nearest task at full speed; the bin that holds
    the task moves 0.4 of the way from its centre to it (with slots; at bin
    resolution the task is that centre, so the bin stays); variances: 0.01 at
    bin resolution, with slots 0.007 on the task's bin and the floor elsewhere."""
    for name, variance in (("task_allocation_slots", V_MIN), ("task_allocation", 0.01)):
        s = Scenario.load(f"diagrams/{name}.yaml")
        env = SwarmEnv(s.replace(agents=2))
        sp = env.space
        tasks = torch.zeros((1, 5, 4), dtype=torch.float64)
        tasks[0, 1] = torch.tensor([1.5, -0.5, 10.0, 1.0])
        env.set_state([0], 5, torch.tensor([[[0.0, 0.0], [1.0, 1.0]]], dtype=torch.float64),
                      {"tasks": tasks})
        r = make_controller("rules", env).act(env)
        c = sp.bin_centers(torch.float64)
        k = sp.bin_index(tasks[0, 1, :2]).item()
        p = tasks[0, 1, :2] if s.task_obj.observe_slots else c[k]
        assert torch.allclose(r.means[0, k], 0.4 * (p - c[k]), atol=1e-12)
        far = [j for j in range(sp.num_bins) if j != k and float(torch.linalg.vector_norm(p - c[j])) > sp.u_max]
        assert far and torch.allclose(torch.linalg.vector_norm(r.means[0, far], dim=-1),
                                      torch.full((len(far),), sp.u_max, dtype=torch.float64))
        d = (p - c[far]) / torch.linalg.vector_norm(p - c[far], dim=-1, keepdim=True)
        assert torch.allclose(r.means[0, far], sp.u_max * d, atol=1e-12)
        want = torch.full_like(r.variances, variance)
        if s.task_obj.observe_slots:
            want[0, k] = 0.007
        assert torch.equal(r.variances, want)


def test_slots_option_is_validated_and_gym_bounds_cover_positions():
    from drake_mfc.core.errors import ConfigError
    from drake_mfc.env.gym import MFCEnv

    with pytest.raises(ConfigError, match="observe_slots"):
        Scenario.from_dict({"task": "task_allocation", "task_params": {"observe_slots": "yes"}})
    g = MFCEnv(scenario="diagrams/task_allocation_slots.yaml", agents=20)
    assert g.observation_space.shape == (92,)
    assert g.observation_space.low.min() <= -2.0 and g.observation_space.high.max() >= 2.0
    obs, _ = g.reset(seed=0)
    assert g.observation_space.contains(obs)


@pytest.mark.long(18)
@pytest.mark.parametrize("occupied_only", [False, True])
def test_behaviour_cloning_reproduces_the_rules(tmp_path, occupied_only):
    """--init rules: the cloned policy's decision rules are close to the rules
    controller's on fresh states where the agents are (also when the regression
    counts only occupied bins), the variance floor stays on the floor, and the
    cloning steps count in the run's steps."""
    from drake_mfc.learn import PPOConfig, train
    from drake_mfc.learn.policy import load_policy
    from drake_mfc.learn.run import read_progress

    s = Scenario.load("diagrams/aggregation.yaml").replace(agents=50, steps=20)
    cfg = PPOConfig(lr=3e-4, steps=8000, train_batch=1000, minibatch=250, init="rules", init_episodes=400,
                    num_envs=20, checkpoint_every=0, init_occupied_only=occupied_only)
    train(s, cfg, tmp_path / "run", progress=False)
    rows = read_progress(tmp_path / "run" / "progress.csv")
    assert rows[0]["iteration"] == 0 and rows[0]["steps"] == 400 * 20
    assert len(rows) == 1                            # the cloning covered every step
    env = SwarmEnv(s)
    pol = load_policy(tmp_path / "run" / "policy.safetensors").controller(env)
    ref = make_controller("rules", env)
    env.reset([11, 12, 13])
    err = []
    for _ in range(10):
        a, b = pol.act(env), ref.act(env)
        h = env.histogram()                        # the error where the agents are
        err.append(float((h[..., None] * (a.means - b.means).abs()).sum(1).max()))
        occupied = (h > 0)[..., None].expand_as(a.variances)
        assert torch.equal(a.variances[occupied], torch.full_like(a.variances[occupied], V_MIN))
        env.step(b, need_reward=False)
    assert max(err) < 0.02, err                    # u_max is 0.2


@pytest.mark.long(32)
def test_bc_term_holds_ppo_near_the_rules():
    """--bc-coeff: the same PPO batches from the same initialisation end closer
    to the rules controller with the behaviour-cloning term than without it."""
    from drake_mfc.learn import PPOConfig
    from drake_mfc.learn.networks import DTYPE
    from drake_mfc.learn.ppo import Trainer

    s = Scenario.load("diagrams/aggregation.yaml").replace(agents=50, steps=20)
    dist = {}
    for bc in (0.0, 10.0):
        cfg = PPOConfig(lr=1e-3, steps=4000, train_batch=1000, minibatch=250, num_envs=10, bc_coeff=bc,
                        checkpoint_every=0)
        tr = Trainer(s, cfg)
        for _ in range(4):
            tr.train_batch()
        env = SwarmEnv(s)
        env.reset(list(range(100, 110)))
        obs = env.observation()
        with torch.no_grad():
            mean = tr.policy(obs.to(DTYPE))[0].to(torch.float64)
        lab = tr._clone_labels(make_controller("rules", env).rules_of(obs))
        dist[bc] = float(((mean.clamp(-1, 1) - lab) ** 2).mean())
    assert dist[10.0] < 0.5 * dist[0.0], dist


def test_init_rules_is_refused_in_marl():
    from drake_mfc.core.errors import ConfigError
    from drake_mfc.learn import PPOConfig

    with pytest.raises(ConfigError, match="init"):
        PPOConfig(mode="marl", init="rules")
    with pytest.raises(ConfigError, match="init"):
        PPOConfig(init="clone")
    with pytest.raises(ConfigError, match="bc_coeff"):
        PPOConfig(mode="marl", bc_coeff=0.5)
    with pytest.raises(ConfigError, match="bc_coeff"):
        PPOConfig(bc_coeff=-1.0)


@pytest.mark.long
@pytest.mark.parametrize("name", SCENARIOS)
def test_shipped_policies_load_and_beat_zero(name):
    import drake_mfc

    s = Scenario.load(f"diagrams/{name}.yaml").replace(agents=100)
    s = s.replace(steps=min(s.horizon, 40))
    pol = drake_mfc.load_policy(f"policies/{name}")

    assert not any("checkpoint" in q.name for q in Path(pol.path).parent.iterdir())   # no checkpoint shipped
    j = {p: evaluate(s.replace(policy=p), episodes=3, progress=False).returns.mean()
         for p in ("zero", pol.path)}
    assert j[pol.path] > j["zero"], j


def test_rules_constants_can_be_varied_and_evaluated():
    """Rules(env, **params) passes the rule's constants (benchmarks/investigations/rules_grid.py);
    evaluate(controller=...) runs such a controller, and with no params it is
    exactly --policy rules."""
    from drake_mfc.env.controllers import Rules

    s = Scenario.load("diagrams/task_allocation_slots.yaml").replace(agents=2)
    env = SwarmEnv(s)
    tasks = torch.zeros((1, 5, 4), dtype=torch.float64)
    tasks[0, 1] = torch.tensor([1.5, -0.5, 10.0, 1.0])
    env.set_state([0], 5, torch.tensor([[[0.0, 0.0], [1.0, 1.0]]], dtype=torch.float64), {"tasks": tasks})
    k = env.space.bin_index(tasks[0, 1, :2]).item()
    r = Rules(env, own_gain=0.2, own_variance=0.02, other_variance=0.001).act(env)
    c = env.space.bin_centers(torch.float64)[k]
    assert torch.allclose(r.means[0, k], 0.2 * (tasks[0, 1, :2] - c), atol=1e-12)
    assert torch.all(r.variances[0, k] == 0.02) and float(r.variances[0].sum()) == pytest.approx(
        2 * 0.02 + 2 * 35 * 0.001)
    small = s.replace(agents=30, steps=15)
    a = evaluate(small.replace(policy="rules"), episodes=2, progress=False).returns
    b = evaluate(small.replace(policy="rules"), episodes=2, progress=False, controller=lambda e: Rules(e)).returns
    v = evaluate(small.replace(policy="rules"), episodes=2, progress=False,
                 controller=lambda e: Rules(e, own_variance=0.05)).returns
    assert a.tolist() == b.tolist() and v.tolist() != a.tolist()


def test_moving_gaussian_rules_lead_the_target_along_its_motion():
    """Bug: the feed-forward reversed (c_t - c_{t+1}). A swarm standing on the
    target of epoch t is moved, on average, along c_{t+1} - c_t."""
    from drake_mfc.env.controllers import make_controller
    from drake_mfc.env.swarm import SwarmEnv

    s = Scenario(task="moving_gaussian", agents=2000, steps=10, name="mg")
    env = SwarmEnv(s)
    env.reset([0])
    task = s.task_obj
    for t in (0, 3, 7):
        c, c1 = task.center(t, 2), task.center(t + 1, 2)
        g = torch.Generator().manual_seed(t)
        x = c.reshape(1, 1, 2) + math.sqrt(task.variance) * torch.randn((1, 2000, 2), generator=g, dtype=torch.float64)
        env.set_state(env.seeds, t, s.space.clip(x), env.task_state)
        r = make_controller("rules", env).act(env)
        h = env.observation()[0, :s.space.num_bins]
        move = (h[:, None] * r.means[0]).sum(0)
        v = (c1 - c).reshape(2)
        assert float(move @ v) > 0.5 * float(v @ v), (t, move, v)
