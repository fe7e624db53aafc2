import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import drake_mfc.env.gym  # noqa: F401
from drake_mfc.env.gym import IDS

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

ROOT = Path(__file__).resolve().parents[2]


def test_gymnasium_keyword_typo_names_the_allowed_keywords():
    import gymnasium as gym

    import drake_mfc  # noqa: F401  (registers the ids)

    with pytest.raises(TypeError, match=r"unknown keyword argument\(s\) agnets; allowed: task, scenario, agents"):
        gym.make("drake_mfc/Aggregation-v0", agnets=30)
    from drake_mfc.env.gym import MFCEnv
    with pytest.raises(TypeError, match="render_mode, info_positions"):
        MFCEnv("aggregation", rendermode="rgb_array")


@pytest.mark.long
def test_import_drake_mfc_registers_gymnasium_ids():
    code = ("import drake_mfc, gymnasium as gym; e = gym.make('drake_mfc/TaskAllocation-v0', agents=7); "
            "print(e.reset(seed=1)[0].shape)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "(72,)"


def test_gym_render_info_and_unknown_kwargs():
    import gymnasium as gym

    import drake_mfc  # noqa: F401
    e = gym.make("drake_mfc/Aggregation-v0", agents=12, render_mode="rgb_array", info_positions=True)
    obs, info = e.reset(seed=0)
    assert info["positions"].shape == (12, 2) and info["min_distance"] > 0
    _, _, _, _, info = e.step(e.action_space.sample())
    assert set(info) == {"min_distance", "positions"}
    img = e.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and img.std() > 0
    with pytest.raises(TypeError, match="agnets"):
        gym.make("drake_mfc/Aggregation-v0", agnets=5)
    with pytest.raises(TypeError, match="agnets"):
        gym.make_vec("drake_mfc/Aggregation-v0", num_envs=2, vectorization_mode="vector_entry_point", agnets=5)


@pytest.mark.parametrize("task", ["aggregation", "formation", "task_allocation", "moving_gaussian"])
def test_pettingzoo_parallel_api(task):
    from pettingzoo.test import parallel_api_test

    from drake_mfc.env.marl import parallel_env
    env = parallel_env(task, agents=4, steps=12)
    parallel_api_test(env, num_cycles=15)
    obs, _ = env.reset(seed=3)
    assert list(obs) == ["agent_0", "agent_1", "agent_2", "agent_3"]
    # the per-agent observation of --mode marl: MFC observation + own position
    view_obs = env.view.env.agent_observation()[0].numpy()
    np.testing.assert_allclose(obs["agent_2"], view_obs[2].astype(np.float32))
    acts = {a: env.action_space(a).sample() for a in env.agents}
    _, rewards, _, _, _ = env.step(acts)
    assert len(set(rewards.values())) == 1                   # the common reward
    with pytest.raises(TypeError, match="agnets"):
        parallel_env(task, agnets=3)
