"""Time to a good policy: wall-clock and environment steps from the start of
training to the first evaluation whose normalised score reaches the goal
(0.9; task allocation 0.35; slots 0.7), for drake_mfc's PPO from scratch
(``--preset scratch``) and with the default preset (``shipped``: cloning of the
rules, then PPO), and for stable-baselines3's PPO on the same Gymnasium env
with the same network (2 x 256 tanh, separate value net), Table I's batch and
passes, its best learning rate from a small grid, scored the same way, in the
same run.

    pip install -c constraints.txt -e ".[bench]"          # stable-baselines3
    python benchmarks/time_to_score.py [--tasks aggregation] [--max-steps 2000000]

Every evaluation is :class:`drake_mfc.learn.score.Scorer`: the deterministic
policy (the Gaussian's mean), 20 fixed episodes (seeds 0..19) at N = 300,
the exact reward, (J - J_zero) / (J_oracle - J_zero) with the cached zero and
oracle references; its time counts in the wall-clock of both libraries.

stable-baselines3 is run in two stages so the benchmark ends: each learning
rate of ``--sb3-lrs`` trains ``--sb3-grid-steps`` steps, the one with the best
last score then trains from scratch until it reaches the goal or has used
``--factor`` times drake_mfc's wall-clock to the goal (then the table says
the ratio is above the factor: the claim is shown without waiting longer).
With ``--seeds 0 1 2`` every drake_mfc scratch run and every capped
stable-baselines3 run is repeated per seed (the grid runs the first seed, the
default preset too), the cap is ``--factor`` times drake_mfc's median
wall-clock, and the ratio is of the two medians: a run that did not reach the
goal counts as longer than any that did, so a median that falls on one is a
lower bound ("> ..."), and one of drake_mfc's gives no ratio.
``--sb3-grid-steps 0 --sb3-lrs R`` skips the grid and runs rate R (an earlier
grid's best), so a protocol longer than one sitting can be run seeds at a time.
Both libraries use the threads torch is given (``torch.get_num_threads()``).
Writes a Markdown table to stdout and, with ``--out``, to a file; ``--log DIR``
keeps every run's evaluations (CSV).
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import tempfile
import time
import warnings
from pathlib import Path

import torch

from drake_mfc.env.controllers import Controller
from drake_mfc.learn import PPOConfig
from drake_mfc.learn.config import preset_key, preset_settings
from drake_mfc.learn.run import first_reaching, read_progress, train
from drake_mfc.learn.score import Scorer
from drake_mfc.core.rules import DecisionRules
from drake_mfc.scenario import Scenario

warnings.filterwarnings("ignore")
ROOT = Path(__file__).resolve().parents[1]
GOALS = {"task_allocation": 0.35, "task_allocation_slots": 0.7}


def goal_of(scn: Scenario) -> float:
    return GOALS.get(preset_key(scn), 0.9)


def _suffix(seed: int) -> str:
    return f"_seed{seed}" if seed else ""


def median_time(runs: list[dict]) -> tuple[float, bool]:
    """Median wall-clock to the goal of ``runs`` (each with ``wall``, None where the goal was not
    reached, and ``ran_wall``) and whether it is only a lower bound. A run that did not reach the
    goal ranks above every run that did, and its time is more than both its ``ran_wall`` and every
    time that was reached; a median that falls on such a run is that bound."""
    if not runs:
        raise ValueError("median_time of no runs")
    reached = [r["wall"] for r in runs if r["wall"] is not None]
    top = max(reached, default=0.0)
    order = sorted(runs, key=lambda r: (r["wall"] is None, r["wall"] if r["wall"] is not None else r["ran_wall"]))
    n = len(order)
    mid = order[(n - 1) // 2: n // 2 + 1]          # one run (odd n) or the two middle ones
    value = sum(r["wall"] if r["wall"] is not None else max(r["ran_wall"], top) for r in mid) / len(mid)
    return value, any(r["wall"] is None for r in mid)


def ours(scn: Scenario, preset: str, max_steps: int, eval_every: int, goal: float, log: Path | None,
         seed: int = 0) -> dict:
    cfg = PPOConfig(steps=max_steps, seed=seed, **preset_settings(preset, preset_key(scn)))
    with tempfile.TemporaryDirectory() as d:
        train(scn, cfg, d, progress=False, eval_every=eval_every, stop_score=goal)
        rows = read_progress(Path(d) / "progress.csv")
    if log is not None:
        _write_log(log / f"{scn.name}_{preset}{_suffix(seed)}.csv",
                   [(r["steps"], r["elapsed_s"], r["score"]) for r in rows if not math.isnan(r["score"])])
    hit = first_reaching(rows, goal)
    best = max((r["score"] for r in rows if not math.isnan(r["score"])), default=math.nan)
    clone = rows[0]["wall_s"] if cfg.init != "none" else 0.0
    return {"steps": hit["steps"] if hit else None, "wall": hit["elapsed_s"] if hit else None, "best": best,
            "ran_steps": rows[-1]["steps"], "ran_wall": rows[-1]["elapsed_s"], "clone_s": clone,
            "lr": cfg.lr, "seed": seed}


class SB3Controller(Controller):
    """A stable-baselines3 policy acting with its mean (deterministic), as a drake_mfc controller."""

    def __init__(self, env, model):
        super().__init__(env)
        self.model = model

    def act(self, env):
        obs = env.observation().to(torch.float32).numpy()
        raw, _ = self.model.predict(obs, deterministic=True)
        return DecisionRules.from_raw(torch.as_tensor(raw, dtype=torch.float64).to(env.dtype), env.space)


def sb3(scn: Scenario, scorer: Scorer, lr: float, max_steps: int, max_wall: float, eval_every: int, goal: float,
        log: Path | None, tag: str = "", seed: int = 0) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from torch import nn

    from drake_mfc.env.gym import MFCEnv

    cfg = PPOConfig()
    evals: list[tuple[int, float, float]] = []
    log_path = None if log is None else log / f"{scn.name}_sb3_lr{lr:g}{tag}{_suffix(seed)}.csv"
    t0 = time.perf_counter()

    class Eval(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next = eval_every

        def _on_step(self) -> bool:
            if self.num_timesteps < self.next:
                return True
            self.next += eval_every
            _, sc = scorer.controller_score(lambda env: SB3Controller(env, self.model))
            evals.append((self.num_timesteps, time.perf_counter() - t0, sc))
            if log_path is not None:             # after every evaluation: a stopped run keeps its curve
                _write_log(log_path, evals)
            return sc < goal and time.perf_counter() - t0 < max_wall

    env = MFCEnv(scn.task, scenario=scn)
    model = PPO("MlpPolicy", env, n_steps=cfg.train_batch, batch_size=cfg.minibatch, n_epochs=cfg.sgd_iters,
                learning_rate=lr, gamma=cfg.gamma, gae_lambda=cfg.lam, clip_range=cfg.clip, vf_coef=cfg.vf_coeff,
                ent_coef=cfg.entropy_coeff, normalize_advantage=True, seed=seed, device="cpu", verbose=0,
                policy_kwargs=dict(net_arch=dict(pi=list(cfg.hidden), vf=list(cfg.hidden)), activation_fn=nn.Tanh))
    model.learn(total_timesteps=max_steps, callback=Eval())
    if log_path is not None:
        _write_log(log_path, evals)
    hit = next((e for e in evals if e[2] >= goal), None)
    return {"steps": hit[0] if hit else None, "wall": hit[1] if hit else None,
            "best": max((e[2] for e in evals), default=math.nan), "last": evals[-1][2] if evals else math.nan,
            "ran_steps": evals[-1][0] if evals else 0, "ran_wall": time.perf_counter() - t0, "lr": lr,
            "seed": seed}


def _write_log(path: Path, rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["steps", "elapsed_s", "score"])
        w.writerows(rows)
    os.replace(tmp, path)


def _cell(r: dict) -> str:
    if r["steps"] is None:
        return f"not reached in {r['ran_steps']:,} steps / {r['ran_wall']:.0f} s (best {r['best']:.3f})"
    return f"{r['steps']:,} steps, {r['wall']:.0f} s"


def _cells(runs: list[dict]) -> str:
    """One run's cell, or each seed's and the median of several."""
    if len(runs) == 1:
        return _cell(runs[0])
    med, bound = median_time(runs)
    return "; ".join(f"seed {r['seed']}: {_cell(r)}" for r in runs) + f"; median {'> ' if bound else ''}{med:.0f} s"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["aggregation", "formation", "moving_gaussian"],
                   help="scenarios diagrams/<name>.yaml (formation and moving Gaussian train on the exact W1)")
    p.add_argument("--max-steps", type=int, default=2_000_000, help="step budget of every drake_mfc run")
    p.add_argument("--eval-every", type=int, default=50_000)
    p.add_argument("--sb3-lrs", type=float, nargs="+", default=[3e-4, 1e-3, 3e-3])
    p.add_argument("--sb3-grid-steps", type=int, default=200_000,
                   help="steps of each grid run (0: no grid, the one rate of --sb3-lrs, e.g. an earlier run's "
                        "best, so a protocol too long for one sitting can be split by seeds)")
    p.add_argument("--factor", type=float, nargs="+", default=None,
                   help="per task: stop stable-baselines3 at this many times drake_mfc's wall-clock to the goal "
                        "(default: 10 for aggregation, 5 otherwise, the issue's claims)")
    p.add_argument("--sb3-max-wall", type=float, default=math.inf, metavar="SECONDS",
                   help="also stop each capped stable-baselines3 run after this many seconds, below --factor, so a "
                        "protocol fits one sitting (the table then says the run stopped at this wall, and the ratio "
                        "is a lower bound below the factor; default: no such cap)")
    p.add_argument("--no-sb3", action="store_true", help="only drake_mfc's rows")
    p.add_argument("--presets", nargs="+", choices=("scratch", "shipped"), default=["scratch", "shipped"],
                   help="drake_mfc's runs (default: both; stable-baselines3 needs scratch, its reference)")
    p.add_argument("--sb3-tasks", nargs="+", default=None,
                   help="run stable-baselines3 only on these tasks (default: all of --tasks)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="seeds of drake_mfc's scratch runs and stable-baselines3's capped runs (default: 0); "
                        "the ratio is of the medians")
    p.add_argument("--out", default=None, help="also write the table here (Markdown)")
    p.add_argument("--log", default=None, metavar="DIR", help="write each run's evaluations DIR/<run>.csv")
    a = p.parse_args()
    if not a.sb3_max_wall > 0:
        p.error(f"--sb3-max-wall {a.sb3_max_wall:g}: must be > 0 seconds")
    if a.sb3_grid_steps < 0 or (a.sb3_grid_steps == 0 and len(a.sb3_lrs) != 1):
        p.error(f"--sb3-grid-steps {a.sb3_grid_steps}: must be > 0 (a grid over --sb3-lrs), or 0 with exactly one "
                f"--sb3-lrs (got {len(a.sb3_lrs)}: {' '.join(f'{q:g}' for q in a.sb3_lrs)})")
    log = Path(a.log) if a.log else None
    from readme_timings import machine   # benchmarks/ is the script's folder

    lines = [f"# Time to score (first evaluation >= goal; 20 fixed episodes at N = 300, exact reward), "
             f"{machine()}; {torch.get_num_threads()} torch threads, drake_mfc budget "
             f"{a.max_steps:,} steps, evaluations every {a.eval_every:,} steps\n",
             "| task | goal | drake_mfc scratch | drake_mfc default preset (cloning) | stable-baselines3 (best lr) | "
             "wall-clock ratio sb3 / scratch |", "|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for k, name in enumerate(a.tasks):
        scn = Scenario.load(ROOT / f"diagrams/{name}.yaml").replace(name=name)
        goal = goal_of(scn)
        scorer = Scorer(scn)
        scratch = [ours(scn, "scratch", a.max_steps, a.eval_every, goal, log, seed) for seed in a.seeds] \
            if "scratch" in a.presets else None
        shipped = ours(scn, "shipped", a.max_steps, a.eval_every, goal, log, a.seeds[0]) \
            if "shipped" in a.presets else None
        base_cell, ratio = "not run", ""
        if scratch is not None and not a.no_sb3 and (a.sb3_tasks is None or name in a.sb3_tasks):
            try:
                import stable_baselines3  # noqa: F401
            except ImportError:
                raise SystemExit("stable-baselines3 is not installed: pip install -c constraints.txt -e \".[bench]\"")
            factor = (a.factor[k] if a.factor else (10.0 if name == "aggregation" else 5.0))
            grid = {lr: sb3(scn, scorer, lr, a.sb3_grid_steps, math.inf, a.eval_every, goal, log, seed=a.seeds[0])
                    for lr in a.sb3_lrs} if a.sb3_grid_steps else {}
            lr = max(grid, key=lambda q: grid[q]["last"]) if grid else a.sb3_lrs[0]
            ref, ref_bound = median_time(scratch)
            cap = min(factor * ref, a.sb3_max_wall)
            base = [grid[lr] if grid and seed == a.seeds[0] and grid[lr]["steps"] is not None else
                    sb3(scn, scorer, lr, 10 * a.max_steps, cap, a.eval_every, goal, log, "_capped", seed)
                    for seed in a.seeds]
            grid_txt = (f"grid at {a.sb3_grid_steps:,} steps: " +
                        ", ".join(f"{q:g}: {grid[q]['last']:.3f}" for q in a.sb3_lrs)) if grid else "given, no grid"
            base_cell = f"lr {lr:g} ({grid_txt}): {_cells(base)}"
            theirs, theirs_bound = median_time(base)
            if not ref_bound:
                stop = (f"{factor:g}x" if cap == factor * ref else
                        f"--sb3-max-wall {a.sb3_max_wall:g} s = {cap / ref:.1f}x, below {factor:g}x")
                ratio = (f"> {theirs / ref:.1f}x (stopped at {stop})" if theirs_bound else
                         f"{theirs / ref:.1f}x")
        clone = f" (cloning {shipped['clone_s']:.0f} s)" if shipped and shipped["clone_s"] else ""
        row = (f"| {name} | {goal} | {_cells(scratch) if scratch else 'not run'} | "
               f"{_cell(shipped) if shipped else 'not run'}{clone} | {base_cell} | {ratio} |")
        lines.append(row)
        print(row, flush=True)
    if a.out:
        Path(a.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
