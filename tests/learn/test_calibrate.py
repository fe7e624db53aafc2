"""Swarm sizes in training and the prior agents chosen by measurement (issue 46, section 1)."""
import numpy as np
import pytest

from drake_mfc.core.errors import ConfigError
from drake_mfc.learn import PPOConfig, Trainer, load_policy
from drake_mfc.learn.calibrate import choose
from drake_mfc.scenario import Scenario


def test_the_choice_is_the_best_mean_gain_among_those_never_worse_else_the_best_worst():
    ref = np.array([-10.0, -20.0])
    gain = np.array([[-0.5, 3.0],      # N0 0: worse at one size
                     [0.2, 0.2],       # mean relative (0.02 + 0.01) / 2
                     [0.1, 1.0],       # (0.01 + 0.05) / 2: the best never-worse
                     [0.0, 0.0]])
    assert choose(gain, ref) == 2
    assert choose(np.array([[-1.0, 0.0], [-0.2, -0.3], [-0.2, -0.3]]), ref) == 1   # none never-worse: best worst, first
    assert choose(np.array([[0.0, 0.0], [0.0, 0.0]]), ref) == 0                    # ties: the smaller N0


def test_swarm_sizes_are_checked():
    assert PPOConfig(swarm_sizes=[5, 10]).swarm_sizes == (5, 10)
    for bad in ([], [0, 5], [5, "x"], [True]):
        with pytest.raises(ConfigError, match="swarm_sizes"):
            PPOConfig(swarm_sizes=bad)
    with pytest.raises(ConfigError, match="MARL"):
        PPOConfig(mode="marl", swarm_sizes=[5])
    assert PPOConfig.from_dict(PPOConfig(swarm_sizes=(3, 4)).to_dict()).swarm_sizes == (3, 4)


def test_the_episode_batches_take_the_swarm_sizes_in_turn():
    s = Scenario(task="aggregation", agents=12, steps=3)
    t = Trainer(s, PPOConfig(swarm_sizes=(3, 7), num_envs=2, train_batch=12, minibatch=6, hidden=(8,), steps=60))
    seen = []
    for _ in range(5):
        t._new_episodes()
        seen.append(t.env.agents)
    assert seen == [3, 7, 3, 7, 3]
    batch, _ = t.rollout()                     # one train batch across a size change: one observation width
    assert batch["obs"].shape[1] == t.view.obs_dim


@pytest.mark.long(20)
def test_train_records_the_sizes_and_calibrates_the_prior_agents(tmp_path, capsys):
    from drake_mfc.cli import main

    scn = tmp_path / "agg.yaml"
    scn.write_text("task: aggregation\nagents: 20\nsteps: 6\n")
    out = tmp_path / "run"
    assert main(["train", str(scn), "--steps", "120", "--train-batch", "60", "--num-envs", "4", "--minibatch", "30",
                 "--hidden", "8,8", "--init", "none", "--swarm-sizes", "4,8", "--calibrate-sizes", "4,8",
                 "--calibrate-grid", "0,50", "--calibrate-episodes", "3", "--quiet", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    h = load_policy(out / "policy.safetensors").header
    assert h["swarm_sizes"] == [4, 8] and h["agents"] == 20
    assert h["prior_agents"] in (0.0, 50.0) and h["observer"]["sizes"] == [4, 8]
    assert h["observer"]["reference"] == "open loop" and len(h["observer"]["gain"]) == 2
    assert "N in 4, 8" in said and "chosen N0" in said and "wrote prior_agents" in said
    # and drake-mfc calibrate on it: the same table from the same seeds, and --write is needed to write
    before = (out / "policy.safetensors").read_bytes()
    assert main(["calibrate", str(out / "policy.safetensors"), "--scenario", str(scn), "--calibrate-sizes", "4,8",
                 "--calibrate-grid", "0,50", "--calibrate-episodes", "3", "--quiet"]) == 0
    again = capsys.readouterr().out
    assert (out / "policy.safetensors").read_bytes() == before
    assert again.split("chosen")[1].split("\n")[0] == said.split("chosen")[1].split("\n")[0]


def test_calibrate_refuses_bad_input(tmp_path, capsys):
    from drake_mfc.cli import main

    with pytest.raises(SystemExit):
        main(["calibrate", "x.safetensors", "--calibrate-grid", "0,-5"])
    assert "finite numbers of agents >= 0" in capsys.readouterr().err
    assert main(["calibrate", str(tmp_path / "none.safetensors")]) == 2
    assert "does not exist" in capsys.readouterr().err
