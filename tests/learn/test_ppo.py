"""PPO pieces against hand-computed values, policy files, training runs."""
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zygote
import torch

from drake_mfc.env.swarm import SwarmEnv
from drake_mfc.core.errors import ConfigError, PolicyError
from drake_mfc.env.evaluate import evaluate, resolve_controller
from drake_mfc.learn import (
    PPOConfig,
    Trainer,
    gae,
    load_policy,
    ppo_loss,
    save_policy,
    standardize,
    train,
    update_kl_coeff,
)
from drake_mfc.learn.networks import GaussianPolicy
from drake_mfc.learn.run import read_progress

LOG2PI = math.log(2 * math.pi)


def test_loss_matches_hand_computation():
    # two samples, one action dimension; the new policy moved its mean to 0.5
    mean = torch.tensor([[0.5], [0.5]], requires_grad=True)
    log_std = torch.zeros(2, 1, requires_grad=True)
    old_mean, old_log_std = torch.zeros(2, 1), torch.zeros(2, 1)
    actions = torch.tensor([[1.0], [-1.0]])
    old_logp = -0.5 * actions[:, 0] ** 2 - 0.5 * LOG2PI
    adv = torch.tensor([1.0, -2.0])
    values = torch.tensor([0.0, 5.0], requires_grad=True)
    targets = torch.tensor([3.0, 0.0])
    t = ppo_loss(mean, log_std, old_mean, old_log_std, actions, old_logp, adv, values, targets,
                 kl_coeff=0.2, clip=0.2, vf_clip=10.0)
    # ratios exp(0.375) = 1.455 (clipped to 1.2 for A > 0) and exp(-0.625) = 0.535
    # (A < 0: min(-2 * 0.535, -2 * 0.8) = -1.6); KL(N(0,1) || N(0.5,1)) = 0.125;
    # squared value errors 9 and 25 -> 9 and 10 (clamped)
    t = type(t)(*(x if x is t.total else x.detach() for x in (t.total, t.policy, t.value, t.kl, t.entropy)))
    assert float(t.policy) == pytest.approx((-1.2 + 1.6) / 2)
    assert float(t.kl) == pytest.approx(0.125)
    assert float(t.value) == pytest.approx(9.5)
    assert float(t.entropy) == pytest.approx(0.5 * (1 + LOG2PI))
    assert float(t.total.detach()) == pytest.approx(((-1.2 + 0.2 * 0.125 + 9) + (1.6 + 0.2 * 0.125 + 10)) / 2)
    t.total.backward()
    # the clamped value error passes no gradient; the unclamped one 2 (V - target) / 2
    assert values.grad.tolist() == pytest.approx([-3.0, 0.0])
    # both ratios are clipped, so only the KL term moves the mean: d/dm 0.2*(m^2/2)/2 per sample
    assert mean.grad[:, 0].tolist() == pytest.approx([0.2 * 0.5 / 2, 0.2 * 0.5 / 2])


def test_unclipped_ratio_passes_the_advantage_gradient():
    mean = torch.tensor([[0.05]], requires_grad=True)
    t = ppo_loss(mean, torch.zeros(1, 1), torch.zeros(1, 1), torch.zeros(1, 1), torch.tensor([[1.0]]),
                 torch.tensor([-0.5 - 0.5 * LOG2PI]), torch.tensor([2.0]), torch.tensor([0.0]),
                 torch.tensor([0.0]), kl_coeff=0.0, clip=0.2, vf_clip=10.0)
    t.total.backward()
    ratio = math.exp(-0.5 * 0.95 ** 2 + 0.5)
    assert float(t.policy.detach()) == pytest.approx(-2 * ratio)
    assert float(mean.grad) == pytest.approx(-2 * ratio * 0.95)      # d ratio / dm = ratio (a - m)


def test_kl_coefficient_adaptation():
    assert update_kl_coeff(0.2, 0.021, 0.01) == pytest.approx(0.3)
    assert update_kl_coeff(0.2, 0.02, 0.01) == pytest.approx(0.2)     # not above 2 x target
    assert update_kl_coeff(0.2, 0.0049, 0.01) == pytest.approx(0.1)
    assert update_kl_coeff(0.2, 0.005, 0.01) == pytest.approx(0.2)
    assert update_kl_coeff(0.2, 0.01, 0.01) == pytest.approx(0.2)


