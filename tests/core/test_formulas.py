"""Tests that would catch a wrong model: each checks a formula against an
independent hand computation, on the fast (numba) path and the torch reference
path where both exist."""
import tracemalloc

import numpy as np
import pytest
import torch

from drake_mfc.core import dynamics, rng
from drake_mfc.core.avoidance import Avoidance, euler_reference, fly_epoch, velocities
from drake_mfc.env.swarm import MARLView, SwarmEnv
from drake_mfc.env.evaluate import evaluate
from drake_mfc.core.rules import DecisionRules, draw_from_bins, draw_moves_reference
from drake_mfc.scenario import Scenario
from drake_mfc.core.space import Space

SP = Space()


@pytest.mark.parametrize("path", ["fast", "reference"])
def test_decision_rule_variances_are_variances(path):
    """u ~ N(theta_b, diag(v_b)): v are variances (docs/model.md), not standard deviations."""
    N = 40_000
    means = torch.zeros(1, SP.num_bins, 2)
    means[0, 7] = torch.tensor([0.05, -0.02])
    var = torch.full((1, SP.num_bins, 2), 1e-6)
    var[0, 7] = torch.tensor([0.0016, 0.0009])              # standard deviations 0.04 and 0.03
    rules = DecisionRules(means, var)
    bins = torch.full((1, N), 7, dtype=torch.int64)
    seeds = rng.as_seeds([11])
    draw = draw_from_bins if path == "fast" else draw_moves_reference
    u = draw(rules, bins, seeds, 0, SP)[0].numpy()
    assert np.allclose(u.mean(axis=0), [0.05, -0.02], atol=0.001)
    assert u.var(axis=0, ddof=1) == pytest.approx([0.0016, 0.0009], rel=0.03)


def test_decision_rule_raw_map_by_hand():
    raw = torch.zeros(1, SP.num_bins * 4)
    raw[0, 4 * 3:4 * 3 + 4] = torch.tensor([0.5, -1.5, -0.6, 0.2])   # bin 3: clipped to [-1, 1]
    r = DecisionRules.from_raw(raw, SP)
    assert torch.allclose(r.means[0, 3], torch.tensor([0.1, -0.2]))
    assert torch.allclose(r.variances[0, 3], torch.tensor([0.125 * 0.4, 0.125 * 1.2]))


def test_moving_gaussian_target_spread_is_the_variance():
    s = Scenario(task="moving_gaussian", agents=5, name="mg", policy="zero")
    ev = evaluate(s, episodes=1, progress=False)
    y = ev.rollout["target_samples"]                            # [T, 300, 2]
    T = y.shape[0]
    t = np.arange(T)
    c = np.stack([np.cos(2 * np.pi * t / 50), np.sin(2 * np.pi * t / 50)], axis=1)   # radius 1, period 50
    dev = (y - c[:, None, :]).reshape(-1, 2)
    assert np.allclose(dev.mean(axis=0), 0, atol=0.01)
    assert dev.var(axis=0) == pytest.approx([0.05, 0.05], rel=0.04)   # variance 0.05 (std 0.224)


def test_formation_mixture_means_weights_and_variance():
    s = Scenario(task="formation", agents=5, name="f", policy="zero", steps=30)
    y = evaluate(s, episodes=1, progress=False).rollout["target_samples"].reshape(-1, 2)
    right, left = y[y[:, 0] > 0], y[y[:, 0] <= 0]
    assert len(right) / len(y) == pytest.approx(0.5, abs=0.02)
    assert np.allclose(right.mean(axis=0), [1, 0], atol=0.02) and np.allclose(left.mean(axis=0), [-1, 0], atol=0.02)
    assert right.var(axis=0) == pytest.approx([0.05, 0.05], rel=0.08)


def test_initial_distribution_is_uniform_on_the_box():
    x = dynamics.initial_positions(rng.as_seeds(range(8)), 5000, SP).reshape(-1, 2).numpy()
    assert np.allclose(x.mean(axis=0), 0, atol=0.02)
    assert x.var(axis=0) == pytest.approx([16 / 12, 16 / 12], rel=0.02)          # (b - a)^2 / 12
    assert x.min() >= -2 and x.max() <= 2
    q = np.histogram(x[:, 0], bins=4, range=(-2, 2))[0] / len(x)
    assert np.allclose(q, 0.25, atol=0.01)


def test_task_allocation_rewards_before_arrivals():
    """Reward from x_t and the tasks active at t, then arrivals: episodes start
    with no task, so r_0 = 0 even where tasks arrive during epoch 0 next to agents."""
    s = Scenario(task="task_allocation", agents=300, name="ta", policy="zero", steps=3)
    env = SwarmEnv(s)
    env.reset(list(range(64)))
    out = env.step(DecisionRules(torch.zeros(1, SP.num_bins, 2), torch.full((1, SP.num_bins, 2), 1e-6)))
    assert torch.equal(out.reward, torch.zeros(64))
    arrived = env.task_state["tasks"][:, :, 3].sum(dim=1)      # active tasks after epoch 0
    assert int((arrived > 0).sum()) >= 10                       # Poisson(0.4): about a third of the swarms
    out = env.step(DecisionRules(torch.zeros(1, SP.num_bins, 2), torch.full((1, SP.num_bins, 2), 1e-6)))
    assert bool((out.reward[arrived > 0] > 0).all())            # 300 uniform agents always reach a task


