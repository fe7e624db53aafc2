import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zygote
import yaml

from drake_mfc.cli import main
from drake_mfc.env.controllers import controller_names
from drake_mfc.core.tasks import task_names

ROOT = Path(__file__).resolve().parents[2]


def scenario_file(tmp_path, base, **over):
    data = yaml.safe_load((ROOT / "diagrams" / f"{base}.yaml").read_text())
    data.update({"agents": 12, "steps": 6}, **over)
    p = tmp_path / f"{base}.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize("task", task_names())
def test_shipped_scenarios_load(task):
    from drake_mfc.scenario import Scenario
    s = Scenario.load(ROOT / "diagrams" / f"{task}.yaml")
    assert s.task == task and s.agents == 300


@pytest.mark.parametrize("task", task_names())
@pytest.mark.parametrize("policy", controller_names())
def test_evaluate_every_task_and_controller(tmp_path, task, policy):
    out = tmp_path / "out"
    rc = main(["evaluate", str(scenario_file(tmp_path, task)), "--policy", policy, "--episodes", "3",
               "--seed", "5", "--out", str(out), "--quiet"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) == {"scenario", "policy", "agents", "episodes", "seed", "open_loop", "c_rep", "return",
                      "min_distance", "avoidance"}
    assert m["avoidance"] == {"enabled": False, "stable": True}
    assert m["policy"] == policy and m["agents"] == 12 and m["episodes"] == 3 and m["seed"] == 5
    assert m["c_rep"] is None and m["open_loop"] is False
    r = m["return"]
    assert len(r["per_episode"]) == 3 and r["mean"] == pytest.approx(np.mean(r["per_episode"]))
    assert r["ci95"] == pytest.approx(1.96 * r["std"] / np.sqrt(3))
    z = np.load(out / "rollout.npz")
    assert z["positions"].shape == (7, 12, 2) and z["moves"].shape == (6, 12, 2) and z["rewards"].shape == (6,)
    assert z["rewards"].sum() == pytest.approx(r["per_episode"][0])
    if task in ("formation", "moving_gaussian"):
        assert z["target_samples"].shape == (6, 300, 2)
    if task == "task_allocation":
        assert z["tasks"].shape == (6, 5, 4)
    assert (out / "snapshots.png").stat().st_size > 1000


def test_evaluate_batch_size_does_not_change_results(tmp_path):
    from drake_mfc.env.evaluate import evaluate
    from drake_mfc.scenario import Scenario
    s = Scenario.load(scenario_file(tmp_path, "formation")).with_options(policy="random")
    a = evaluate(s, episodes=5, batch_size=5, progress=False)
    b = evaluate(s, episodes=5, batch_size=2, progress=False)
    assert np.array_equal(a.returns, b.returns)


def test_evaluate_with_avoidance_and_open_loop(tmp_path):
    out = tmp_path / "o"
    f = scenario_file(tmp_path, "aggregation", open_loop_agents=500)
    assert main(["evaluate", str(f), "--policy", "random", "--episodes", "2", "--c-rep", "0.02",
                 "--open-loop", "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["c_rep"] == 0.02 and m["open_loop"] is True and m["min_distance"]["min"] > 0


def test_open_loop_refuses_oracle(tmp_path, capsys):
    rc = main(["evaluate", str(scenario_file(tmp_path, "formation")), "--open-loop", "--policy", "oracle", "--out", str(tmp_path / "x"),
               "--quiet"])
    assert rc == 2 and "no decision rules" in capsys.readouterr().err


BAD = [
    ({"task": "herding"}, "task: got 'herding'"),
    ({"agents": 0}, "agents: got 0"),
    ({"agents": -5}, "agents: got -5"),
    ({"agents": "many"}, "agents: got 'many'"),
    ({"steps": 0}, "steps: got 0"),
    ({"control": "sideways"}, "control: got 'sideways'"),
    ({"avoidance": {"c_rep": -1}}, "avoidance.c_rep"),
    ({"avoidance": {"substeps": 0}}, "avoidance.substeps"),
    ({"avoidance": {"sped": 1}}, "avoidance.sped"),
    ({"noise": {"std": [0.1]}}, "noise.std"),
    ({"space": {"bins": 0}}, "space.bins"),
    ({"colour": "red"}, "colour"),
    ({"task_params": {"target_samples": 0}}, "task_params.target_samples"),
]


@pytest.mark.parametrize("over,needle", BAD)
def test_bad_scenario_files_exit_2_with_the_field(tmp_path, capsys, over, needle):
    f = scenario_file(tmp_path, "formation", **over)
    assert main(["evaluate", str(f), "--out", str(tmp_path / "o")]) == 2      # an exception would fail the test
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.long(6)
def test_a_bad_scenario_file_exits_2_from_the_command_without_a_traceback(tmp_path):
    """The process as a user runs it (the cases above call the same ``main``)."""
    f = scenario_file(tmp_path, "formation", **BAD[0][0])
    r = subprocess.run([sys.executable, "-m", "drake_mfc", "evaluate", str(f), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert BAD[0][1] in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_task_allocation_open_loop_is_refused(tmp_path, capsys):
    f = scenario_file(tmp_path, "task_allocation", control="open_loop")
    assert main(["evaluate", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "control" in capsys.readouterr().err


@pytest.mark.parametrize("args,needle", [(["--agents", "0"], "--agents"), (["--episodes", "x"], "--episodes"),
                                         (["--c-rep", "-1"], "--c-rep"), (["--seed", "-2"], "--seed")])
def test_bad_options(tmp_path, args, needle):
    f = scenario_file(tmp_path, "aggregation")
    r = subprocess.run(zygote.command(["-m", "drake_mfc", "evaluate", str(f), *args]), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


def test_missing_scenario_and_unknown_policy(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    assert main(["evaluate", str(scenario_file(tmp_path, "aggregation")), "--policy", "genius", "--quiet",
                 "--out", str(tmp_path / "o")]) == 2
    assert "genius" in capsys.readouterr().err


def test_malformed_yaml(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text("task: [unclosed\n")
    assert main(["evaluate", str(p)]) == 2
    assert "valid YAML" in capsys.readouterr().err


# -- from any folder (issue 47) ----------------------------------------------------------
def test_a_scenario_is_named_and_the_shipped_files_are_found_from_any_folder(tmp_path, monkeypatch, capsys):
    """From a folder without diagrams/ or flight/: a shipped scenario by its name, and the
    defaults' relative paths (flight/arena.yaml, diagrams/...) the package's own copies; a file of
    the user's own by path as before, and one in the folder wins over the shipped one."""
    from drake_mfc.common.shipped import find_file, shipped_file, shipped_scenarios
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.scenario import Scenario

    monkeypatch.chdir(tmp_path)
    assert {"formation", "moving_gaussian_flight", "aggregation"} <= set(shipped_scenarios())
    s = Scenario.load("formation")
    assert s.task == "formation" and s.name == "formation"
    assert Scenario.load("diagrams/moving_gaussian_flight.yaml").task == "moving_gaussian"
    assert Arena.load("flight/arena.yaml") == Arena.load(shipped_file("flight/arena.yaml"))
    assert len(Fleet.load("flight/crazyflies.yaml")) == 10
    assert main(["evaluate", "formation", "--agents", "10", "--episodes", "2", "--out", str(tmp_path / "r")]) == 0
    own = tmp_path / "diagrams" / "formation.yaml"          # the folder's own copy comes first
    own.parent.mkdir()
    own.write_text(yaml.safe_dump({"task": "aggregation"}))
    assert find_file("formation", scenario=True) == Path("diagrams/formation.yaml")
    assert Scenario.load("formation").task == "aggregation"
    assert find_file("../../etc/passwd") == Path("../../etc/passwd")    # only diagrams/ and flight/ are shipped
    capsys.readouterr()
    assert main(["evaluate", "no_such_scenario", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "no_such_scenario" in err and "shipped scenario's name" in err and "formation" in err