def test_gae_with_truncation_and_fragment_cut():
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[10.0], [20.0], [30.0]])
    nv = torch.tensor([[20.0], [100.0], [40.0]])      # step 1 ended an episode whose last state is worth 100
    cuts = torch.tensor([[False], [True], [False]])
    adv, tgt = gae(r, v, nv, cuts, gamma=0.5, lam=1.0)
    # deltas 1 + 10 - 10 = 1, 2 + 50 - 20 = 32, 3 + 20 - 30 = -7; no carry across the cut
    assert adv[:, 0].tolist() == pytest.approx([1 + 0.5 * 32, 32, -7])
    assert tgt[:, 0].tolist() == pytest.approx([27, 52, 23])
    adv, _ = gae(r, v, nv, cuts, gamma=0.5, lam=0.5)
    assert adv[:, 0].tolist() == pytest.approx([1 + 0.25 * 32, 32, -7])


def test_advantage_standardisation():
    x = torch.tensor([1.0, 2.0, 3.0, 6.0])
    z = standardize(x)
    assert float(z.mean()) == pytest.approx(0.0, abs=1e-12)
    assert float(z.std(unbiased=False)) == pytest.approx(1.0)
    assert standardize(torch.full((5,), 3.0)).abs().max() == 0       # std floored at 1e-4


def test_config_validation():
    with pytest.raises(ConfigError, match="mode"):
        PPOConfig(mode="ppo")
    with pytest.raises(ConfigError, match="lr"):
        PPOConfig(lr=0)
    with pytest.raises(ConfigError, match="gamma"):
        PPOConfig(gamma=1.5)
    with pytest.raises(ConfigError, match="hidden"):
        PPOConfig(hidden=())
    assert PPOConfig.from_dict(PPOConfig().to_dict()) == PPOConfig()


def _tiny(**kw):
    base = dict(steps=400, train_batch=200, num_envs=4, minibatch=50, sgd_iters=2, hidden=(16, 16), lr=3e-4,
                checkpoint_every=1)
    base.update(kw)
    return PPOConfig(**base)


