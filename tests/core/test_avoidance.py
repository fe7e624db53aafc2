import math

import numpy as np
import pytest
import torch

from drake_mfc.core import dynamics, rng
from drake_mfc.core.avoidance import (
    Avoidance,
    fly_epoch,
    min_distance,
    repulsion,
    resample_initial,
    velocities,
    velocity_reference,
)
from drake_mfc.scenario import Scenario
from drake_mfc.core.space import Space

SP = Space()


def test_pair_force_formula_antisymmetric_and_zero_beyond_range():
    xi, xj = torch.tensor([0.3, 0.0]), torch.tensor([0.0, 0.4])
    d = 0.5
    expected = (1 / d - 1) * (xi - xj) / d ** 3
    assert torch.allclose(repulsion(xi, xj), expected)
    assert torch.allclose(repulsion(xi, xj), -repulsion(xj, xi))
    assert torch.equal(repulsion(torch.tensor([0.0, 0.0]), torch.tensor([1.01, 0.0])), torch.zeros(2))
    assert torch.allclose(repulsion(torch.tensor([0.0, 0.0]), torch.tensor([1.0, 0.0])), torch.zeros(2))
    assert torch.equal(repulsion(xi, xi), torch.zeros(2))


def test_velocity_of_a_pair_by_hand():
    av = Avoidance(c_rep=0.2)
    x = torch.tensor([[[0.0, 0.0], [0.5, 0.0]]])
    tgt = torch.tensor([[[0.1, 0.0], [0.5, 0.0]]])
    v, d2 = velocities(x, tgt, av, SP)
    rep = (1 / 0.5 - 1) / 0.5 ** 2           # 4
    assert torch.allclose(v[0, 0], torch.tensor([1.5 * (0.1 - 0.2 * rep), 0.0]))
    assert torch.allclose(v[0, 1], torch.tensor([1.5 * 0.2 * rep, 0.0]))
    assert float(d2[0]) == pytest.approx(0.25)
    # the repulsive parts sum to zero (antisymmetry) when nobody is attracted
    v, _ = velocities(x, x, av, SP)
    assert torch.allclose(v.sum(dim=1), torch.zeros(1, 2), atol=1e-12)


@pytest.mark.long
@pytest.mark.parametrize("search", ["brute", "cells"])
def test_kernels_match_torch_reference(search):
    av = Avoidance(c_rep=0.05, neighbor_search=search)
    x = SP.uniform(rng.uniform(rng.as_seeds([1, 2, 3]), 1, 0, (200, 2)))
    tgt = x + 0.1
    v, d2 = velocities(x, tgt, av, SP)
    vr, dr = velocity_reference(x, tgt, av)
    assert torch.allclose(v, vr, rtol=1e-9, atol=1e-9)
    assert torch.allclose(d2, dr)
    v2, _ = velocities(x, tgt, av, SP, want_min=False)
    assert torch.equal(v2, v)


def test_substeps_converge_and_clip():
    av = Avoidance(c_rep=0.0)
    x = torch.tensor([[[0.0, 0.0], [1.9, 1.9]]])
    tgt = torch.tensor([[[0.2, 0.0], [2.0, 2.0]]])
    y, dmin = fly_epoch(x, tgt, av, SP)
    gap = (1 - 1.5 * 0.02) ** 100          # closed form of 100 Euler steps
    assert torch.allclose(y[0, 0], torch.tensor([0.2 * (1 - gap), 0.0]))
    assert float(y.max()) <= 2.0


def test_repulsion_keeps_agents_apart():
    x = torch.tensor([[[-0.3, 0.0], [0.3, 0.0]]])
    tgt = torch.tensor([[[0.3, 0.0], [-0.3, 0.0]]])     # head-on swap
    _, d_free = fly_epoch(x, tgt, Avoidance(c_rep=0.0), SP)
    _, d_rep = fly_epoch(x, tgt, Avoidance(c_rep=0.05), SP)
    assert float(d_rep) > float(d_free) + 0.1


def test_min_distance_exact():
    x = torch.tensor([[[0.0, 0.0], [3.0, 4.0], [0.0, 0.5]]])
    assert float(min_distance(x)[0]) == pytest.approx(0.5)
    assert math.isinf(float(min_distance(x[:, :1])[0]))


@pytest.mark.long
def test_resampling_reaches_min_distance_and_is_batch_independent():
    seeds = rng.as_seeds([0, 1, 2, 3])
    x = dynamics.initial_positions(seeds, 300, SP, Avoidance())
    assert float(min_distance(x).min()) > 0.1
    alone = dynamics.initial_positions(seeds[2:3], 300, SP, Avoidance())
    assert torch.equal(alone[0], x[2])
    raw = dynamics.initial_positions(seeds, 300, SP)
    moved = (x != raw).any(dim=-1).sum(dim=1)
    assert 0 < int(moved.max()) < 150        # only the offending agents were redrawn


def test_resampling_impossible_says_so():
    from drake_mfc.core.errors import ResamplingError
    with pytest.raises(ResamplingError, match="init_min_distance"):
        resample_initial(SP.uniform(torch.rand(1, 3000, 2)), rng.as_seeds([0]), SP, 0.2, max_rounds=5)