@pytest.mark.parametrize("path", ["fast", "reference"])
def test_avoidance_substep_clips_to_the_box(path):
    """Repulsion pushes an agent next to the wall outwards; its target is inside X,
    so only the clip after each Euler step keeps it in the box."""
    av = Avoidance(c_rep=0.05)
    x = torch.tensor([[[1.97, 0.0], [1.85, 0.0]]], dtype=torch.float64)
    tgt = x.clone()
    if path == "fast":
        y, _ = fly_epoch(x, tgt, av, SP)
    else:
        y = x
        for _ in range(av.substeps):
            v, _ = velocities(y, tgt, av, SP)
            y = euler_reference(y, v, av, SP)
    assert float(y[0, 0, 0]) == 2.0                             # pushed onto the wall, not beyond
    assert float(y.abs().max()) <= 2.0
    # without the clip the same step leaves the box (the test can fail)
    v, _ = velocities(x, tgt, av, SP)
    assert float((x + av.h * v)[0, 0, 0]) > 1.97
    assert float(x[0, 0, 0] + av.h * v[0, 0, 0] * av.substeps) > 2.0


def test_open_loop_rules_come_from_one_rollout_shared_by_all_episodes(monkeypatch):
    import drake_mfc.env.evaluate as E
    calls = []
    real = E.open_loop_rules

    def counted(scn, policy):
        calls.append(scn.seed)
        return real(scn, policy)
    monkeypatch.setattr(E, "open_loop_rules", counted)
    s = Scenario(task="aggregation", agents=20, name="a", policy="random", steps=4, control="open_loop",
                 open_loop_agents=500)
    a = E.evaluate(s, episodes=5, batch_size=2, progress=False)
    assert calls == [0]                                           # one rollout for 5 episodes in 3 batches
    rules = real(s, "random")
    # every episode's agents drew from the same h_t: replaying episode 3 alone with those rules agrees
    env = SwarmEnv(s)
    env.reset([3])
    total = 0.0
    for t in range(4):
        total += float(env.step(rules[t]).reward[0])
    assert total == pytest.approx(a.returns[3], abs=1e-12)


def _tiny_trainer(scn, **kw):
    from drake_mfc.learn import PPOConfig, Trainer
    base = dict(steps=40, train_batch=20, num_envs=4, minibatch=20, sgd_iters=1, hidden=(8,), checkpoint_every=0)
    base.update(kw)
    return Trainer(scn, PPOConfig(**base))


def test_training_rollout_bootstraps_at_the_time_limit():
    """Every episode end is a time-limit truncation: the value target of the last
    step is r + gamma V(s_T), not r."""
    scn = Scenario(task="aggregation", agents=10, name="a", steps=5)
    tr = _tiny_trainer(scn, lam=1.0, gamma=0.9)                    # fragment 5 = one episode per swarm
    tr.value = lambda o: torch.full(o.shape[:-1], 100.0, dtype=torch.float64)
    batch, finished = tr.rollout()
    tgt = batch["targets"].reshape(5, 4)
    rewards_last = tgt[-1] - 0.9 * 100.0
    assert bool((rewards_last < 0).all()) and bool((rewards_last > -5).all())   # r_4 + 0.9 * 100
    assert len(finished) == 4


def test_marl_agents_share_the_common_reward():
    scn = Scenario(task="aggregation", agents=6, name="a", steps=5)
    tr = _tiny_trainer(scn, mode="marl", gamma=0.0, lam=1.0, minibatch=60)
    tr.value = lambda o: torch.zeros(o.shape[:-1], dtype=torch.float64)
    batch, _ = tr.rollout()
    tgt = batch["targets"].reshape(5, 4, 6)                       # [steps, swarms, agents] = r_t
    assert torch.equal(tgt, tgt[..., :1].expand_as(tgt))
    assert len(set(tgt[0, :, 0].tolist())) == 4                   # but each swarm its own reward
    # and it is the environment's reward of that swarm
    env = SwarmEnv(scn)
    view = MARLView(env)
    view.reset([0])
    assert float(env.task.step(env.positions, torch.zeros(1, 6, 2), 0, env.seeds, env.task_state, SP).reward[0]) < 0


def test_large_swarm_memory_is_linear():
    """20,000 agents: a dense pair matrix would take 20000^2 * 8 B = 3.2 GB a
    coordinate; the kernels use O(N) memory (measured with tracemalloc)."""
    def peak(n):
        x = SP.uniform(rng.uniform(rng.as_seeds([4]), 1, 0, (n, 2)))
        tracemalloc.start()
        v, d2 = velocities(x, x, Avoidance(), SP)
        _, pk = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert torch.isfinite(v).all()
        return pk
    p10, p20 = peak(10_000), peak(20_000)
    assert p20 < 20 * 2 ** 20                                    # well under 20 MB (dense: 3.2 GB)
    assert p20 / p10 < 2.6                                       # linear, not quadratic (4x)