@pytest.mark.long
@pytest.mark.parametrize("mode", ["mfc", "marl"])
def test_training_is_deterministic_and_resumes_exactly(small, tmp_path, mode):
    s = small("aggregation", agents=10, steps=30)
    a = train(s, _tiny(mode=mode), tmp_path / "a", progress=False)
    train(s, _tiny(mode=mode, steps=200), tmp_path / "b", progress=False)
    b = train(s, _tiny(mode=mode), tmp_path / "b", resume=True, progress=False)
    for (k, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert torch.equal(x, y), k
    ra, rb = read_progress(tmp_path / "a" / "progress.csv"), read_progress(tmp_path / "b" / "progress.csv")
    assert [r["mean_return"] for r in ra] == [r["mean_return"] for r in rb]
    assert [r["kl"] for r in ra] == [r["kl"] for r in rb]
    assert len(ra) == 2 and ra[-1]["steps"] == 400
    for name in ("policy.safetensors", "progress.csv", "curve.png", "config.yaml", "checkpoint.safetensors"):
        assert (tmp_path / "a" / name).is_file()


@pytest.mark.long
def test_curve_is_redrawn_at_most_every_interval_and_always_at_the_end(small, tmp_path, monkeypatch):
    """A checkpoint every batch, five batches: with the interval at 0 every
    checkpoint redraws the curve; with it out of reach only the first and the
    last do, and the last one draws every row."""
    import drake_mfc.learn.run as run_mod

    drawn = []
    real = run_mod.curve_figure

    def counting(rows, title):
        drawn.append(len(rows))
        return real(rows, title)

    monkeypatch.setattr(run_mod, "curve_figure", counting)
    s = small("aggregation", agents=10, steps=30)
    cfg = _tiny(steps=1000, checkpoint_every=1)
    monkeypatch.setattr(run_mod, "CURVE_EVERY_S", 0.0)
    train(s, cfg, tmp_path / "a", progress=False, eval_every=0)
    assert drawn == [1, 2, 3, 4, 5]
    drawn.clear()
    monkeypatch.setattr(run_mod, "CURVE_EVERY_S", 1e9)
    train(s, cfg, tmp_path / "b", progress=False, eval_every=0)
    assert drawn == [1, 5]
    assert len(read_progress(tmp_path / "b" / "progress.csv")) == 5


def test_resume_refuses_changed_settings(small, tmp_path):
    s = small("aggregation", agents=10, steps=30)
    train(s, _tiny(steps=200), tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match="lr"):
        train(s, _tiny(lr=1e-3), tmp_path / "a", resume=True, progress=False)


def test_loaded_policy_reproduces_saved_outputs(small, tmp_path):
    s = small("task_allocation", agents=10, steps=10)
    t = Trainer(s, _tiny())
    env = SwarmEnv(s)
    env.reset([3, 4])
    obs = env.observation().float()
    save_policy(tmp_path / "p.safetensors", t.policy, {"mode": "mfc", "task": "task_allocation"})
    p = load_policy(tmp_path / "p.safetensors")
    with torch.no_grad():
        m0, l0 = t.policy(obs)
        m1, l1 = p.net(obs)
    assert torch.equal(m0, m1) and torch.equal(l0, l1)
    assert p.header["obs_dim"] == 72 and p.header["act_dim"] == 144 and p.header["hidden"] == [16, 16]


def test_policy_file_runs_in_evaluate(small, tmp_path):
    s = small("aggregation", agents=10, steps=6)
    t = Trainer(s, _tiny())
    save_policy(tmp_path / "p.safetensors", t.policy, {"mode": "mfc", "task": "aggregation"})
    r1 = evaluate(s.replace(policy=str(tmp_path / "p.safetensors")), episodes=3, progress=False)
    r2 = evaluate(s.replace(policy=str(tmp_path / "p.safetensors")), episodes=3, batch_size=1, progress=False)
    assert r1.returns.tolist() == pytest.approx(r2.returns.tolist(), abs=1e-12)
    ro = evaluate(s.replace(policy=str(tmp_path / "p.safetensors"), control="open_loop", open_loop_agents=50),
                  episodes=2, progress=False)
    assert ro.returns.shape == (2,)


def test_mismatched_policy_is_refused(small, tmp_path):
    s = small("aggregation", agents=10, steps=6)
    net = GaussianPolicy(38, 144, (8,), torch.Generator().manual_seed(0))
    save_policy(tmp_path / "mg.safetensors", net, {"mode": "mfc", "task": "moving_gaussian"})
    env = SwarmEnv(s)
    with pytest.raises(PolicyError, match=r"needs task aggregation, observation 36, action 144.*"
                                          r"has task moving_gaussian, observation 38, action 144"):
        resolve_controller(str(tmp_path / "mg.safetensors"), env)
    with pytest.raises(PolicyError, match="does not exist"):
        load_policy(tmp_path / "missing.safetensors")


class _Boom:
    def __reduce__(self):
        return (os.system, (f"touch {_Boom.marker}",))


def test_corrupt_or_pickled_files_never_execute(tmp_path):
    _Boom.marker = str(tmp_path / "executed")
    bad = tmp_path / "pickle.safetensors"
    bad.write_bytes(pickle.dumps(_Boom()))
    with pytest.raises(PolicyError, match="not a readable safetensors file"):
        load_policy(bad)
    torch_file = tmp_path / "torch.pt"
    torch_file.write_bytes(pickle.dumps({"x": _Boom()}))
    with pytest.raises(PolicyError):
        load_policy(torch_file)
    assert not os.path.exists(_Boom.marker)
    # a valid file cut short, and one with its header replaced
    net = GaussianPolicy(36, 144, (8,), torch.Generator().manual_seed(0))
    good = tmp_path / "good.safetensors"
    save_policy(good, net, {"mode": "mfc", "task": "aggregation"})
    data = good.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyError, match="not a readable"):
        load_policy(tmp_path / "cut.safetensors")
    from safetensors.torch import save_file
    save_file({"w": torch.zeros(2)}, tmp_path / "other.safetensors", metadata={"format": "pt"})
    with pytest.raises(PolicyError, match="no drake_mfc header"):
        load_policy(tmp_path / "other.safetensors")
    save_file({"net.0.weight": torch.zeros(8, 36)}, tmp_path / "short.safetensors",
              metadata={"drake_mfc": '{"format": "drake_mfc.policy", "version": 1, "mode": "mfc", "task": '
                                     '"aggregation", "obs_dim": 36, "act_dim": 144, "hidden": [8], '
                                     '"activation": "tanh"}'})
    with pytest.raises(PolicyError, match="do not match"):
        load_policy(tmp_path / "short.safetensors")


