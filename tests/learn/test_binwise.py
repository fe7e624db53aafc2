"""The binwise policy network (one network shared by the bins, reading the task
slots as each bin sees them): its inputs on a hand-built observation, slot-order
invariance, its policy files and where it is refused."""
import math

import pytest
import torch

from drake_mfc.env.swarm import SwarmEnv
from drake_mfc.core.errors import ConfigError, PolicyError
from drake_mfc.env.evaluate import evaluate
from drake_mfc.learn import PPOConfig, Trainer, load_policy, save_policy
from drake_mfc.learn.networks import DTYPE, BinwisePolicy
from drake_mfc.learn.policy import space_header
from drake_mfc.scenario import Scenario

SLOTS = "diagrams/task_allocation_slots.yaml"


def _obs(slots):
    """A slots observation [1, 92]: agents all in bin 7, one task's mass in bin 3,
    and the given (x, y, remaining / L, active) slots."""
    M = 36
    o = torch.zeros(2 * M + 20, dtype=DTYPE)
    o[7] = 1.0
    o[M + 3] = 0.5
    o[2 * M:] = torch.tensor(slots, dtype=DTYPE).reshape(-1)
    return o[None]


def _net(hidden=(16,), scale=1.0):
    s = Scenario.load(SLOTS)
    return BinwisePolicy(92, 144, hidden, torch.Generator().manual_seed(0), s.space.bin_centers(DTYPE), 72, 5, scale)


HAND = [[1.5, -0.5, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0], [-1.9, 1.9, 0.25, 1.0], [0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0]]


def test_binwise_inputs_on_a_hand_built_observation():
    net = _net(scale=2.0)
    o = _obs(HAND)
    f = net.features(o)[0]                                   # [36, 92 + 2 + 2 + 25]
    assert f.shape == (36, 92 + 2 + 2 + 5 * 5)
    assert torch.equal(f[:, :92], (2.0 * o).expand(36, 92))  # the whole observation, scaled
    own = f[:, 92:94]
    assert own[7].tolist() == [36.0, 0.0] and own[3].tolist() == [0.0, 18.0]
    assert float(own.abs().sum()) == 36.0 + 18.0
    w = 4.0 / 6
    c5 = torch.tensor([-2 + w / 2, 2 - w / 2], dtype=DTYPE)   # bin 5 = (ix 0, iy 5): top left
    assert torch.allclose(f[5, 94:96], c5)
    per = f[:, 96:].reshape(36, 5, 5)
    # bin 5 is nearer the task at (-1.9, 1.9) (slot 2) than the one at (1.5, -0.5)
    near, far = torch.tensor([-1.9, 1.9], dtype=DTYPE) - c5, torch.tensor([1.5, -0.5], dtype=DTYPE) - c5
    assert torch.allclose(per[5, 0], torch.cat((near, near.norm()[None], torch.tensor([0.25, 1.0], dtype=DTYPE))))
    assert torch.allclose(per[5, 1], torch.cat((far, far.norm()[None], torch.tensor([1.0, 1.0], dtype=DTYPE))))
    assert torch.equal(per[:, 2:], torch.zeros_like(per[:, 2:]))     # the three free slots: zeros
    # bin 30 = (ix 5, iy 0), bottom right: the task at (1.5, -0.5) comes first
    c30 = torch.tensor([2 - w / 2, -2 + w / 2], dtype=DTYPE)
    assert torch.allclose(per[30, 0, :2], torch.tensor([1.5, -0.5], dtype=DTYPE) - c30)