def test_large_swarm_velocities_are_finite():
    # 20,000 agents through the cell list (memory: tests/core/test_formulas.py measures it)
    x = SP.uniform(rng.uniform(rng.as_seeds([4]), 1, 0, (20000, 2)))
    v, d2 = velocities(x, x, Avoidance(), SP)
    assert torch.isfinite(v).all() and float(d2[0]) < 1e-3


def test_speed_limit_saturates_the_norm_by_hand():
    from drake_mfc.core.avoidance import saturate
    v = np.array([[[3.0, 4.0], [0.3, 0.0]]])
    out = saturate(v.copy(), 1.0)
    np.testing.assert_allclose(out, [[[0.6, 0.8], [0.3, 0.0]]])
    assert saturate(v.copy(), None) is not None and np.array_equal(saturate(v.copy(), None), v)
    t = saturate(torch.tensor(v), 1.0)
    assert torch.allclose(t, torch.tensor(out))
    # through the field: a pair 0.1 apart under strong repulsion moves at exactly the limit
    av = Avoidance(c_rep=1.0, max_speed=0.5)
    x = torch.tensor([[[0.0, 0.0], [0.1, 0.0]]])
    vel, _ = velocities(x, x, av, SP)
    assert torch.allclose(torch.linalg.vector_norm(vel, dim=-1), torch.tensor([[0.5, 0.5]]))
    assert float(vel[0, 0, 0]) < 0 < float(vel[0, 1, 0])


def test_step_stats_by_hand():
    from drake_mfc.core.avoidance import StepStats, velocities_array
    av = Avoidance(c_rep=0.2)                                  # h = 0.02, range 1
    x = np.array([[[0.0, 0.0], [0.5, 0.0]]])
    st = StepStats(1)
    vel, _ = velocities_array(x, x, av, SP, want_min=True, stats=st)
    speed = 1.5 * 0.2 * (1 / 0.5 - 1) / 0.5 ** 2              # 1.2 for each agent
    assert np.allclose(np.linalg.norm(vel[0], axis=1), speed)
    assert st.max_step[0] == pytest.approx(0.02 * speed)
    assert st.max_ratio[0] == pytest.approx(0.02 * speed / 0.5)


@pytest.mark.long
def test_instability_is_detected_and_the_speed_limit_keeps_strong_repulsion_apart(capsys, tmp_path):
    from drake_mfc.cli import main
    from drake_mfc.env.evaluate import evaluate
    from drake_mfc.scenario import Scenario
    base = Scenario.load("diagrams/formation.yaml").with_options(agents=100, seed=3, policy="oracle")
    gentle = evaluate(base.with_options(c_rep=1e-4), episodes=1, progress=False).metrics()
    assert gentle["avoidance"]["stable"] is True
    strong = evaluate(base.with_options(c_rep=0.03), episodes=1, progress=False).metrics()
    assert strong["avoidance"]["stable"] is False and strong["avoidance"]["unstable_episodes"] == 1
    limited = evaluate(base.with_options(c_rep=0.3, max_speed=0.5), episodes=1, progress=False).metrics()
    assert limited["avoidance"]["stable"] is True
    assert limited["min_distance"]["min"] >= gentle["min_distance"]["min"]
    assert main(["evaluate", "diagrams/formation.yaml", "--policy", "oracle", "--agents", "100", "--seed", "3",
                 "--episodes", "1", "--c-rep", "0.03", "--out", str(tmp_path), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "unstable at c_rep = 0.03" in err and "--max-speed" in err
    import json
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["avoidance"]["stable"] is False and m["avoidance"]["max_step"] > 0.1


def test_avoidance_stability_threshold_and_its_range_cap():
    """Bugs: the stability threshold doubled; the min(range, distance) cap removed."""
    from drake_mfc.core.avoidance import Avoidance, step_stats
    from drake_mfc.env.evaluate import avoidance_report

    av = Avoidance(range=1.0, substeps=10, dt=1.0)                 # h = 0.1
    vel = np.array([[[2.0, 0.0], [1.0, 0.0]]])                     # steps 0.2 and 0.1
    d2 = np.array([[4.0, 0.01]])                                   # neighbours 2.0 (> range) and 0.1 away
    step, ratio = step_stats(vel, d2, av)
    assert step[0] == pytest.approx(0.2)
    assert ratio[0] == pytest.approx(max(0.2 / 1.0, 0.1 / 0.1))    # 0.2 / min(1, 2): the range caps the scale
    vel2 = np.array([[[5.0, 0.0], [0.0, 0.0]]])                    # 0.5 over a 2.0 neighbour: 0.5 / range
    assert step_stats(vel2, np.array([[4.0, 4.0]]), av)[1][0] == pytest.approx(0.5)
    s = Scenario(task="aggregation", agents=10, steps=2, name="a", avoidance_enabled=True)
    frac = s.avoidance.stable_fraction
    assert avoidance_report(s, np.array([0.1]), np.array([1.2 * frac]))["stable"] is False
    assert avoidance_report(s, np.array([0.1]), np.array([0.9 * frac]))["stable"] is True
