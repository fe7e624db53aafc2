"""Rough edges a new user met (issue 22 section 3), each pinned."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_gymnasium_keyword_typo_names_the_allowed_keywords():
    import gymnasium as gym

    import drake_mfc  # noqa: F401  (registers the ids)

    with pytest.raises(TypeError, match=r"unknown keyword argument\(s\) agnets; allowed: task, scenario, agents"):
        gym.make("drake_mfc/Aggregation-v0", agnets=30)
    from drake_mfc.gym_env import MFCEnv
    with pytest.raises(TypeError, match="render_mode, info_positions"):
        MFCEnv("aggregation", rendermode="rgb_array")


def test_output_piped_into_head_ends_quietly():
    """drake-mfc info ... --json | head: no BrokenPipeError traceback, exit 0."""
    cmd = (f"{sys.executable} -m drake_mfc info policies/aggregation --json | head -c 20 >/dev/null; "
           "echo rc=${PIPESTATUS[0]}")
    r = subprocess.run(["bash", "-c", cmd], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr, r.stderr
    assert "rc=0" in r.stdout


def test_policy_help_lists_every_kind_of_policy():
    from drake_mfc.cli import build_parser
    from drake_mfc.controllers import controller_names

    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    for cmd in ("evaluate", "simulate"):
        text = sub.choices[cmd].format_help()
        for name in controller_names():
            assert name in text, (cmd, name)
        assert "policies/<task>" in text


def test_a_run_interrupted_before_its_first_checkpoint_can_start_again(tmp_path):
    from drake_mfc.errors import DrakeMfcError
    from drake_mfc.learn import PPOConfig, train
    from drake_mfc.learn.run import existing_run, resume_settings
    from drake_mfc.scenario import Scenario

    out = tmp_path / "run"
    out.mkdir()
    (out / "config.yaml").write_text("command: drake-mfc train ...\n")     # all an early interrupt leaves
    assert existing_run(out) == []
    with pytest.raises(DrakeMfcError, match="stopped before its first checkpoint; start it again without --resume"):
        resume_settings(out)
    s = Scenario(task="aggregation", agents=10, steps=5, name="aggregation")
    cfg = PPOConfig(steps=200, train_batch=200, num_envs=4, minibatch=50, sgd_iters=1, hidden=(8,))
    train(s, cfg, out, progress=False, eval_every=0)                       # no --overwrite needed
    assert existing_run(out) == ["policy.safetensors", "progress.csv", "checkpoint.safetensors", "config.yaml"]
    with pytest.raises(DrakeMfcError, match="already holds a training run"):
        train(s, cfg, out, progress=False, eval_every=0)


def test_a_separation_refusal_says_what_would_fix_it():
    from drake_mfc.flight.config import Arena
    from drake_mfc.flight.planning.plan import Check, remedies

    arena = Arena.load(ROOT / "flight/arena.yaml")
    bad = Check("separation", 0.2, arena.separation_horizontal, "cf1-cf2", 3.0, False)
    hint = remedies([bad], arena, c_rep=0.03)
    assert len(hint) == 1 and "avoidance.c_rep, now 0.03" in hint[0] and "initial_position" in hint[0]
    assert f"separation.horizontal (now {arena.separation_horizontal:g} m)" in hint[0]
    for name in ("flown_separation", "separation_budget"):
        assert remedies([Check(name, 0.2, 0.3, "cf1-cf2", 3.0, False)], arena)
    assert remedies([Check("speed", 2.0, 1.0, "cf1", 3.0, False)], arena) == []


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
    from drake_mfc import resolve
    from drake_mfc.env import SwarmEnv
    from drake_mfc.learn import PPOConfig, load_policy, train
    from drake_mfc.scenario import Scenario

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


def test_a_failing_plan_is_refused_with_what_would_fix_it(tmp_path, capsys):
    """The whole path: drake-mfc plan on an arena whose separation the planned
    swarm cannot keep (0.48 m; its closest pair is 0.459 m) exits 2, names the
    pair and the remedy, and writes no file."""
    from drake_mfc.cli import main

    arena = (ROOT / "flight" / "arena.yaml").read_text().replace("horizontal: 0.3 ", "horizontal: 0.48 ")
    assert "horizontal: 0.48 " in arena
    (tmp_path / "arena.yaml").write_text(arena)
    out = tmp_path / "p.mcap"
    rc = main(["plan", str(ROOT / "diagrams" / "moving_gaussian_flight.yaml"), "--arena", str(tmp_path / "arena.yaml"),
               "--fleet", str(ROOT / "flight" / "crazyflies.yaml"), "--epochs", "20", "--no-check", "--out", str(out),
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "nothing was written" in err and "separation: cf07-cf08" in err and "limit >= 0.48 m" in err
    assert "to keep the drones further apart" in err and "now 0.48 m" in err and "avoidance.c_rep, now 0.03" in err
    assert not out.exists() and not out.with_suffix(".png").exists()
