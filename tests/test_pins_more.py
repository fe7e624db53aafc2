"""Behaviours no earlier test pinned (issue 22, section 5): each test fails for
the deliberate small bug named in its docstring."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]


def _mg(steps=3):
    return Scenario(task="moving_gaussian", agents=50, steps=steps, name="moving_gaussian", policy="zero")


def _limit_by_hand(s, agents, replicas, grid):
    """The limit's returns recomputed from its definition (limit.py docstring)."""
    from drake_mfc.env import SwarmEnv
    from drake_mfc.limit import _target, grid_w1
    from drake_mfc.resolve import resolve_controller

    big = s.replace(agents=agents, avoidance_enabled=False)
    env = SwarmEnv(big)
    ctl = resolve_controller(big.policy, env)
    fine, coarse = [], []
    for k in range(replicas):
        env.reset([-(10_000 + 7919 * k + s.seed)])
        ctl.reset(env)
        jf = jc = 0.0
        for t in range(env.horizon):
            a = ctl.act(env)
            x = env.positions[0].numpy()
            mu, w, var = _target(s.task_obj, t)                 # the target of epoch t, not t + 1
            jf -= grid_w1(x, mu, w, var, s.space.low[0], s.space.high[0], grid)
            jc -= grid_w1(x, mu, w, var, s.space.low[0], s.space.high[0], grid // 2)
            env.step(a, need_reward=False)
        fine.append(jf)
        coarse.append(jc)
    return fine, coarse


def test_limit_w1_uses_each_epochs_own_target_and_the_half_grid():
    """Bugs: W1 against the next epoch's target; the grid-error term computed on
    the fine grid twice."""
    from drake_mfc.limit import limit_return

    s = _mg()
    res = limit_return(s, agents=3000, replicas=2, grid=12)
    fine, coarse = _limit_by_hand(s, 3000, 2, 12)
    assert res.per_replica == pytest.approx(fine, abs=1e-12)
    assert res.coarse_grid_return == pytest.approx(float(np.mean(coarse)), abs=1e-12)
    assert abs(res.coarse_grid_return - res.ret) > 1e-6             # the halved grid differs


def test_limit_interval_is_the_975_student_quantile_plus_the_grid_term():
    """Bug: the interval from the 0.95 instead of the 0.975 quantile."""
    from scipy.stats import t as student_t

    from drake_mfc.limit import limit_return

    res = limit_return(_mg(2), agents=2000, replicas=3, grid=8)
    v = np.asarray(res.per_replica)
    half = student_t.ppf(0.975, 2) * v.std(ddof=1) / math.sqrt(3)
    assert res.error_estimate == pytest.approx(half + abs(res.ret - res.coarse_grid_return), rel=1e-12)
    agg = limit_return(Scenario(task="aggregation", agents=50, steps=3, name="a", policy="zero"), agents=2000,
                       replicas=3)
    w = np.asarray(agg.per_replica)
    assert agg.error_estimate == pytest.approx(student_t.ppf(0.975, 2) * w.std(ddof=1) / math.sqrt(3), rel=1e-12)


def test_sweep_cell_id_follows_the_episode_count():
    """Bug: a cell id that leaves out the episode count (a rerun with other
    episodes would reuse stale cells)."""
    from drake_mfc.sweep import SweepSpec

    d = {"scenario": str(ROOT / "diagrams/aggregation.yaml"), "grid": {"policy": ["zero"]}, "episodes": 2}
    a, b = SweepSpec(**d), SweepSpec(**{**d, "episodes": 3})
    cell = a.cells()[0]
    assert a.cell_id(cell) != b.cell_id(cell)
    assert a.cell_id(cell) == SweepSpec(**d).cell_id(cell)


def test_a_training_cells_record_is_written_after_its_policy(tmp_path, monkeypatch):
    """Bug: the record written before the policy (a crash between them leaves a
    finished-looking cell without its policy)."""
    from drake_mfc import sweep

    (tmp_path / "cells").mkdir()
    real = sweep.atomic_open

    def failing(path, mode="w", *a, **k):
        if str(path).endswith(".safetensors"):
            raise OSError("disk full")
        return real(path, mode, *a, **k)
    monkeypatch.setattr(sweep, "atomic_open", failing)
    with pytest.raises(OSError):
        sweep._write_record(tmp_path, "abc", {"kind": "train", "policy_safetensors_hex": b"xy".hex()})
    assert not (tmp_path / "cells" / "abc.json").exists()
    monkeypatch.setattr(sweep, "atomic_open", real)
    sweep._write_record(tmp_path, "abc", {"kind": "train", "policy_safetensors_hex": b"xy".hex()})
    assert (tmp_path / "cells" / "abc.safetensors").read_bytes() == b"xy"
    assert (tmp_path / "cells" / "abc.json").is_file()


def test_moving_gaussian_rules_lead_the_target_along_its_motion():
    """Bug: the feed-forward reversed (c_t - c_{t+1}). A swarm standing on the
    target of epoch t is moved, on average, along c_{t+1} - c_t."""
    from drake_mfc.controllers import make_controller
    from drake_mfc.env import SwarmEnv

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


def test_avoidance_stability_threshold_and_its_range_cap():
    """Bugs: the stability threshold doubled; the min(range, distance) cap removed."""
    from drake_mfc.avoidance import Avoidance, step_stats
    from drake_mfc.evaluate import avoidance_report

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


def test_plan_out_with_a_wrong_suffix_is_refused_before_planning(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "drake_mfc", "plan", str(ROOT / "diagrams/moving_gaussian_flight.yaml"),
                        "--out", str(tmp_path / "plan.json")], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and ".mcap" in r.stderr and "plan.json" in r.stderr
    assert not list(tmp_path.iterdir())
