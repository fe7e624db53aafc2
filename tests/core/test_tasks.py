import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from drake_mfc.core import rng, transport
from drake_mfc.core.space import Space
from drake_mfc.core.tasks import make_task

SP = Space()
S0 = rng.as_seeds([0])


def test_aggregation_reward_by_hand():
    t = make_task("aggregation")
    x = torch.tensor([[[0.0, 0.0], [2.0, 0.0]]])            # centroid (1, 0): spread 1
    u = torch.tensor([[[0.1, 0.0], [0.0, 0.2]]])            # mean |u| = 0.15
    r = t.step(x, u, 0, S0, {}, SP).reward
    assert float(r) == pytest.approx(-1.0 - 0.3 * 0.15)


def test_w1_equals_independent_exact_assignment():
    g = np.random.default_rng(0)
    x, y = g.uniform(-2, 2, (60, 2)), g.normal(0, 0.3, (60, 2))
    cost = np.linalg.norm(x[:, None] - y[None], axis=-1)
    r, c = linear_sum_assignment(cost)
    assert transport.w1_single(x, y) == pytest.approx(cost[r, c].mean(), rel=1e-10)
    batch = transport.w1(torch.tensor(np.stack([x, y])), torch.tensor(np.stack([y, x])))
    assert torch.allclose(batch, torch.full((2,), cost[r, c].mean()))


def test_w1_batch_runs_on_as_many_threads_as_torch_is_given(monkeypatch):
    """OMP_NUM_THREADS=1 / torch.set_num_threads(1) (a sweep's cells) must keep the W1 on the calling
    thread; with 2 torch threads the batch is spread over a pool of 2, same values either way."""
    import threading

    seen = []
    real = transport.w1_single

    def spy(x, y):
        seen.append(threading.current_thread().name)
        return real(x, y)

    monkeypatch.setattr(transport, "w1_single", spy)
    g = np.random.default_rng(1)
    x, y = torch.tensor(g.uniform(-2, 2, (6, 40, 2))), torch.tensor(g.normal(0, 0.5, (6, 30, 2)))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert transport.pool_size() == 1
        one = transport.w1(x, y)
        assert seen == [threading.current_thread().name] * 6
        seen.clear()
        torch.set_num_threads(2)
        assert transport.pool_size() == 2
        two = transport.w1(x, y)
        assert transport._POOL._max_workers == 2
        assert len(seen) == 6 and all(n.startswith("drake_mfc-w1") for n in seen)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(one, two)
    assert torch.equal(one, torch.tensor([real(a, b) for a, b in zip(x.numpy(), y.numpy())], dtype=torch.float64))


def test_w1_unequal_sizes():
    # two agents at 0, target samples at +-1: each unit of mass moves 1
    x = np.zeros((2, 2))
    y = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    assert transport.w1_single(x, y) == pytest.approx(1.0)


def test_w1_direct_solver_call_equals_ot_emd2():
    # w1_single calls POT's C++ simplex directly; it must give ot.emd2's value bit for bit
    import ot

    g = np.random.default_rng(3)
    for n, s in [(1, 1), (1, 7), (300, 50), (300, 300), (37, 113)]:
        x, y = g.uniform(-2, 2, (n, 2)), g.normal(0, 0.5, (s, 2))
        ref = ot.emd2(np.full(n, 1 / n), np.full(s, 1 / s), ot.dist(x, y, metric="euclidean"),
                      numItermax=transport.NUM_ITER_MAX)
        assert transport.w1_single(x, y) == ref


def test_formation_reward_uses_the_recorded_samples():
    t = make_task("formation", {"target_samples": 50})
    x = SP.uniform(rng.uniform(S0, 1, 0, (50, 2)))
    res = t.step(x, None, 3, S0, {}, SP)
    y = res.record["target_samples"]
    assert y.shape == (1, 50, 2)
    assert float(res.reward) == pytest.approx(-transport.w1_single(x[0].numpy(), y[0].numpy()))
    big = make_task("formation", {"target_samples": 20000}).targets(S0, 0, SP)[0]
    assert float((big[:, 0] > 0).double().mean()) == pytest.approx(0.5, abs=0.02)
    assert float(big[big[:, 0] > 0, 1].var()) == pytest.approx(0.05, rel=0.05)


def test_task_allocation_processing_removal_and_reward():
    t = make_task("task_allocation", {"rate": 0.0})
    tasks = torch.zeros(1, 5, 4)
    tasks[0, 0] = torch.tensor([0.0, 0.0, 0.3, 1.0])       # almost done
    tasks[0, 1] = torch.tensor([1.0, 1.0, 10.0, 1.0])
    # 4 agents: two on task 0, one at distance 0.25 from task 1, one far away
    x = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [1.25, 1.0], [-2.0, -2.0]]])
    res = t.step(x, None, 0, S0, {"tasks": tasks}, SP)
    dl0, dl1 = 2 / 4, (1 - 2 * 0.25) / 4
    assert float(res.reward) == pytest.approx(min(dl0, 0.3) + dl1)
    new = res.state["tasks"][0]
    assert new[0].tolist() == [0, 0, 0, 0]                 # processed to zero and removed
    assert new[1].tolist() == pytest.approx([1.0, 1.0, 10 - dl1, 1.0])
    assert torch.equal(res.record["tasks"], tasks)          # recorded before processing


