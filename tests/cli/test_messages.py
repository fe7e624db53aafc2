"""What the command line says: notices, refusals before any work, wording, help
that starts at once, output piped into head (each a rough edge a new user met)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from drake_mfc.cli import main
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.long
def test_plan_out_with_a_wrong_suffix_is_refused_before_planning(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "drake_mfc", "plan", str(ROOT / "diagrams/moving_gaussian_flight.yaml"),
                        "--out", str(tmp_path / "plan.json")], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and ".mcap" in r.stderr and "plan.json" in r.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.long
def test_output_piped_into_head_ends_quietly():
    """drake-mfc info ... --json | head: no BrokenPipeError traceback, exit 0."""
    cmd = (f"{sys.executable} -m drake_mfc info policies/aggregation --json | head -c 20 >/dev/null; "
           "echo rc=${PIPESTATUS[0]}")
    r = subprocess.run(["bash", "-c", cmd], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr, r.stderr
    assert "rc=0" in r.stdout


def test_policy_help_lists_every_kind_of_policy():
    from drake_mfc.cli import build_parser
    from drake_mfc.env.controllers import controller_names

    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    for cmd in ("evaluate", "simulate"):
        text = sub.choices[cmd].format_help()
        for name in controller_names():
            assert name in text, (cmd, name)
        assert "policies/<task>" in text


@pytest.mark.long
def test_help_of_every_command_imports_no_heavy_library():
    """--help must be instant: no torch, pydrake, numba, matplotlib, cflib, POT
    or scipy is imported to print it (benchmarks/startup.py times it)."""
    from drake_mfc.cli import build_parser

    heavy = ("torch", "pydrake", "numba", "matplotlib", "cflib", "ot", "scipy")
    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    probe = ("import sys\nfrom drake_mfc.cli import main\n"
             "try:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
             f"print('HEAVY=' + ','.join(m for m in {heavy!r} if m in sys.modules))\n")
    for args in [["--help"]] + [[c, "--help"] for c in sorted(sub.choices)]:
        r = subprocess.run([sys.executable, "-c", probe, *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("HEAVY=")]
        assert line == ["HEAVY="], (args, line, r.stderr[-500:])


def test_a_policy_on_changed_task_parameters_gets_a_notice(tmp_path, capsys):
    """A shipped policy (compared with the config.yaml beside it) or a new one
    (its header's task_params) on a scenario whose task differs says so once;
    equal parameters, or only the measured reward's target samples, say nothing."""
    from drake_mfc.env import resolve
    from drake_mfc.env.swarm import SwarmEnv
    from drake_mfc.learn import PPOConfig, load_policy, train

    base = Scenario.load(ROOT / "diagrams" / "moving_gaussian.yaml").replace(agents=20)
    resolve._NOTICED.clear()

    def notice(s, policy="policies/moving_gaussian"):
        resolve.resolve_controller(policy, SwarmEnv(s))
        return capsys.readouterr().err

    assert notice(base) == ""
    changed = base.replace(task_params={**base.to_dict()["task_params"], "period": 30.0})
    err = notice(changed)
    assert "trained with other task parameters" in err and "period: 50.0 -> 30.0" in err
    assert notice(changed) == ""                                             # once per policy and change
    assert notice(base.replace(task_params={**base.to_dict()["task_params"], "target_samples": 50})) == ""

    s = Scenario(task="aggregation", agents=10, steps=5, name="aggregation")
    cfg = PPOConfig(steps=200, train_batch=200, num_envs=4, minibatch=50, sgd_iters=1, hidden=(8,))
    train(s, cfg, tmp_path / "run", progress=False, eval_every=0)
    lone = tmp_path / "lone.safetensors"                                     # no config.yaml beside it
    lone.write_bytes((tmp_path / "run" / "policy.safetensors").read_bytes())
    assert load_policy(lone).header["task_params"] == {"move_cost": 0.3}
    assert notice(s, str(lone)) == ""
    assert "move_cost: 0.3 -> 1.0" in notice(s.replace(task_params={"move_cost": 1.0}), str(lone))


def test_evaluate_refuses_an_output_path_that_is_a_file_before_any_work(tmp_path, capsys):
    f = tmp_path / "README.md"
    f.write_text("keep me")
    assert main(["evaluate", "diagrams/formation.yaml", "--out", str(f), "--quiet"]) == 2
    assert "is a file" in capsys.readouterr().err and f.read_text() == "keep me"
    assert main(["simulate", "diagrams/formation.yaml", "--out", str(f), "--quiet"]) == 2


@pytest.mark.long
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


@pytest.mark.long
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


# -- issue 34, section 5: messages that never mislead ----------------------------------------
@pytest.mark.parametrize("out", ["/proc/drake-mfc-x/run", "/sys/drake-mfc-x", "/proc"])   # /proc: there, unwritable
@pytest.mark.parametrize("command", ["evaluate", "simulate", "plan"])
def test_an_out_that_cannot_be_made_is_refused_before_any_work(tmp_path, capsys, monkeypatch, command, out):
    """As root, os.access says /proc and /sys are writable: the folder is made
    and written to, for real, before anything is computed (exit 2, the option named)."""
    import drake_mfc.diagram.builder
    import drake_mfc.env.evaluate
    import drake_mfc.flight.planning.plan as plan_mod

    def no_work(*a, **k):
        raise AssertionError("work started before --out was checked")

    monkeypatch.setattr(drake_mfc.env.evaluate, "evaluate", no_work)
    monkeypatch.setattr(drake_mfc.diagram.builder, "build_diagram", no_work)
    monkeypatch.setattr(plan_mod, "make_plan", no_work)
    scenario = ROOT / ("diagrams/moving_gaussian_flight.yaml" if command == "plan" else "diagrams/aggregation.yaml")
    target = out + "/p.mcap" if command == "plan" else out
    assert main([command, str(scenario), "--out", target, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "cannot write there" in err and out.split("/")[1] in err


def test_checking_an_out_folder_leaves_nothing_behind(tmp_path):
    from drake_mfc.cli._common import check_out_dir
    from drake_mfc.core.errors import DrakeMfcError

    check_out_dir(tmp_path / "a" / "b" / "c")                 # writable: checked by writing, then removed again
    assert not (tmp_path / "a").exists()
    (tmp_path / "f").write_text("x")
    with pytest.raises(DrakeMfcError, match="is a file"):
        check_out_dir(tmp_path / "f" / "sub")
    assert (tmp_path / "f").read_text() == "x"


@pytest.mark.parametrize("kind", ["scenario", "arena", "fleet"])
def test_a_yaml_value_error_names_the_file_and_the_key(tmp_path, kind):
    from drake_mfc.core.errors import ConfigError
    from drake_mfc.flight.config import Arena, Fleet

    f = tmp_path / f"my_{kind}.yaml"
    if kind == "scenario":
        f.write_text("task: formation\nagents: -3\n")
        load, key = Scenario.load, "agents"
    elif kind == "arena":
        f.write_text("takeoff:\n  height: -1\n")
        load, key = Arena.load, "takeoff.height"
    else:
        f.write_text((ROOT / "flight/crazyflies.yaml").read_text().replace("initial_position: [", "initial_position: [abc, ", 1))
        load, key = Fleet.load, "robots.cf01.initial_position"
    with pytest.raises(ConfigError) as e:
        load(f)
    assert str(e.value).startswith(f"{f}: {key}: got ") and e.value.field == key and e.value.file == str(f)


def test_a_policy_for_another_task_is_refused_without_a_notice_that_it_runs(capsys):
    rc = main(["evaluate", str(ROOT / "diagrams/aggregation.yaml"), "--policy", "policies/formation", "--quiet",
               "--episodes", "1", "--out", "/tmp/never-written"])
    err = capsys.readouterr().err
    assert rc == 2 and "formation" in err and "notice" not in err and "runs" not in err


def test_the_training_banner_states_what_runs(tmp_path, capsys):
    """--init none over a preset that clones the rules: the banner says none, not rules."""
    from drake_mfc.cli.train import _CLONING, _banner, ppo_options
    from drake_mfc.learn import PPOConfig

    hyper = ppo_options()
    args = types_namespace({field: None for _, field, _, _ in hyper} | {"init": "none", "lr": 1e-3})
    preset_kw = {"lr": 3e-4, "init": "rules", "init_episodes": 64}
    cfg = PPOConfig(**{**preset_kw, "init": "none", "lr": 1e-3})
    text = _banner("shipped", preset_kw, cfg, args, hyper)
    assert "init none (given; the preset's rules)" in text and "init rules" not in text
    assert "lr 0.001 (given; the preset's 0.0003)" in text and "init_episodes" not in text and "init_episodes" in _CLONING
    plain = _banner("shipped", preset_kw, PPOConfig(**preset_kw), types_namespace({f: None for _, f, _, _ in hyper}),
                    hyper)
    assert "init rules" in plain and "init_episodes 64" in plain and "given" not in plain


def types_namespace(d):
    import argparse
    return argparse.Namespace(**d)


def test_an_emulated_drone_that_never_rose_is_not_said_to_have_landed():
    from drake_mfc.flight.twin.emulator import EmulatedCrazyflie

    d = EmulatedCrazyflie("cf01", None)
    assert d.summary()["state"] == "on the ground (never took off)"
    d.has_flown = True
    assert d.summary()["state"] == "landed"


def test_an_aborted_flight_reports_its_tracking_only_up_to_the_abort():
    """After Ctrl-C the drones land off their plan: that is no tracking error of it."""
    import numpy as np

    from drake_mfc.flight.lab.phases import FlightLog, tracking_error
    from drake_mfc.flight.planning.poly import NCOEF, PiecewisePoly

    c = np.zeros((2, 4, NCOEF))
    c[:, 2, 0] = 1.0                                           # hover at 1 m for 2 x 5 s
    plan = types_namespace({"polys": {"cf01": PiecewisePoly(np.array([5.0, 5.0]), c)}})
    t = np.arange(0, 10, 0.5)
    z = np.where(t <= 4.0, 1.0, 1.0 - 0.3 * (t - 4.0))         # aborted at 4 s, then coming down
    samples = {"cf01": np.stack([t, 0 * t, 0 * t, z, 4 + 0 * t], axis=1)}
    whole = tracking_error(plan, FlightLog(samples=samples))
    cut = tracking_error(plan, FlightLog(samples=samples, aborted_at={"cf01": 4.0}))
    assert whole["cf01"][:, 1].max() > 1.0 and cut["cf01"][:, 1].max() == 0.0 and cut["cf01"][-1, 0] == 4.0
    before = tracking_error(plan, FlightLog(samples=samples, aborted_at={"cf01": -1.0}))
    assert len(before["cf01"]) == 0


@pytest.mark.long(8)
def test_a_fleet_that_does_not_answer_gets_a_summary_not_cflibs_tracebacks(tmp_path, capsys, default_plan, udp_ports):
    """Nothing listens on the fleet's loopback ports: one summary on the console,
    cflib's tracebacks in a file it names, and the hint to emulate."""
    import yaml

    from drake_mfc.flight.formats.planfile import write_plan

    base = udp_ports(len(default_plan.names))
    doc = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    for i, n in enumerate(default_plan.names):
        doc["robots"][n]["uri"] = f"udp://127.0.0.1:{base + i}"
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump(doc))
    plan = tmp_path / "p.mcap"
    write_plan(default_plan, plan)
    rc = main(["upload", str(plan), "--fleet", str(fleet), "--connect-timeout", "1", "--retries", "0", "--quiet",
               "--toc-cache", str(tmp_path / "toc")])
    out = capsys.readouterr()
    assert rc == 1 and "Traceback" not in out.err + out.out
    assert f"are in {tmp_path / 'p.cflib.log'}" in out.err and "--emulate" in out.err
    assert "Traceback" in (tmp_path / "p.cflib.log").read_text()


# -- fly: what a new user meets (issue 47) -------------------------------------------------
def _fleet3(tmp_path) -> Path:
    import yaml

    root = Path(__file__).resolve().parents[2]
    d = yaml.safe_load((root / "flight/crazyflies.yaml").read_text())
    d["robots"] = dict(list(d["robots"].items())[:3])
    f = tmp_path / "fleet.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    return f


def _no_connect(monkeypatch):
    """Any attempt to reach a drone fails the test: the refusals below come before connecting."""
    import drake_mfc.flight.lab.upload as U

    def connect(*a, **k):
        raise AssertionError("connected before refusing")
    monkeypatch.setattr(U, "upload", connect)


def test_fly_refuses_a_garbage_policy_before_connecting(tmp_path, capsys, monkeypatch):
    _no_connect(monkeypatch)
    bad = tmp_path / "policy.safetensors"
    bad.write_bytes(b"not a policy at all")
    assert main(["fly", "formation", "--fleet", str(_fleet3(tmp_path)), "--policy", str(bad), "--start"]) == 2
    assert "policy" in capsys.readouterr().err.lower()


def test_fly_refuses_a_flown_log_it_cannot_write_before_connecting(tmp_path, capsys, monkeypatch):
    _no_connect(monkeypatch)
    fleet = str(_fleet3(tmp_path))
    (tmp_path / "file").write_text("x")
    assert main(["fly", "formation", "--fleet", fleet, "--start", "--flown", str(tmp_path / "file/sub/f.mcap")]) == 2
    assert "--flown" in capsys.readouterr().err
    kept = tmp_path / "kept.mcap"
    kept.write_bytes(b"an earlier flight")
    assert main(["fly", "formation", "--fleet", fleet, "--start", "--flown", str(kept)]) == 2
    assert "exists" in capsys.readouterr().err and kept.read_bytes() == b"an earlier flight"
    assert main(["fly", "formation", "--fleet", fleet, "--start", "--flown", str(tmp_path / "f.txt")]) == 2


def test_fly_rehearsal_writes_its_own_log_name():
    from types import SimpleNamespace

    from drake_mfc.cli.fly import _flight_dir

    assert _flight_dir(SimpleNamespace(flown=None, rehearse=True, scenario="formation")) == \
        Path("flight/plans/formation.closed.rehearsal.mcap")
    assert _flight_dir(SimpleNamespace(flown=None, rehearse=False, scenario="diagrams/formation.yaml")) == \
        Path("flight/plans/formation.closed.mcap")


def test_ctrl_c_between_set_up_and_arming_still_prints_the_json(tmp_path, capsys, monkeypatch):
    import drake_mfc.flight.lab.upload as U

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(U, "upload", interrupted)
    monkeypatch.chdir(tmp_path)
    assert main(["fly", "formation", "--fleet", str(_fleet3(tmp_path)), "--start", "--json"]) == 130
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] is False and doc["outcome"] == "interrupted" and "Ctrl-C" in doc["error"]