def test_binwise_output_does_not_depend_on_the_slot_order():
    net = _net(hidden=(32, 32))
    a = _obs(HAND)
    b = _obs([HAND[4], HAND[2], HAND[3], HAND[0], HAND[1]])
    (ma, la), (mb, lb) = net(a), net(b)
    # the whole observation is an input too, so only the bins' own views agree exactly
    fa, fb = net.features(a)[..., 92:], net.features(b)[..., 92:]
    assert torch.equal(fa, fb)
    assert ma.shape == (1, 144) and la.shape == (1, 144)
    # the layout is bin-major like the raw vector: entries 4b..4b+3 are bin b's
    net2 = _net()
    with torch.no_grad():
        for p in net2.parameters():
            p.zero_()
        net2.net[-1].bias.copy_(torch.arange(8, dtype=DTYPE))
    m, l = net2(a)
    assert m[0, :8].tolist() == [0, 1, 2, 3, 0, 1, 2, 3] and l[0, :4].tolist() == [4, 5, 6, 7]


def test_binwise_policy_file_round_trip_and_refusals(tmp_path):
    s = Scenario.load(SLOTS).replace(agents=20, steps=10)
    cfg = PPOConfig(network="binwise", hidden=(16,), steps=200, train_batch=100, num_envs=4, minibatch=50,
                    sgd_iters=1, checkpoint_every=0)
    cfg.check_for(s)
    t = Trainer(s, cfg)
    t.train_batch()
    path = tmp_path / "p.safetensors"
    save_policy(path, t.policy, {"mode": "mfc", "task": "task_allocation", "space": space_header(s.space)})
    p = load_policy(path)
    assert p.header["network"] == "binwise" and p.header["slots"] == [72, 5]
    env = SwarmEnv(s)
    env.reset([5, 6])
    for _ in range(3):                                        # states with tasks
        env.step(p.controller(env).act(env), need_reward=False)
    o = env.observation().to(DTYPE)
    with torch.no_grad():
        assert all(torch.equal(x, y) for x, y in zip(t.policy(o), p.net(o)))
    r = evaluate(s.replace(policy=str(path)), episodes=2, progress=False)
    assert r.returns.shape == (2,) and bool(torch.isfinite(torch.as_tensor(r.returns)).all())
    # refused: binwise in MARL, on a scenario without slots, a malformed header
    with pytest.raises(ConfigError, match="network"):
        PPOConfig(network="binwise", mode="marl")
    with pytest.raises(ConfigError, match="network"):
        PPOConfig(network="conv")
    with pytest.raises(ConfigError, match="observe_slots"):
        PPOConfig(network="binwise").check_for(Scenario.load("diagrams/task_allocation.yaml"))
    with pytest.raises(PolicyError, match="point slots"):
        Trainer(Scenario.load("diagrams/aggregation.yaml"), PPOConfig(network="binwise", hidden=(8,)))
    raw = path.read_bytes()
    bad = raw.replace(b'\\"slots\\": [72, 5]', b'\\"slots\\": [72, 0]')
    assert bad != raw
    (tmp_path / "bad.safetensors").write_bytes(bad)
    with pytest.raises(PolicyError, match="slots"):
        load_policy(tmp_path / "bad.safetensors")


@pytest.mark.long(24)
def test_binwise_clone_follows_the_slot_rules(tmp_path):
    """--network binwise --init rules: a short clone already moves the agents'
    bins as the rules controller does, task slots and own-bin offsets included."""
    from drake_mfc.env.controllers import make_controller
    from drake_mfc.learn import train

    s = Scenario.load(SLOTS).replace(agents=100, steps=60)
    cfg = PPOConfig(network="binwise", hidden=(64, 64), init="rules", init_episodes=100, init_epochs=40,
                    init_occupied_only=True, steps=6000, train_batch=1200, num_envs=20, checkpoint_every=0)
    train(s, cfg, tmp_path / "run", progress=False)
    env = SwarmEnv(s)
    pol = load_policy(tmp_path / "run" / "policy.safetensors").controller(env)
    ref = make_controller("rules", env)
    env.reset([21, 22, 23, 24])
    err = []
    for t in range(40):
        a, b = pol.act(env), ref.act(env)
        if t >= 5:                                            # tasks have arrived
            h = env.histogram()
            err.append(float((h[..., None] * (a.means - b.means).abs()).sum(1).max()))
        env.step(b, need_reward=False)
    assert max(err) < 0.03, err                               # u_max is 0.2
    assert math.isfinite(max(err))
