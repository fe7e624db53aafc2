"""The score a training run logs (train --eval-every), its cached references,
--stop-at-score and the presets of time to a good policy (issue 21)."""
import math
from pathlib import Path

import pytest
import torch

from drake_mfc.core.errors import ConfigError
from drake_mfc.env.evaluate import evaluate
from drake_mfc.learn import PPOConfig, load_policy, train
from drake_mfc.learn import score as score_mod
from drake_mfc.learn.config import preset_settings
from drake_mfc.learn.run import COLUMNS, first_reaching, read_progress
from drake_mfc.learn.score import Scorer, eval_scenario, references
from drake_mfc.scenario import Scenario


def _tiny(**kw):
    base = dict(steps=800, train_batch=200, num_envs=4, minibatch=50, sgd_iters=1, hidden=(16, 16), lr=3e-4,
                checkpoint_every=0)
    base.update(kw)
    return PPOConfig(**base)


def _scn(task="aggregation", steps=8, **kw):
    return Scenario(task=task, agents=12, steps=steps, name=task, **kw)


def test_references_normalise_zero_to_0_and_oracle_to_1():
    s = _scn()
    sc = Scorer(s, episodes=3, agents=40)
    for ctl, want in (("zero", 0.0), ("oracle", 1.0)):
        from drake_mfc.env.controllers import make_controller
        j, v = sc.controller_score(lambda env, c=ctl: make_controller(c, env))
        assert v == pytest.approx(want, abs=1e-12), ctl
    assert sc.refs.oracle > sc.refs.zero                      # aggregation: the oracle earns more
    # the references are the mean returns over seeds 0..episodes-1 at N = agents, closed loop
    r = evaluate(eval_scenario(s, 40).replace(policy="oracle"), episodes=3, progress=False)
    assert sc.refs.oracle == pytest.approx(float(r.returns.mean()), abs=1e-12)
    assert eval_scenario(s.replace(control="open_loop"), 40).control == "closed_loop"
    # the paper's N = 300 by default, whatever N the run trains at (12 here)
    assert eval_scenario(s).agents == 300 and eval_scenario(s).seed == 0


def test_references_are_cached_and_keyed_by_the_scenario(tmp_path, monkeypatch):
    monkeypatch.setenv("DRAKE_MFC_SCORE_CACHE", str(tmp_path))
    s = _scn()
    a = references(s, 2, 30)
    assert len(list(tmp_path.glob("aggregation-*.json"))) == 1
    import drake_mfc.env.evaluate as ev

    def boom(*_a, **_k):
        raise AssertionError("the cached references were recomputed")
    monkeypatch.setattr(ev, "evaluate", boom)
    assert references(s, 2, 30) == a                          # read back, not recomputed
    with pytest.raises(AssertionError, match="recomputed"):   # another task parameter: another key
        references(s.replace(task_params={"move_cost": 0.5}), 2, 30)
    with pytest.raises(AssertionError, match="recomputed"):   # other episodes: another key
        references(s, 3, 30)
    monkeypatch.undo()
    monkeypatch.setenv("DRAKE_MFC_SCORE_CACHE", str(tmp_path))
    (next(tmp_path.glob("aggregation-*.json"))).write_text("{not json")
    assert references(s, 2, 30) == a                          # unreadable: recomputed, same values


@pytest.mark.long
def test_training_logs_the_score_on_its_schedule(tmp_path):
    s = _scn()
    train(s, _tiny(steps=1600), tmp_path / "r", progress=False, eval_every=400, eval_episodes=2)
    rows = read_progress(tmp_path / "r" / "progress.csv")
    scored = [r["steps"] for r in rows if not math.isnan(r["score"])]
    assert scored == [400, 800, 1200, 1600]
    assert all(not math.isnan(r["eval_return"]) for r in rows if r["steps"] in scored)
    el = [r["elapsed_s"] for r in rows]
    assert all(b > a for a, b in zip(el, el[1:])) and el[0] > 0
    assert list(rows[0]) == list(COLUMNS)
    # off: no evaluation at all
    train(s, _tiny(steps=400), tmp_path / "off", progress=False, eval_every=0)
    assert all(math.isnan(r["score"]) for r in read_progress(tmp_path / "off" / "progress.csv"))


@pytest.mark.long
def test_the_logged_score_is_the_saved_policy_on_the_exact_reward_at_n300(tmp_path):
    """The last row's eval_return is the written policy's mean return over seeds
    0..E-1 at N = 300 with the scenario's exact W1 (not the training-only 3 samples)."""
    s = _scn("formation", steps=4)
    train(s, _tiny(steps=400, target_samples=3), tmp_path / "f", progress=False, eval_every=400, eval_episodes=2)
    last = read_progress(tmp_path / "f" / "progress.csv")[-1]
    pol = tmp_path / "f" / "policy.safetensors"
    r = evaluate(eval_scenario(s).replace(policy=str(pol)), episodes=2, progress=False)
    assert last["eval_return"] == pytest.approx(float(r.returns.mean()), abs=1e-9)
    refs = references(s, 2)
    assert last["score"] == pytest.approx(refs.score(last["eval_return"]), abs=1e-12)
    assert load_policy(pol).header["steps"] == 400


