import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import drake_mfc.gym_env  # noqa: F401
from drake_mfc.gym_env import IDS

ALL = [f"drake_mfc/{v}-v0" for v in IDS.values()]


@pytest.mark.parametrize("env_id", ALL)
def test_gymnasium_env_checker(env_id):
    env = gym.make(env_id, agents=20)
    check_env(env.unwrapped, skip_render_check=True)


def test_vector_env_matches_single_envs():
    v = gym.make_vec("drake_mfc/Aggregation-v0", num_envs=3, vectorization_mode="vector_entry_point", agents=12)
    obs, info = v.reset(seed=4)
    assert obs.shape == (3, 36) and list(info["episode_seed"]) == [4, 5, 6]
    single = gym.make("drake_mfc/Aggregation-v0", agents=12)
    o1, _ = single.reset(seed=5)
    assert np.array_equal(o1, obs[1])
    a = np.full((3, 144), 0.2, dtype=np.float32)
    total, steps = np.zeros(3), 0
    while True:
        obs, r, term, trunc, info = v.step(a)
        total += r
        steps += 1
        if trunc.all():
            break
    assert steps == 50 and not term.any() and "final_obs" in info
    r1 = 0.0
    for _ in range(50):
        _, r, _, tr, _ = single.step(a[1])
        r1 += r
    assert tr and r1 == pytest.approx(total[1])
