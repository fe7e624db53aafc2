"""Sweeps (local and Ray) and the mean-field limit evaluator."""
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from drake_mfc.cli import main
from drake_mfc.core.errors import ConfigError
from drake_mfc.scenario import Scenario
from drake_mfc.studies.sweep import SweepSpec, run_sweep

ROOT = Path(__file__).resolve().parents[2]


def sweep_file(tmp_path, body: str) -> Path:
    f = tmp_path / "sweep.yaml"
    f.write_text(body)
    return f


SMALL = f"""scenario: {ROOT / 'diagrams/aggregation.yaml'}
grid:
  policy: [oracle, zero]
  agents: [6, 12]
  c_rep: [null, 0.001]
episodes: 2
seed: 3
"""


def rows(path):
    return list(csv.DictReader(open(path)))


@pytest.mark.long
def test_sweep_runs_every_cell_resumes_and_redoes_a_broken_one(tmp_path):
    spec = SweepSpec.load(sweep_file(tmp_path, SMALL))
    assert len(spec.cells()) == 8
    out = tmp_path / "out"
    rep = run_sweep(spec, out, workers=1, progress=False)
    assert (rep.total, rep.skipped, rep.ran) == (8, 0, 8)
    r = rows(out / "results.csv")
    assert [(x["policy"], x["agents"], x["c_rep"]) for x in r][:3] == [("oracle", "6", ""), ("oracle", "6", "0.001"),
                                                                       ("oracle", "12", "")]
    # a cell is exactly an evaluation with those options
    from drake_mfc.env.evaluate import evaluate
    s = Scenario.load(ROOT / "diagrams/aggregation.yaml").with_options(policy="zero", agents=12, c_rep=0.001, seed=3)
    m = evaluate(s, episodes=2, progress=False).metrics()
    cell = next(x for x in r if x["policy"] == "zero" and x["agents"] == "12" and x["c_rep"] == "0.001")
    assert float(cell["return_mean"]) == pytest.approx(m["return"]["mean"], abs=1e-12)
    assert float(cell["return_ci95"]) == pytest.approx(1.96 * m["return"]["std"] / math.sqrt(2))
    # rerun: nothing redone
    files = sorted((out / "cells").glob("*.json"))
    mtimes = {f: f.stat().st_mtime_ns for f in files}
    rep = run_sweep(spec, out, workers=1, progress=False)
    assert (rep.skipped, rep.ran) == (8, 0)
    assert all(f.stat().st_mtime_ns == mtimes[f] for f in files)
    # a broken and a missing cell are redone, the rest kept
    files[0].write_text("{ broken")
    files[1].unlink()
    rep = run_sweep(spec, out, workers=1, progress=False)
    assert (rep.skipped, rep.ran) == (6, 2)
    assert all(f.stat().st_mtime_ns == mtimes[f] for f in files[2:])
    strip = lambda rs: [{k: v for k, v in x.items() if k != "wall_s"} for x in rs]   # noqa: E731
    assert strip(rows(out / "results.csv")) == strip(r)


@pytest.mark.long(25)
def test_sweep_parallel_processes_give_the_same_cells(tmp_path):
    spec = SweepSpec.load(sweep_file(tmp_path, SMALL))
    run_sweep(spec, tmp_path / "one", workers=1, progress=False)
    run_sweep(spec, tmp_path / "two", workers=2, progress=False)
    a, b = rows(tmp_path / "one" / "results.csv"), rows(tmp_path / "two" / "results.csv")
    assert [x["return_mean"] for x in a] == [x["return_mean"] for x in b]


def test_cell_id_follows_the_policy_file_content(tmp_path):
    """A cell evaluating a policy file is redone when the file changes (a
    retrained policy under the same name), not silently reused."""
    import shutil

    pol = tmp_path / "p.safetensors"
    shutil.copy(ROOT / "drake_mfc/policies/aggregation/policy.safetensors", pol)
    spec = SweepSpec.load(sweep_file(tmp_path, SMALL.replace("[oracle, zero]", f"[{pol}, zero]")))
    cells = spec.cells()
    before = [spec.cell_id(c) for c in cells]
    shutil.copy(ROOT / "drake_mfc/policies/formation/policy.safetensors", pol)
    after = [spec.cell_id(c) for c in cells]
    for c, b, a in zip(cells, before, after):
        assert (a != b) == (c["policy"] == str(pol)), c


def test_sweep_file_validation(tmp_path):
    with pytest.raises(ConfigError, match="grid.agnets"):
        SweepSpec.load(sweep_file(tmp_path, SMALL.replace("agents:", "agnets:")))
    with pytest.raises(ConfigError, match="kind"):
        SweepSpec.load(sweep_file(tmp_path, SMALL + "kind: fly\n"))
    with pytest.raises(ConfigError, match="grid.policy"):
        SweepSpec.load(sweep_file(tmp_path, SMALL.replace("[oracle, zero]", "oracle")))
    assert main(["sweep", str(sweep_file(tmp_path, SMALL.replace("agents:", "agnets:"))), "--quiet"]) == 2


