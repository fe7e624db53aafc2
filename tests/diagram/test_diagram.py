"""The Drake diagram against the batched environment, its event ordering, and its exports."""
import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zygote
import torch

from drake_mfc.diagram.builder import build_diagram, simulate
from drake_mfc.core.errors import PolicyError
from drake_mfc.env.evaluate import evaluate
from drake_mfc.diagram.export import agent_names, read_trajectories_mcap
from drake_mfc.learn import PPOConfig, Trainer, save_policy
from drake_mfc.scenario import Scenario
from drake_mfc.diagram.systems import PotentialFieldAvoidance
from drake_mfc.core.tasks import task_names

ROOT = Path(__file__).resolve().parents[2]


def _policy_file(scn, path):
    t = Trainer(scn, PPOConfig(hidden=(16,), num_envs=1, train_batch=10))
    save_policy(path, t.policy, {"mode": "mfc", "task": scn.task})
    return str(path)


def _check_agreement(scn, seed, episodes=2):
    scn = scn.replace(seed=seed)          # (open loop: the rules' rollout seed derives from it)
    ev = evaluate(scn, episodes=episodes, batch_size=episodes, progress=False)
    sd = build_diagram(scn)
    for k in range(episodes):
        r = sd.simulate(seed + k)
        assert r.rewards.sum() == pytest.approx(ev.returns[k], abs=1e-9)
        assert r.min_distance == pytest.approx(ev.min_distances[k], abs=1e-9)
        if k == 0:
            np.testing.assert_allclose(r.positions, ev.rollout["positions"], rtol=0, atol=1e-9)
            np.testing.assert_allclose(r.moves, ev.rollout["moves"], rtol=0, atol=1e-9)
            np.testing.assert_allclose(r.rewards, ev.rollout["rewards"], rtol=0, atol=1e-9)
            for key, val in r.record.items():
                np.testing.assert_allclose(val, ev.rollout[key], rtol=0, atol=1e-9)


@pytest.mark.parametrize("avoid", [False, True], ids=["no-avoidance", "avoidance"])
@pytest.mark.parametrize("task", task_names())
def test_diagram_agrees_with_environment_closed_loop(small, tmp_path, task, avoid):
    scn = small(task, agents=12, steps=4)
    if avoid:
        scn = scn.with_options(c_rep=0.05)
    for policy in ("oracle", "random", _policy_file(scn, tmp_path / "p.safetensors")):
        _check_agreement(scn.replace(policy=policy), seed=5)


def test_diagram_agrees_with_environment_binwise_slots_policy():
    """The shipped binwise task-slots policy runs in the Drake diagram exactly as
    in the batched environment (epochs with tasks included)."""
    scn = Scenario.load(ROOT / "diagrams/task_allocation_slots.yaml").replace(agents=30, steps=12)
    scn = scn.replace(policy="policies/task_allocation_slots", seed=3)
    assert evaluate(scn, episodes=1, progress=False).rollout["tasks"][..., 3].sum() > 5    # tasks were active
    _check_agreement(scn, seed=3)


@pytest.mark.parametrize("avoid", [False, True], ids=["no-avoidance", "avoidance"])
@pytest.mark.parametrize("task", [t for t in task_names() if t != "task_allocation"])
def test_diagram_agrees_with_environment_open_loop(small, tmp_path, task, avoid):
    scn = small(task, agents=12, steps=4, open_loop_agents=200)
    if avoid:
        scn = scn.with_options(c_rep=0.05)
    for policy in ("random", _policy_file(scn, tmp_path / "p.safetensors")):
        _check_agreement(scn.replace(policy=policy, control="open_loop"), seed=2)


def test_noise_and_3d_agree(small):
    from drake_mfc.scenario import Noise
    from drake_mfc.core.space import Space

    scn = small("aggregation", agents=10, steps=3, noise=Noise((0.05, 0.02)), policy="random")
    _check_agreement(scn, seed=1)
    _check_agreement(scn.with_options(c_rep=0.02), seed=1)
    s3 = small("aggregation", agents=10, steps=3, policy="random", space=Space(low=(-2, -2, -2), high=(2, 2, 2)),
               noise=Noise((0.0, 0.0, 0.0)))
    _check_agreement(s3.with_options(c_rep=0.02), seed=1)


