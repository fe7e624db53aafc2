import pytest
import torch

from drake_mfc.env.controllers import controller_names, make_controller
from drake_mfc.env.swarm import MARLView, MFCView, Moves, SwarmEnv
from drake_mfc.core.tasks import task_names


def rollout(scenario, seeds, policy="random"):
    env = SwarmEnv(scenario, track_min_distance=True)
    ctl = make_controller(policy, env)
    env.reset(seeds)
    ctl.reset(env)
    pos, rew = [env.positions.clone()], []
    while env.t < env.horizon:
        out = env.step(ctl.act(env))
        pos.append(env.positions.clone())
        rew.append(out.reward)
    return torch.stack(pos, 1), torch.stack(rew, 1), env.min_distance


@pytest.mark.parametrize("task", task_names())
@pytest.mark.parametrize("avoid", [False, True])
def test_seed_reproducible_and_batch_independent(small, task, avoid):
    s = small(task, agents=15, steps=4)
    if avoid:
        s = s.with_options(c_rep=0.01).replace(avoidance=s.avoidance.__class__(c_rep=0.01, substeps=10))
    p3, r3, m3 = rollout(s, [10, 11, 12])
    p1, r1, m1 = rollout(s, [11])
    assert torch.equal(p3[1], p1[0]) and torch.equal(r3[1], r1[0]) and torch.equal(m3[1], m1[0])
    p3b, r3b, _ = rollout(s, [10, 11, 12])
    assert torch.equal(p3, p3b) and torch.equal(r3, r3b)
    assert not torch.equal(p3[0], p3[2])


def test_mfc_view_shapes(small):
    for task, extra in [("aggregation", 0), ("task_allocation", 36), ("moving_gaussian", 2)]:
        v = MFCView(SwarmEnv(small(task)))
        o = v.reset([0, 1])
        assert v.obs_dim == 36 + extra and o.shape == (2, 36 + extra) and v.act_dim == 144
        assert torch.allclose(o[:, :36].sum(dim=1), torch.ones(2))
        o, r, done, out = v.step(torch.zeros(2, 144))
        assert r.shape == (2,) and not done


def test_marl_view_equals_mfc_view_for_the_same_gaussians(small):
    s = small("aggregation", agents=25, steps=3)
    mfc, marl = MFCView(SwarmEnv(s)), MARLView(SwarmEnv(s))
    mfc.reset([3]); o = marl.reset([3])
    assert o.shape == (1, 25, 38)
    raw = torch.full((1, 144), 0.3)
    _, r1, _, out1 = mfc.step(raw)
    _, r2, _, out2 = marl.step(torch.full((1, 25, 4), 0.3))
    assert torch.equal(out1.moves, out2.moves) and torch.equal(r1, r2)


def test_episode_ends_at_horizon(small):
    env = SwarmEnv(small("formation", agents=10, steps=2))
    env.reset([0])
    z = Moves(torch.zeros(1, 10, 2))
    assert not env.step(z).done and env.step(z).done
    with pytest.raises(RuntimeError):
        env.step(z)


def test_noise_moves_agents(small):
    s = small("aggregation", agents=50, steps=1).replace(noise=small().noise.__class__(std=(0.1, 0.1)))
    env = SwarmEnv(s)
    env.reset([0])
    x0 = env.positions.clone()
    env.step(Moves(torch.zeros(1, 50, 2)))
    d = env.positions - x0
    assert 0.05 < float(d.std()) < 0.15


@pytest.mark.parametrize("task", task_names())
def test_oracle_beats_zero_and_random(small, task):
    s = small(task, agents=60, steps=30 if task != "task_allocation" else 60)
    ret = {c: float(rollout(s, [0, 1, 2], c)[1].sum(1).mean()) for c in controller_names()}
    assert ret["oracle"] > ret["zero"] + 1 and ret["oracle"] > ret["random"] + 1