def test_stop_at_score_ends_at_the_first_evaluation_reaching_it(tmp_path):
    s = _scn()
    train(s, _tiny(steps=4000), tmp_path / "s", progress=False, eval_every=400, eval_episodes=2, stop_score=-1e9)
    rows = read_progress(tmp_path / "s" / "progress.csv")
    assert rows[-1]["steps"] == 400 and first_reaching(rows, -1e9) is rows[-1]
    assert first_reaching(rows, 1e9) is None
    with pytest.raises(ConfigError, match="stop_at_score"):
        train(s, _tiny(), tmp_path / "t", progress=False, eval_every=0, stop_score=0.9)
    with pytest.raises(ConfigError, match="eval_every"):
        train(s, _tiny(), tmp_path / "u", progress=False, eval_every=-1)


@pytest.mark.long
def test_resume_continues_the_clock_and_the_log(tmp_path):
    s = _scn()
    train(s, _tiny(steps=400, checkpoint_every=1), tmp_path / "r", progress=False, eval_every=400, eval_episodes=2)
    first = read_progress(tmp_path / "r" / "progress.csv")
    train(s, _tiny(steps=800, checkpoint_every=1), tmp_path / "r", resume=True, progress=False, eval_every=400,
          eval_episodes=2)
    rows = read_progress(tmp_path / "r" / "progress.csv")
    clean = lambda rs: [{k: (None if v != v else v) for k, v in r.items()} for r in rs]     # noqa: E731 (nan)
    assert clean(rows[:len(first)]) == clean(first)
    assert rows[-1]["elapsed_s"] > first[-1]["elapsed_s"] and rows[-1]["steps"] == 800


def test_old_progress_logs_read_with_nan_scores(tmp_path):
    p = tmp_path / "progress.csv"
    p.write_text("iteration,steps,episodes,mean_return,kl,kl_coeff,entropy,value_loss,policy_loss,steps_per_s,"
                 "wall_s\n1,4000,80,-70.0,0.01,0.03,200,1,0.1,8000,0.5\n")
    r = read_progress(p)[0]
    assert math.isnan(r["score"]) and math.isnan(r["elapsed_s"]) and r["mean_return"] == -70.0


def test_scratch_and_paper_presets():
    assert preset_settings("paper", "formation") == {}
    sc = preset_settings("scratch", "aggregation")
    assert sc["init"] == "none" and sc["lr"] > PPOConfig().lr and sc["kl_target"] > PPOConfig().kl_target
    # 40 swarms of 100 steps a batch (RESULTS.md "Fewer steps or cheaper steps to 0.9"), not the default 20
    assert sc["num_envs"] == 40 and PPOConfig(**sc).train_batch == 4000
    PPOConfig(**sc)
    with pytest.raises(ConfigError, match="preset"):
        preset_settings("fast", "aggregation")