def test_substep_sees_targets_of_the_same_epoch(small):
    """Event order: with avoidance the plant's first substep after epoch k must
    fly to the targets decided at epoch k (one plain loop reproduces it)."""
    from drake_mfc.core import dynamics
    from drake_mfc.core.avoidance import fly_epoch
    from drake_mfc.core.rng import Stream, uniform
    from drake_mfc.core.rules import DecisionRules, draw_moves

    scn = small("aggregation", agents=6, steps=2, policy="random").with_options(c_rep=0.1)
    r = simulate(scn, seed=4)
    seeds = torch.tensor([4])
    x = dynamics.initial_positions(seeds, 6, scn.space, scn.avoidance)
    for t in range(2):
        a = 2 * uniform(seeds, Stream.CONTROLLER, t, (144,)) - 1
        u = draw_moves(DecisionRules.from_raw(a, scn.space), x, seeds, t, scn.space)
        xhat = dynamics.targets(x, u, seeds, t, scn.space)
        x, _ = fly_epoch(x, xhat, scn.avoidance, scn.space)
        np.testing.assert_allclose(r.positions[t + 1], x[0].numpy(), rtol=0, atol=1e-12)
    # with the hold sampling at the same instant as the controller the targets would lag an epoch
    assert np.abs(r.positions[1] - r.positions[0]).max() > 1e-3


def test_swapping_the_avoidance_subsystem(small):
    scn = small("formation", agents=10, steps=3, policy="oracle").with_options(c_rep=0.0)

    class NoRepulsion(PotentialFieldAvoidance):
        pass

    sd = build_diagram(scn, avoidance_system=NoRepulsion(10, scn.space, scn.avoidance))
    assert "potential_field_avoidance" in sd.systems
    a = sd.simulate(1)
    b = simulate(scn, seed=1)
    np.testing.assert_allclose(a.positions, b.positions, atol=0)
    # the parameters live in the context: a stronger field changes the run
    ctx = sd.diagram.CreateDefaultContext()
    av = sd.systems["potential_field_avoidance"]
    av.set_parameters(av.GetMyMutableContextFromRoot(ctx), c_rep=0.5)
    c = sd.simulate(1, context=ctx)
    assert np.abs(c.positions - a.positions).max() > 1e-3


def test_open_loop_refuses_oracle(small):
    scn = small("formation", agents=10, steps=3, policy="oracle", control="open_loop")
    with pytest.raises(PolicyError, match="no decision rules"):
        build_diagram(scn)


