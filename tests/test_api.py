"""The Python API, the ecosystem adapters and the command line's honesty about
what it does (nothing changed or lost silently)."""
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drake_mfc.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_evaluate_refuses_an_output_path_that_is_a_file_before_any_work(tmp_path, capsys):
    f = tmp_path / "README.md"
    f.write_text("keep me")
    assert main(["evaluate", "diagrams/formation.yaml", "--out", str(f), "--quiet"]) == 2
    assert "is a file" in capsys.readouterr().err and f.read_text() == "keep me"
    assert main(["simulate", "diagrams/formation.yaml", "--out", str(f), "--quiet"]) == 2


def test_wording_for_one_episode_and_one_agent(tmp_path, capsys):
    assert main(["evaluate", "diagrams/aggregation.yaml", "--policy", "zero", "--agents", "1", "--episodes", "1",
                 "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "one episode: no confidence interval" in out and "+- 0.0000" not in out
    assert "none (one agent)" in out and "c_rep = None" not in out and "avoidance off" in out
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["min_distance"]["min"] is None


def test_scenario_without_policy_says_the_default(tmp_path, capsys):
    s = tmp_path / "s.yaml"
    s.write_text("task: aggregation\nagents: 5\nsteps: 2\n")
    assert main(["evaluate", str(s), "--episodes", "1", "--out", str(tmp_path / "o")]) == 0
    assert "no 'policy:' key; using the default controller 'oracle'" in capsys.readouterr().err


def test_marl_policy_at_another_n_gives_a_notice(small, tmp_path, capsys):
    from drake_mfc.learn import PPOConfig, train
    s = small("aggregation", agents=4, steps=10)
    train(s, PPOConfig(mode="marl", steps=40, train_batch=20, num_envs=2, minibatch=20, sgd_iters=1,
                       hidden=(8,), checkpoint_every=0), tmp_path / "run", progress=False)
    f = tmp_path / "s.yaml"
    f.write_text("task: aggregation\nagents: 9\nsteps: 3\npolicy: oracle\n")
    assert main(["evaluate", str(f), "--policy", str(tmp_path / "run" / "policy.safetensors"), "--episodes", "1",
                 "--out", str(tmp_path / "e"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "trained with N = 4" in err and "N = 9" in err


def test_load_policy_works_with_env_evaluate_and_diagram():
    import drake_mfc
    from drake_mfc.diagram import build_diagram
    from drake_mfc.env import SwarmEnv
    from drake_mfc.evaluate import evaluate
    from drake_mfc.scenario import Scenario
    pol = drake_mfc.load_policy("policies/aggregation")
    assert pol.mode == "mfc" and pol.header["task"] == "aggregation"
    s = Scenario.load("diagrams/aggregation.yaml").with_options(agents=30).replace(steps=3)
    env = SwarmEnv(s)
    env.reset([0])
    ctl = pol.controller(env)
    ctl.reset(env)
    r0 = float(env.step(ctl.act(env)).reward[0])
    ev = evaluate(s.with_options(policy=pol.path), episodes=1, progress=False)
    r = build_diagram(s.with_options(policy=pol.path)).simulate(0)
    assert ev.rollout["rewards"][0] == pytest.approx(r0) and r.rewards[0] == pytest.approx(r0)
    with pytest.raises(drake_mfc.errors.PolicyError, match="shipped policy"):
        drake_mfc.load_policy("policies/nope")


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

    from drake_mfc.marl_env import parallel_env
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


def test_version_info_and_quiet_graph(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and "drake-mfc 0.1.0" in capsys.readouterr().out
    assert main(["info", "policies/formation"]) == 0
    out = capsys.readouterr().out
    assert "task: formation" in out and "obs_dim: 36" in out and "command: drake-mfc train" in out
    assert main(["info", "policies/formation", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["act_dim"] == 144
    assert main(["graph", "diagrams/formation.yaml", "-o", str(tmp_path / "g.dot"), "--quiet"]) == 0
    assert capsys.readouterr().out == "" and (tmp_path / "g.dot").exists()


def test_meshcat_replay_does_not_announce_a_server(caplog):
    from drake_mfc.export import meshcat_html
    from drake_mfc.scenario import Scenario
    s = Scenario(task="aggregation", agents=3, steps=2)
    with caplog.at_level(logging.INFO, logger="drake"):
        html = meshcat_html(np.zeros((3, 3, 2)), s)
    assert "<html" in html.lower()
    assert not any("listening" in r.getMessage().lower() for r in caplog.records)