def test_init_log_std_sets_the_initial_standard_deviation():
    from drake_mfc.learn import Trainer

    t = Trainer(_scn(), _tiny(init_log_std=-1.5))
    _, ls = t.policy(torch.rand(5, t.view.obs_dim, dtype=torch.float32))
    assert torch.allclose(ls, torch.full_like(ls, -1.5))
    _, ls0 = Trainer(_scn(), _tiny()).policy(torch.rand(5, t.view.obs_dim, dtype=torch.float32))
    assert ls0.abs().max() < 0.2                                # RLlib's initialisation: about 0
    with pytest.raises(ConfigError, match="init_log_std"):
        PPOConfig(init_log_std=5.0)


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("DRAKE_MFC_SCORE_CACHE", str(tmp_path / "x"))
    assert score_mod.cache_dir() == tmp_path / "x"
    monkeypatch.delenv("DRAKE_MFC_SCORE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "y"))
    assert score_mod.cache_dir() == tmp_path / "y" / "drake-mfc" / "scores"


def test_reward_scale_scales_what_the_value_learns_not_the_logged_return():
    """With a value net that outputs 0, the value targets are the discounted
    returns: x reward_scale exactly; the episodes' logged returns are unscaled."""
    from drake_mfc.learn import Trainer

    out = {}
    for scale in (1.0, 0.5):
        t = Trainer(_scn(steps=5), _tiny(reward_scale=scale))
        with torch.no_grad():
            t.value.net[-1].weight.zero_()
            t.value.net[-1].bias.zero_()
        batch, finished = t.rollout()
        out[scale] = (batch["targets"], finished)
    assert torch.equal(out[0.5][0], 0.5 * out[1.0][0]) and out[1.0][0].abs().max() > 0
    assert out[0.5][1] == out[1.0][1] and len(out[1.0][1]) > 0
    with pytest.raises(ConfigError, match="reward_scale"):
        PPOConfig(reward_scale=0.0)


def test_linear_lr_schedule_and_unknown_tasks_train_from_scratch():
    from drake_mfc.learn import Trainer

    t = Trainer(_scn(), _tiny(steps=800, lr=1e-3, lr_schedule="linear"))
    lrs = []
    for _ in range(4):
        t.train_batch()
        lrs.append(t.optim.param_groups[0]["lr"])
    assert lrs == pytest.approx([1e-3, 1e-3 * 0.75, 1e-3 * 0.5, 1e-3 * 0.25])   # set before each batch
    c = Trainer(_scn(), _tiny(lr=1e-3))
    c.train_batch(); c.train_batch()
    assert c.optim.param_groups[0]["lr"] == 1e-3
    with pytest.raises(ConfigError, match="lr_schedule"):
        PPOConfig(lr_schedule="cosine")
    assert preset_settings("shipped", "a_task_of_my_own") == preset_settings("scratch", "aggregation")


def _tb_scalars(folder):
    """(tag, step, value) of every scalar in the folder's TensorBoard event files (TFRecord framing)."""
    import struct

    from tensorboardX.proto import event_pb2

    out = []
    for f in sorted(folder.glob("events.out.tfevents.*")):
        data = f.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for v in ev.summary.value:
                out.append((v.tag, ev.step, v.simple_value))
    return out


@pytest.mark.long
def test_tensorboard_events_hold_the_progress_columns(tmp_path):
    s = _scn()
    train(s, _tiny(steps=800), tmp_path / "r", progress=False, eval_every=400, eval_episodes=2)
    rows = read_progress(tmp_path / "r" / "progress.csv")
    got = {(tag, step): v for tag, step, v in _tb_scalars(tmp_path / "r")}
    for r in rows:
        assert got[("train/mean_return", r["steps"])] == pytest.approx(r["mean_return"], rel=1e-6)
        assert got[("train/kl", r["steps"])] == pytest.approx(r["kl"], rel=1e-6, abs=1e-12)
        assert got[("time/elapsed_s", r["steps"])] == pytest.approx(r["elapsed_s"], rel=1e-6)
        if not math.isnan(r["score"]):
            assert got[("eval/score", r["steps"])] == pytest.approx(r["score"], rel=1e-6)
        else:
            assert ("eval/score", r["steps"]) not in got
    assert {t for t, _ in got} >= {"train/mean_return", "train/entropy", "eval/score", "eval/return"}
    # --overwrite: the replaced run's events do not mix with the new one's
    train(s, _tiny(steps=400), tmp_path / "r", progress=False, eval_every=0, overwrite=True)
    assert max(step for _, step, _ in _tb_scalars(tmp_path / "r")) == 400


def _time_to_score():
    import importlib.util
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "time_to_score.py"
    spec = importlib.util.spec_from_file_location("time_to_score", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_median_time_to_score_ranks_runs_that_missed_the_goal_last():
    """benchmarks/time_to_score.py --seeds: the ratio is of medians, and a run that never reached the
    goal (wall None, stopped at ran_wall) is slower than every run that did, even one that took
    longer than its stop; a median on such a run is only a lower bound, the larger of its stop and
    the slowest time reached."""
    median_time = _time_to_score().median_time
    run = lambda wall, ran: {"wall": wall, "ran_wall": ran}
    assert median_time([run(300.0, 300.0)]) == (300.0, False)
    assert median_time([run(None, 50.0), run(200.0, 200.0), run(100.0, 100.0)]) == (200.0, False)
    assert median_time([run(None, 50.0), run(None, 60.0), run(100.0, 100.0)]) == (100.0, True)
    assert median_time([run(400.0, 400.0), run(100.0, 100.0), run(200.0, 200.0), run(300.0, 300.0)]) == (250.0, False)
    assert median_time([run(None, 500.0), run(100.0, 100.0), run(200.0, 200.0), run(None, 90.0)]) == (200.0, True)
    assert median_time([run(None, 500.0), run(100.0, 100.0), run(None, 300.0)]) == (300.0, True)
    with pytest.raises(ValueError):
        median_time([])


@pytest.mark.parametrize("args", [["--sb3-grid-steps", "0"], ["--sb3-grid-steps", "0", "--sb3-lrs", "1e-3", "3e-3"],
                                  ["--sb3-grid-steps", "-5", "--sb3-lrs", "3e-3"]])
def test_time_to_score_without_a_grid_needs_exactly_one_rate(args, monkeypatch, capsys):
    """--sb3-grid-steps 0 runs the one --sb3-lrs given, without a grid: with several rates (or a
    negative count) it stops before any training with an error naming the flag and the rates."""
    monkeypatch.setattr("sys.argv", ["time_to_score.py", *args])
    with pytest.raises(SystemExit) as e:
        _time_to_score().main()
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--sb3-grid-steps" in err and "--sb3-lrs" in err