@pytest.mark.long
def test_training_cells(tmp_path):
    body = f"""scenario: {ROOT / 'diagrams/aggregation.yaml'}
kind: train
grid:
  seed: [0, 1]
settings: {{steps: 40, init: none, train_batch: 20, num_envs: 2, minibatch: 20, sgd_iters: 1, agents: 5}}
"""
    spec = SweepSpec.load(sweep_file(tmp_path, body))
    rep = run_sweep(spec, tmp_path / "out", workers=1, progress=False)
    assert rep.ran == 2 and not rep.failures
    r = rows(tmp_path / "out" / "results.csv")
    assert [x["seed"] for x in r] == ["0", "1"] and all(x["steps"] == "40" for x in r)
    from drake_mfc.learn.policy import load_policy
    assert load_policy(tmp_path / "out" / r[0]["policy"]).header["task"] == "aggregation"


def test_training_cells_score_as_eval_every_says(tmp_path):
    """``eval_every`` reaches the training (0: no score evaluations, as reproduce's
    quick MARL cells use; they were 85% of its time); a bad one is the cell's failure."""
    import json
    body = f"""scenario: {ROOT / 'diagrams/aggregation.yaml'}
kind: train
grid:
  eval_every: [0, 20, -1]
settings: {{steps: 40, init: none, train_batch: 20, num_envs: 2, minibatch: 20, sgd_iters: 1, agents: 5}}
"""
    spec = SweepSpec.load(sweep_file(tmp_path, body))
    rep = run_sweep(spec, tmp_path / "out", workers=1, progress=False)
    assert rep.ran == 2 and len(rep.failures) == 1
    assert "eval_every" in next(iter(rep.failures.values())) and "-1" in next(iter(rep.failures.values()))
    scored = {}
    for f in (tmp_path / "out" / "cells").glob("*.json"):
        rec = json.loads(f.read_text())
        scored[rec["cell"]["eval_every"]] = [r["steps"] for r in rec["progress"] if r.get("score") is not None]
    assert scored == {0: [], 20: [20, 40]}


@pytest.mark.long(25)
def test_ray_backend_on_loopback_gives_the_same_cells(tmp_path):
    import importlib.util
    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray is not installed")
    body = SMALL.replace("agents: [6, 12]", "agents: [6]").replace("c_rep: [null, 0.001]", "c_rep: [0.001]")
    spec = SweepSpec.load(sweep_file(tmp_path, body))
    run_sweep(spec, tmp_path / "local", workers=1, progress=False)
    try:
        rep = run_sweep(spec, tmp_path / "ray", backend="ray", workers=2, progress=False)   # imports ray itself
        assert rep.ran == 2 and not rep.failures
        import subprocess
        ss = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True).stdout
        ray_lines = [ln for ln in ss.splitlines() if any(n in ln for n in ("raylet", "gcs_server", "ray::", "python"))]
        for ln in ray_lines:
            local = ln.split()[3]
            assert local.startswith(("127.0.0.1:", "[::1]:", "[::ffff:127.0.0.1]:")), ln
    finally:
        import ray
        ray.shutdown()
    a, b = rows(tmp_path / "local" / "results.csv"), rows(tmp_path / "ray" / "results.csv")
    assert [(x["return_mean"], x["min_distance_min"]) for x in a] == [(x["return_mean"], x["min_distance_min"])
                                                                      for x in b]


# -- the mean-field limit ---------------------------------------------------------------
@pytest.mark.long(17)
def test_limit_of_the_zero_policy_is_the_closed_form():
    """The zero policy keeps mu_0 = Uniform([-2, 2]^2): every epoch's aggregation
    reward is -E|x| = -2 (sqrt 2 + ln(1 + sqrt 2)) / 3, no move cost."""
    from drake_mfc.studies.limit import limit_return
    s = Scenario.load(ROOT / "diagrams/aggregation.yaml").with_options(policy="zero")
    exact = -50 * 2 * (math.sqrt(2) + math.log(1 + math.sqrt(2))) / 3
    r = limit_return(s, agents=200_000, replicas=8)
    assert abs(r.ret - exact) <= r.error_estimate                 # measured: 0.053 <= 0.068
    assert r.error_estimate < 0.15 and r.method == "particles" and len(r.per_replica) == 8


def test_grid_w1_of_the_target_against_itself_and_a_shift():
    from drake_mfc.studies.limit import grid_w1
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal([1, 0], math.sqrt(0.05), (40_000, 2)),
                        rng.normal([-1, 0], math.sqrt(0.05), (40_000, 2))])
    assert grid_w1(np.clip(x, -2, 2), [[1, 0], [-1, 0]], [0.5, 0.5], 0.05, -2, 2, 48) < 0.02
    assert grid_w1(np.clip(x + [0.0, 0.5], -2, 2), [[1, 0], [-1, 0]], [0.5, 0.5], 0.05, -2, 2, 48) == \
        pytest.approx(0.5, abs=0.03)


