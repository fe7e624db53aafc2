"""The mean-field limit evaluator (drake_mfc/studies/limit.py): each test fails for the
deliberate small bug named in its docstring."""
import math

import numpy as np
import pytest

from drake_mfc.scenario import Scenario


def _mg(steps=3):
    return Scenario(task="moving_gaussian", agents=50, steps=steps, name="moving_gaussian", policy="zero")


def _limit_by_hand(s, agents, replicas, grid):
    """The limit's returns recomputed from its definition (limit.py docstring)."""
    from drake_mfc.env.swarm import SwarmEnv
    from drake_mfc.studies.limit import _target, grid_w1
    from drake_mfc.env.resolve import resolve_controller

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
    from drake_mfc.studies.limit import limit_return

    s = _mg()
    res = limit_return(s, agents=3000, replicas=2, grid=12)
    fine, coarse = _limit_by_hand(s, 3000, 2, 12)
    assert res.per_replica == pytest.approx(fine, abs=1e-12)
    assert res.coarse_grid_return == pytest.approx(float(np.mean(coarse)), abs=1e-12)
    assert abs(res.coarse_grid_return - res.ret) > 1e-6             # the halved grid differs


def test_limit_interval_is_the_975_student_quantile_plus_the_grid_term():
    """Bug: the interval from the 0.95 instead of the 0.975 quantile."""
    from scipy.stats import t as student_t

    from drake_mfc.studies.limit import limit_return

    res = limit_return(_mg(2), agents=2000, replicas=3, grid=8)
    v = np.asarray(res.per_replica)
    half = student_t.ppf(0.975, 2) * v.std(ddof=1) / math.sqrt(3)
    assert res.error_estimate == pytest.approx(half + abs(res.ret - res.coarse_grid_return), rel=1e-12)
    agg = limit_return(Scenario(task="aggregation", agents=50, steps=3, name="a", policy="zero"), agents=2000,
                       replicas=3)
    w = np.asarray(agg.per_replica)
    assert agg.error_estimate == pytest.approx(student_t.ppf(0.975, 2) * w.std(ddof=1) / math.sqrt(3), rel=1e-12)