def test_task_allocation_processing_is_clipped_at_one():
    t = make_task("task_allocation", {"rate": 0.0, "radius": 10.0})
    tasks = torch.zeros(1, 5, 4)
    tasks[0, 0] = torch.tensor([0.0, 0.0, 10.0, 1.0])
    x = torch.zeros(1, 10, 2)
    assert float(t.processing(x, tasks)[0, 0]) == 1.0
    t2 = make_task("task_allocation", {"rate": 0.0})
    assert float(t2.processing(torch.zeros(1, 3, 2), tasks)[0, 0]) == 1.0


def test_task_allocation_at_most_five_and_arrivals():
    t = make_task("task_allocation", {"rate": 50.0})          # a flood of arrivals
    seeds = rng.as_seeds([0, 1])
    st = t.reset(seeds, SP)
    x = torch.full((2, 10, 2), -2.0)
    res = t.step(x, None, 0, seeds, st, SP)
    assert res.state["tasks"][..., 3].sum(dim=1).tolist() == [5, 5]
    assert (res.state["tasks"][..., 2] == 10).all()
    res2 = t.step(x, None, 1, seeds, res.state, SP)
    assert res2.state["tasks"][..., 3].sum(dim=1).tolist() == [5, 5]
    assert torch.equal(res2.state["tasks"][..., :2], res.state["tasks"][..., :2])  # no replacement


def test_task_allocation_arrival_rate():
    t = make_task("task_allocation")
    seeds = rng.as_seeds(range(4000))
    st = t.reset(seeds, SP)
    res = t.step(torch.full((4000, 2, 2), -2.0), None, 0, seeds, st, SP)
    n = res.state["tasks"][..., 3].sum(dim=1)
    assert float(n.mean()) == pytest.approx(0.4 * 1 + 0 * 0, abs=0.03)   # E[min(Pois(0.4), 5)] ~ 0.4


def test_task_extras_weighted_histogram():
    t = make_task("task_allocation")
    tasks = torch.zeros(1, 5, 4)
    tasks[0, 0] = torch.tensor([1.9, 1.9, 5.0, 1.0])
    tasks[0, 1] = torch.tensor([1.9, 1.9, 3.0, 0.0])       # inactive: ignored
    ex = t.extras({"tasks": tasks}, 0, SP, 1)
    assert ex.shape == (1, 36) and float(ex[0, 35]) == pytest.approx(5 / 50) and float(ex.sum()) == pytest.approx(0.1)


def test_moving_gaussian_centre_and_extras():
    t = make_task("moving_gaussian")
    assert torch.allclose(t.center(0), torch.tensor([1.0, 0.0]))
    assert torch.allclose(t.center(12.5), torch.tensor([0.0, 1.0]), atol=1e-12)
    assert torch.allclose(t.extras({}, 25, SP, 2), torch.tensor([[-1.0, 0.0]] * 2), atol=1e-12)
    res = t.step(torch.zeros(1, 5, 2), None, 0, S0, {}, SP)
    assert float(res.record["target_samples"][0].mean(dim=0)[0]) == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("name,params", [("formation", {"target_samples": 0}), ("aggregation", {"move_cost": -1}),
                                         ("task_allocation", {"max_tasks": 2.5}), ("formation", {"bogus": 1})])
def test_bad_task_params(name, params):
    from drake_mfc.core.errors import ConfigError
    with pytest.raises(ConfigError, match="task_params"):
        make_task(name, params)


def test_aggregation_kernel_matches_torch_reference():
    t = make_task("aggregation")
    g = torch.Generator().manual_seed(2)
    x = torch.rand((5, 300, 2), generator=g) * 4 - 2
    u = (torch.rand((5, 300, 2), generator=g) - 0.5) * 0.3
    fast = t.step(x, u, 0, rng.as_seeds(range(5)), {}, SP).reward
    assert torch.allclose(fast, t.reward_reference(x, u), rtol=0, atol=1e-13)


def test_task_processing_kernel_matches_torch_reference():
    t = make_task("task_allocation")
    g = torch.Generator().manual_seed(5)
    x = torch.rand((4, 300, 2), generator=g) * 4 - 2
    tasks = torch.rand((4, 5, 4), generator=g) * 4 - 2
    assert torch.allclose(t.processing(x, tasks), t.processing_reference(x, tasks), rtol=0, atol=1e-13)