@pytest.mark.long
def test_evaluate_limit_in_metrics_and_memory_refusal(tmp_path, capsys):
    assert main(["evaluate", str(ROOT / "diagrams/aggregation.yaml"), "--policy", "zero", "--episodes", "2",
                 "--limit", "--limit-agents", "20000", "--out", str(tmp_path), "--quiet"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["limit"]["method"] == "particles" and m["limit"]["agents"] == 20000
    assert m["limit"]["return"] == pytest.approx(-76.52, abs=1.0)
    assert main(["evaluate", str(ROOT / "diagrams/aggregation.yaml"), "--agents", "100000000", "--quiet",
                 "--out", str(tmp_path / "big")]) == 2
    assert "GiB" in capsys.readouterr().err
    assert main(["evaluate", str(ROOT / "diagrams/task_allocation.yaml"), "--limit", "--episodes", "1",
                 "--agents", "5", "--quiet", "--out", str(tmp_path / "ta")]) == 2


#: seconds each figure's reduced reproduce took, serially on two cores (the longest start first)
FIGURE_SECONDS = {"curves": 60, "snapshots": 20, "objective_vs_n": 20, "open_loop": 40, "avoidance": 40, "flight": 40}


@pytest.mark.parametrize("figure", [pytest.param(f, marks=pytest.mark.long(s)) for f, s in FIGURE_SECONDS.items()])
def test_reproduce_smoke(tmp_path, figure):
    """A reduced reproduce, a figure a test (the figures are independent): two
    small N, 1 episode per cell; a rerun resumes from the sweep cells there."""
    from drake_mfc.studies.reproduce import FIGURES

    assert set(FIGURE_SECONDS) == set(FIGURES)
    args = ["reproduce", "--out", str(tmp_path), "--quick", "--episodes", "1", "--workers", "1", "--quiet",
            "--only", figure]
    assert main(args) == 0
    assert (tmp_path / f"{figure}.png").stat().st_size > 1000, figure
    assert len((tmp_path / f"{figure}.csv").read_text().splitlines()) >= 2, figure
    assert sorted(p.stem for p in tmp_path.glob("*.png")) == [figure]
    if figure == "objective_vs_n":
        rows = list(csv.DictReader(open(tmp_path / "objective_vs_n.csv")))
        assert {r["task"] for r in rows} == {"aggregation", "formation", "moving_gaussian"}
        assert all(r["limit_return"] not in ("", "nan") for r in rows if r["controller"] == "mfc")
        assert {r["controller"] for r in rows} == {"mfc", "marl"}
    if figure == "open_loop":            # a rerun resumes: every sweep cell is already there
        assert main(args) == 0


def test_reproduce_without_only_writes_every_figure_in_order(tmp_path, monkeypatch):
    """``reproduce`` with no --only runs every figure once, in FIGURES order (the
    figures themselves are the smoke tests above)."""
    import drake_mfc.studies.reproduce as R

    ran = []
    monkeypatch.setattr(R, "_FIGS", {f: (lambda out, ctx, f=f: ran.append(f) or f"{f} ok") for f in R.FIGURES})
    done = R.reproduce(tmp_path, quick=True, log=lambda m: None)
    assert ran == list(R.FIGURES) and list(done) == list(R.FIGURES)


def test_sweep_cell_id_follows_the_episode_count():
    """Bug: a cell id that leaves out the episode count (a rerun with other
    episodes would reuse stale cells)."""
    from drake_mfc.studies.sweep import SweepSpec

    d = {"scenario": str(ROOT / "diagrams/aggregation.yaml"), "grid": {"policy": ["zero"]}, "episodes": 2}
    a, b = SweepSpec(**d), SweepSpec(**{**d, "episodes": 3})
    cell = a.cells()[0]
    assert a.cell_id(cell) != b.cell_id(cell)
    assert a.cell_id(cell) == SweepSpec(**d).cell_id(cell)


def test_a_training_cells_record_is_written_after_its_policy(tmp_path, monkeypatch):
    """Bug: the record written before the policy (a crash between them leaves a
    finished-looking cell without its policy)."""
    from drake_mfc.studies.sweep import cells as sweep

    (tmp_path / "cells").mkdir()
    real = sweep.atomic_open

    def failing(path, mode="w", *a, **k):
        if str(path).endswith(".safetensors"):
            raise OSError("disk full")
        return real(path, mode, *a, **k)
    monkeypatch.setattr(sweep, "atomic_open", failing)
    with pytest.raises(OSError):
        sweep.write_record(tmp_path, "abc", {"kind": "train", "policy_safetensors_hex": b"xy".hex()})
    assert not (tmp_path / "cells" / "abc.json").exists()
    monkeypatch.setattr(sweep, "atomic_open", real)
    sweep.write_record(tmp_path, "abc", {"kind": "train", "policy_safetensors_hex": b"xy".hex()})
    assert (tmp_path / "cells" / "abc.safetensors").read_bytes() == b"xy"
    assert (tmp_path / "cells" / "abc.json").is_file()
