"""Extension points (issue 22, section 1): a task of the user's own code named as
module:Class, file.py:Class or an entry point works in every shell (simulate,
graph, sweep, Gymnasium, PettingZoo, the diagram) without a file of the package
edited; a controller of their own runs with --policy module:Class; bad specs are
refused naming what is needed."""
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest

from drake_mfc.cli import main
from drake_mfc.core.errors import ConfigError, PolicyError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "draw_cover"
SMALL = "agents: 12\nsteps: 4\nseed: 0\npolicy: oracle\n"


@pytest.fixture
def userdir(tmp_path, monkeypatch):
    """A folder of the user's: the example's task as an importable module
    ``usertasks`` and as a file, a controller module, and the cwd."""
    shutil.copy(EXAMPLE / "cover_task.py", tmp_path / "usertasks.py")
    shutil.copy(EXAMPLE / "cover_ring.py", tmp_path / "userrules.py")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_module_class_and_file_class_name_the_same_task(userdir):
    from drake_mfc.scenario import Scenario

    (userdir / "a.yaml").write_text("task: usertasks:Coverage\n" + SMALL)
    (userdir / "b.yaml").write_text(f"task: {userdir / 'usertasks.py'}:Coverage\n" + SMALL)
    a, b = Scenario.load(userdir / "a.yaml"), Scenario.load(userdir / "b.yaml")
    assert a.task_obj.name == b.task_obj.name == "coverage"
    assert a.task_obj.__class__.__name__ == "Coverage"


def test_an_entry_point_names_a_task(userdir):
    """A package that declares [drake_mfc.core.tasks] coverage_ep = usertasks:Coverage."""
    from drake_mfc.scenario import Scenario
    from drake_mfc.core.tasks.base import ENTRY_POINT_GROUP

    dist = userdir / "userpkg-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: userpkg\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\ncoverage_ep = usertasks:Coverage\n")
    (userdir / "s.yaml").write_text("task: coverage_ep\n" + SMALL)
    assert Scenario.load(userdir / "s.yaml").task_obj.name == "coverage"


@pytest.mark.parametrize("spec, says", [
    ("nosuchmodule:Task", "an importable module"),
    ("usertasks:Nope", "a name defined in usertasks"),
    ("usertasks:ConfigError", "a frozen dataclass subclass of drake_mfc.core.tasks.Task with a name"),
    ("usertasks:torch", "a frozen dataclass subclass of drake_mfc.core.tasks.Task with a name"),
    ("missing.py:Coverage", "an existing Python file"),
    ("no_such_task", "module:Class or file.py:Class of your own code, or an entry point"),
])
def test_a_bad_task_spec_names_what_is_needed(userdir, spec, says):
    from drake_mfc.scenario import Scenario

    (userdir / "s.yaml").write_text(f"task: {spec}\n" + SMALL)
    with pytest.raises(ConfigError, match=says.replace("(", r"\(").replace(")", r"\)")):
        Scenario.load(userdir / "s.yaml")


def test_the_user_task_in_simulate_graph_and_sweep(userdir, capsys):
    (userdir / "s.yaml").write_text("task: usertasks:Coverage\n" + SMALL)
    assert main(["simulate", "s.yaml", "--c-rep", "0.01", "--out", "sim", "--quiet"]) == 0
    assert (userdir / "sim" / "trajectories.mcap").is_file()
    assert main(["graph", "s.yaml", "-o", "g.dot", "--quiet"]) == 0
    assert "policy_controller" in (userdir / "g.dot").read_text()
    (userdir / "sw.yaml").write_text(textwrap.dedent("""\
        scenario: s.yaml
        grid:
          policy: [oracle, zero, userrules:TowardsRing]
        episodes: 2
        seed: 0
        """))
    assert main(["sweep", "sw.yaml", "--out", "swp", "--workers", "1", "--quiet"]) == 0
    rows = (userdir / "swp" / "results.csv").read_text().splitlines()
    assert len(rows) == 4 and all("userrules:TowardsRing" in r or "oracle" in r or "zero" in r for r in rows[1:])


def test_the_user_task_in_gymnasium_pettingzoo_and_the_diagram(userdir):
    import gymnasium as gym

    import drake_mfc  # noqa: F401
    from drake_mfc.diagram.builder import build_diagram
    from drake_mfc.env.evaluate import evaluate
    from drake_mfc.env.marl import SwarmParallelEnv
    from drake_mfc.scenario import Scenario

    (userdir / "s.yaml").write_text("task: usertasks:Coverage\n" + SMALL)
    env = gym.make("drake_mfc/Swarm-v0", scenario="s.yaml")
    obs, _ = env.reset(seed=0)
    obs2, r, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert obs.shape == obs2.shape and np.isfinite(r)
    par = SwarmParallelEnv(Scenario.load("s.yaml"))
    par.reset(seed=0)
    _, rewards, *_ = par.step({a: par.action_space(a).sample() for a in par.agents})
    assert len(set(rewards.values())) == 1                       # the common reward
    s = Scenario.load("s.yaml")
    d = build_diagram(s).simulate(seed=3)
    e = evaluate(s.with_options(seed=3), episodes=1)
    assert d.episode_return == pytest.approx(float(e.returns[0]), abs=1e-9)   # the diagram and the env agree


def test_a_controller_of_the_users_code(userdir, capsys):
    (userdir / "s.yaml").write_text("task: usertasks:Coverage\n" + SMALL)
    assert main(["evaluate", "s.yaml", "--policy", "userrules:TowardsRing", "--episodes", "2", "--out", "ev",
                 "--quiet"]) == 0
    assert "userrules:TowardsRing" in capsys.readouterr().out
    assert main(["evaluate", "s.yaml", "--policy", "userrules:DecisionRules", "--episodes", "1", "--out", "ev2",
                 "--quiet"]) == 2
    assert "not a subclass of drake_mfc.env.controllers.Controller" in capsys.readouterr().err
    from drake_mfc.env.swarm import SwarmEnv
    from drake_mfc.env.resolve import resolve_controller
    from drake_mfc.scenario import Scenario
    with pytest.raises(PolicyError, match="an importable module"):
        resolve_controller("nosuch_ctrl_mod:X", SwarmEnv(Scenario.load("s.yaml")))