def _run(*args, timeout=600):
    return subprocess.run(zygote.command(["-m", "drake_mfc", *args]), capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.mark.long
def test_simulate_cli_writes_readable_mcap(tmp_path):
    out = tmp_path / "run"
    p = _run("simulate", "diagrams/moving_gaussian.yaml", "--agents", "15", "--episodes", "2", "--seed", "7",
             "--quiet", "--out", str(out))
    assert p.returncode == 0, p.stderr
    for name in ("metrics.json", "rollout.npz", "trajectories.mcap", "snapshots.png", "scenario.yaml"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 2 and m["seed"] == 7 and m["agents"] == 15
    ro = np.load(out / "rollout.npz")
    assert ro["positions"].shape == (101, 15, 2) and ro["target_samples"].shape == (100, 300, 2)
    # read back with mcap + mcap-ros2-support only (no ROS)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(out / "trajectories.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        topics = sorted(c.topic for c in summary.channels.values())
        assert schemas == {"geometry_msgs/msg/PoseStamped"}
        assert topics == sorted(f"/{n}/pose" for n in agent_names(15))
        assert summary.statistics.message_count == 15 * 101
        times = sorted({m.log_time for _, _, m in reader.iter_messages()})
    assert times[0] == 0 and times[1] == 2_000_000_000 and len(times) == 101
    traj, meta = read_trajectories_mcap(out / "trajectories.mcap")
    assert meta["seed"] == "7" and "moving_gaussian" in meta["scenario"]
    np.testing.assert_allclose(traj["agent_003"][:, :2], ro["positions"][:, 3], atol=0)


@pytest.mark.long
def test_simulate_cli_errors(tmp_path):
    p = _run("simulate", "diagrams/formation.yaml", "--open-loop", "--policy", "oracle", "--out", str(tmp_path))
    assert p.returncode == 2 and "no decision rules" in p.stderr and "Traceback" not in p.stderr
    p = _run("simulate", "diagrams/formation.yaml", "--policy", str(tmp_path / "nope.safetensors"))
    assert p.returncode == 2 and "nope.safetensors" in p.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.long(16)
def test_graph_cli(tmp_path):
    p = _run("graph", "diagrams/task_allocation.yaml", "--c-rep", "0.01", "-o", str(tmp_path / "g.dot"))
    assert p.returncode == 0, p.stderr
    dot = (tmp_path / "g.dot").read_text()
    for name in ("swarm_plant", "policy_controller", "zero_order_hold", "potential_field_avoidance",
                 "task_source", "reward_meter", "velocities", "histogram", "targets"):
        assert name in dot, name
    if shutil.which("dot"):
        p = _run("graph", "diagrams/formation.yaml", "-o", str(tmp_path / "g.svg"))
        assert p.returncode == 0, p.stderr
        assert (tmp_path / "g.svg").read_text().lstrip().startswith("<?xml")
    p = _run("graph", "diagrams/formation.yaml", "-o", str(tmp_path / "g.pdf"))
    assert p.returncode == 2 and ".dot, .svg, .png" in p.stderr


def test_graph_without_dot_says_how_to_install(tmp_path, monkeypatch):
    from drake_mfc import cli
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert cli.main(["graph", str(ROOT / "diagrams/formation.yaml"), "-o", str(tmp_path / "g.svg")]) == 2
    assert not (tmp_path / "g.svg").exists()


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


@pytest.mark.long(13)
@pytest.mark.skipif(_chromium() is None, reason="needs Chromium (scripts/setup.sh installs it)")
def test_meshcat_replay_renders_offline_in_headless_chromium(tmp_path):
    p = _run("simulate", "diagrams/formation.yaml", "--agents", "12", "--html", "--quiet", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    page = tmp_path / "replay.html"
    html = page.read_text()
    assert "<script" in html and "http://" not in html.split("<script", 1)[0]
    shot = tmp_path / "shot.png"
    # no network at all: every host name fails to resolve
    cmd = [_chromium(), "--headless=new", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
           "--use-angle=swiftshader", "--host-resolver-rules=MAP * ~NOTFOUND", "--window-size=640,480",
           "--virtual-time-budget=6000", f"--screenshot={shot}", page.as_uri()]
    subprocess.run(cmd, capture_output=True, timeout=120)
    from PIL import Image
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    blue = (img[..., 2] > 140) & (img[..., 0] < 90) & (img[..., 1] < 140)     # the agents' spheres
    assert blue.sum() > 50
    assert img.reshape(-1, 3).std(axis=0).mean() > 10                          # not a blank page


@pytest.mark.long
def test_example_script_runs(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "examples" / "build_and_simulate.py"), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert "return" in p.stdout and (tmp_path / "formation.dot").is_file()
    assert (tmp_path / "formation.svg").is_file() == bool(shutil.which("dot"))


@pytest.mark.parametrize("task", ["aggregation", "formation"])
def test_diagram_agrees_with_environment_with_speed_limit(small, task):
    scn = small(task, agents=15, steps=3).with_options(c_rep=0.05, max_speed=0.2)
    _check_agreement(scn.replace(policy="oracle"), seed=1)
    ev = evaluate(scn.replace(policy="oracle", seed=1), episodes=1, progress=False)
    r = build_diagram(scn.replace(policy="oracle")).simulate(1)
    assert r.max_step == pytest.approx(ev.max_steps[0], rel=1e-12)
    assert r.max_step_ratio == pytest.approx(ev.max_ratios[0], rel=1e-12)
    assert r.max_step <= scn.avoidance.h * 0.2 + 1e-12


def test_substep_logging_and_initial_positions(small):
    scn = small("aggregation", agents=4, steps=2).with_options(c_rep=0.01)
    x0 = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [-0.5, -0.5]])
    r = build_diagram(scn, log_substeps=True).simulate(0, initial_positions=x0)
    h = scn.avoidance.h
    assert r.substep_positions.shape[1:] == (4, 2)
    np.testing.assert_allclose(r.positions[0], x0)
    np.testing.assert_allclose(r.substep_positions[0], x0)
    j = np.rint(r.substep_times / h).astype(int)
    assert set(range(0, 2 * scn.avoidance.substeps + 1)) <= set(j.tolist())
    last = {int(k): i for i, k in enumerate(j)}
    for k in range(3):                 # the substep log at epoch boundaries is the epoch log
        np.testing.assert_allclose(r.substep_positions[last[k * scn.avoidance.substeps]], r.positions[k], atol=1e-12)


def test_meshcat_replay_does_not_announce_a_server(caplog):
    from drake_mfc.diagram.export import meshcat_html
    from drake_mfc.scenario import Scenario
    s = Scenario(task="aggregation", agents=3, steps=2)
    with caplog.at_level(logging.INFO, logger="drake"):
        html = meshcat_html(np.zeros((3, 3, 2)), s)
    assert "<html" in html.lower()
    assert not any("listening" in r.getMessage().lower() for r in caplog.records)