@pytest.mark.long(26)
def test_train_cli_writes_run_and_errors_cleanly(tmp_path, capsys):
    """Training, evaluating, resuming and overwriting as processes; the refusals
    through the same ``main`` in this process (an exception would fail the test)."""
    from drake_mfc.cli import main

    scn = tmp_path / "agg.yaml"
    scn.write_text("task: aggregation\nagents: 10\nsteps: 20\n")
    args = ["train", str(scn), "--steps", "200", "--train-batch", "100", "--num-envs", "5", "--minibatch", "50",
            "--hidden", "16,16", "--init", "none", "--calibrate-episodes", "0", "--quiet", "--out", str(tmp_path / "run")]
    cmd = zygote.command(["-m", "drake_mfc", *args])
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "last mean return" in p.stdout
    rows = read_progress(tmp_path / "run" / "progress.csv")
    assert [r["steps"] for r in rows] == [100, 200]
    pol = load_policy(tmp_path / "run" / "policy.safetensors")
    assert pol.header["command"].startswith("drake-mfc train") and pol.header["steps"] == 200
    p = subprocess.run(zygote.command(["-m", "drake_mfc", "evaluate", str(scn), "--policy",
                                       str(tmp_path / "run" / "policy.safetensors"), "--episodes", "2", "--quiet",
                                       "--out", str(tmp_path / "ev")]), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:                  # argparse's refusal: exit 2 with the option
        main(args[:-2] + ["--lr", "-1", "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    assert "--lr" in capsys.readouterr().err and not (tmp_path / "x").exists()
    resume = ["train", str(scn), "--out", str(tmp_path / "run"), "--quiet", "--resume"]
    assert main(resume + ["--steps", "100"]) == 2 and "nothing to do" in capsys.readouterr().err
    # --resume takes the settings from the checkpoint; retyping them is refused, naming them
    assert main(resume + ["--steps", "300", "--lr", "1e-3"]) == 2
    err = capsys.readouterr().err
    assert "only --steps and --checkpoint-every" in err and "--lr" in err
    p = subprocess.run(zygote.command(["-m", "drake_mfc", *resume, "--steps", "300"]), capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert [r["steps"] for r in read_progress(tmp_path / "run" / "progress.csv")] == [100, 200, 300]
    # a second run into the same folder is refused (nothing lost) unless --overwrite
    before = (tmp_path / "run" / "policy.safetensors").read_bytes()
    assert main(args) == 2 and "already holds a training run" in capsys.readouterr().err
    assert (tmp_path / "run" / "policy.safetensors").read_bytes() == before
    p = subprocess.run(cmd + ["--overwrite"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert [r["steps"] for r in read_progress(tmp_path / "run" / "progress.csv")] == [100, 200]


def test_train_refuses_what_it_would_change_silently(tmp_path, capsys):
    from drake_mfc.cli import main

    scn = tmp_path / "agg.yaml"
    scn.write_text("task: aggregation\nagents: 10\nsteps: 20\n")
    base = ["train", str(scn), "--quiet", "--out", str(tmp_path / "r")]
    for extra, words in ((["--steps", "100"], "at least one train batch (4000"),
                         (["--steps", "8000", "--minibatch", "5000"], "minibatch"),
                         (["--steps", "8000", "--train-target-samples", "50"], "only formation and moving_gaussian")):
        assert main(base + extra) == 2                 # an exception would fail the test
        assert words in capsys.readouterr().err, extra
        assert not (tmp_path / "r").exists()


def test_presets():
    """The shipped preset is exactly what scripts/shipped_args.sh trains with (the
    train default reproduces the shipped policies), MARL's what marl_args says."""
    import subprocess

    from drake_mfc.cli.train import ppo_options
    from drake_mfc.learn.config import preset_settings

    assert preset_settings("paper", "aggregation") == {} and PPOConfig().lr == 5e-5       # Table I
    opts = {o: (field, typ) for o, field, typ, _ in ppo_options()}
    root = Path(__file__).resolve().parents[2]

    def parsed(fn, task):
        out = subprocess.run(["bash", "-c", f"source scripts/shipped_args.sh && {fn} {task}"], cwd=root,
                             capture_output=True, text=True, timeout=30, check=True).stdout.split()
        pairs = dict(zip(out[::2], out[1::2]))
        pairs.pop("--steps", None)
        return {opts[o][0]: opts[o][1](v) for o, v in pairs.items()}

    for task in ("aggregation", "formation", "moving_gaussian", "task_allocation", "task_allocation_slots"):
        assert parsed("shipped_args", task) == preset_settings("shipped", task), task
        assert parsed("marl_args", task) == preset_settings("shipped", task, "marl"), task
        assert not any(k.startswith(("init", "bc_")) for k in preset_settings("shipped", task, "marl"))
        PPOConfig(**preset_settings("shipped", task))                     # valid settings


@pytest.mark.slow
def test_short_training_improves_aggregation(tmp_path):
    from drake_mfc.scenario import Scenario

    s = Scenario.load("diagrams/aggregation.yaml")
    train(s, PPOConfig(lr=3e-4, steps=400_000, checkpoint_every=0), tmp_path / "run", progress=False)
    rows = read_progress(tmp_path / "run" / "progress.csv")
    assert rows[-1]["mean_return"] > rows[0]["mean_return"] + 8.0      # about +16 measured


@pytest.mark.long
def test_training_reward_approximation_tracks_exact_w1():
    """The training-only reward (exact W1 against fewer target samples) against
    the exact W1 of evaluation (300 samples), along oracle and random rollouts.
    Measured on 8 swarms x 10 states x 2 controllers (README): formation mean
    error -0.049, correlation 0.993; moving Gaussian -0.018, 0.9996."""
    from drake_mfc.learn.ppo import training_reward_pairs

    for task in ("formation", "moving_gaussian"):
        ex, ap = training_reward_pairs(task, swarms=3, states=4, samples=50)
        assert np.corrcoef(ex, ap)[0, 1] > 0.98, task
        assert np.abs(ap - ex).mean() < 0.1, task
        assert ex.max() - ex.min() > 0.5          # the states span good and bad swarms


def test_a_run_interrupted_before_its_first_checkpoint_can_start_again(tmp_path):
    from drake_mfc.core.errors import DrakeMfcError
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


def test_load_policy_works_with_env_evaluate_and_diagram():
    import drake_mfc
    from drake_mfc.diagram.builder import build_diagram
    from drake_mfc.env.swarm import SwarmEnv
    from drake_mfc.env.evaluate import evaluate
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
    with pytest.raises(drake_mfc.core.errors.PolicyError, match="shipped policy"):
        drake_mfc.load_policy("policies/nope")


def test_every_ppo_option_is_defined_once_in_its_field():
    """``drake-mfc train``'s hyperparameter options are built from PPOConfig's
    fields: each field with an option is on the command line with the field's
    help, parser and default, and the config refuses a bad value naming the
    field. A field whose option the command line drops, or an option with its
    own default, fails here."""
    import argparse
    import dataclasses

    from drake_mfc.cli import build_parser
    from drake_mfc.common.settings import options

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["train"]
    by_opt = {a.option_strings[0]: a for a in sub._actions if a.option_strings}
    hyper = options(PPOConfig)
    assert len(hyper) >= 28 and [o for o, _ in hyper][:3] == ["--lr", "--lr-schedule", "--reward-scale"]
    d = PPOConfig()
    for opt, f in hyper:
        a = by_opt[opt]
        assert a.dest == f.name and a.type is f.metadata["parse"] and a.default is None, opt
        shown = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else f.default
        assert a.help == f"{f.metadata['help']} (default: {shown})" and getattr(d, f.name) == f.default, opt
        if f.metadata["kind"].check("not a value"):
            continue
        with pytest.raises(ConfigError, match=rf"^{f.name}: got 'not a value'"):
            dataclasses.replace(d, **{f.name: "not a value"})
    with pytest.raises(argparse.ArgumentTypeError, match="give a number > 0"):
        dict(hyper)["--lr"].metadata["parse"]("0")

