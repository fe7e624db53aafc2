"""``drake-mfc reproduce``: the paper's experiments as figures (PNG) with the
numbers behind each (CSV), every evaluation run through the sweep engine (so a
rerun resumes and ``--backend ray`` scales out).

Figures (``--only`` picks some):

- ``curves``: MFC training curves (mean +- std over the committed seeds) per
  task and the MARL runs, against the final MFC return (from the committed
  training logs in ``benchmarks/results/curves``);
- ``snapshots``: formation, shipped policy, N = 100, t = 0, 5, 10, 50;
- ``objective_vs_n``: J_N of the shipped MFC policies for N = 2 .. 1000 and of
  MARL trained at N = 2 .. 50, with 95% intervals and the mean-field limit as a
  line (aggregation, formation, moving Gaussian);
- ``open_loop``: closed loop against decentralised open loop against N
  (aggregation, formation);
- ``avoidance``: objective and minimal inter-agent distance against N for
  c_rep spanning the stable range and beyond, with and without the speed limit
  (aggregation);
- ``flight``: the moving-Gaussian flight scenario, 10 agents, open loop with
  avoidance and the arena's speed limit: return and minimal distance.

MARL in ``objective_vs_n`` is trained by the sweep engine itself (``kind:
train`` cells, parameter sharing, N = 2 .. 50, 50,000 steps each by default,
200,000 with ``--full``), then evaluated at its training N.
"""
from __future__ import annotations

import csv
import re
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

from ..core.errors import ConfigError
from ..common.io import atomic_open, write_csv, write_figure

from ..common.shipped import shipped_file

#: the checkout the package runs from (its committed training logs), where there is one
REPO = Path(__file__).resolve().parents[2]
#: the shipped scenarios (a checkout's diagrams/, or the wheel's copy)
DIAGRAMS = (shipped_file("diagrams/formation.yaml") or REPO / "diagrams/formation.yaml").parent
FIGURES = ("curves", "snapshots", "objective_vs_n", "open_loop", "avoidance", "flight")
NS = [2, 5, 10, 20, 50, 100, 300, 1000]
MARL_NS = [2, 5, 10, 20, 50]
#: MARL training budget per N: default / --full (the curve runs' 200k) / --quick
MARL_STEPS = {"default": 50_000, "full": 200_000, "quick": 400}


def _marl_points(out: Path, task: str, ctx: dict) -> list[tuple[int, float, float]]:
    """MARL (parameter sharing) trained at each N of MARL_NS (training cells), then
    evaluated at that N on the same episodes as MFC: [(N, mean, ci95)]."""
    budget = MARL_STEPS["quick" if ctx.get("quick") else "full" if ctx.get("full") else "default"]
    settings = {"steps": budget, "mode": "marl"}
    if ctx.get("quick"):        # a smoke run: nobody reads these cells' training scores (N = 300, 20 episodes each)
        settings.update(train_batch=100, num_envs=4, minibatch=100, sgd_iters=1, eval_every=0)
    trained = _sweep(out, f"marl_train_{task}", DIAGRAMS / f"{task}.yaml", {"agents": MARL_NS}, 1, ctx,
                     kind="train", settings=settings)
    pts = []
    for row in trained:
        n = int(row["agents"])
        pol = out / "sweeps" / f"marl_train_{task}" / row["policy"]
        ev = _sweep(out, f"marl_eval_{task}_N{n}", DIAGRAMS / f"{task}.yaml",
                    {"policy": [str(pol)], "agents": [n]}, ctx["episodes"], ctx)[0]
        pts.append((n, _num(ev["return_mean"]), _num(ev["return_ci95"])))
    return pts


def _sweep(out: Path, name: str, scenario: Path, grid: dict, episodes: int, ctx: dict,
           kind: str = "evaluate", settings: dict | None = None) -> list[dict]:
    """Run (or resume) one sweep; its rows of results.csv."""
    from .sweep import SweepSpec, run_sweep

    d = out / "sweeps" / name
    d.mkdir(parents=True, exist_ok=True)
    if ctx.get("quick") and "agents" in grid:
        grid = {**grid, "agents": [a for a in grid["agents"] if a <= 20][:2] or [10]}
    if settings is None:
        settings = ({"limit_agents": 2000, "limit_replicas": 2, "limit_grid": 12} if ctx.get("quick")
                    else {"limit_agents": 100_000})
    doc = {"scenario": str(scenario), "grid": grid, "episodes": episodes, "seed": 0, "settings": settings}
    if kind != "evaluate":
        doc["kind"] = kind
    with atomic_open(d / "sweep.yaml", "w") as f:
        yaml.safe_dump(doc, f, sort_keys=False)
    spec = SweepSpec.load(d / "sweep.yaml")
    rep = run_sweep(spec, d, backend=ctx["backend"], workers=ctx["workers"], address=ctx["address"],
                    progress=ctx["progress"])
    if rep.failures:
        raise ConfigError(f"sweep {name}", list(rep.failures.values())[0], "cells that run")
    with open(rep.results_csv, newline="") as f:
        return list(csv.DictReader(f))


def _num(v):
    return float(v) if v not in ("", None) else float("nan")


def fig_curves(out: Path, ctx: dict) -> str:
    import matplotlib.pyplot as plt

    from ..learn.run import read_progress

    logs = REPO / "benchmarks/results/curves"
    if not logs.is_dir():
        return "skipped: no committed training logs (benchmarks/results/curves) next to this package"
    tasks = sorted(p.name for p in logs.iterdir() if p.is_dir())
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.6))
    rows = []
    for ax, task in zip(np.atleast_1d(axes), tasks):
        groups = defaultdict(list)
        for f in sorted((logs / task).glob("*.csv")):
            m = re.match(r"(mfc|marl_N\d+(?:_steps\d+)?)_seed\d+\.csv$", f.name)
            if m:
                groups[m.group(1)].append([(r["steps"], r["mean_return"]) for r in read_progress(f)
                                           if r["mean_return"] == r["mean_return"]])
        final_mfc = None
        for g, runs in sorted(groups.items(), key=lambda kv: (kv[0] != "mfc", kv[0])):
            n = min(len(r) for r in runs)
            steps = np.array([p[0] for p in runs[0][:n]])
            ys = np.array([[p[1] for p in r[:n]] for r in runs])
            mean, std = ys.mean(axis=0), ys.std(axis=0)
            for s_, m_, d_ in zip(steps, mean, std):
                rows.append([task, g, len(runs), int(s_), float(m_), float(d_)])
            label = "MFC" if g == "mfc" else g.replace("marl_N", "MARL N = ").replace("_steps", ", ")
            line, = ax.plot(steps, mean, lw=1.2 if g == "mfc" else 0.8, label=f"{label} ({len(runs)} seed"
                            f"{'s' if len(runs) > 1 else ''})", ls="-" if "steps" not in g else "--")
            if len(runs) > 1:
                ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
            if g == "mfc":
                final_mfc = float(mean[-1])
        if final_mfc is not None:
            ax.axhline(final_mfc, color="k", ls=":", lw=0.8, label=f"final MFC {final_mfc:.1f}")
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("training return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    write_figure(out / "curves.png", fig)
    plt.close(fig)
    write_csv(out / "curves.csv", ["task", "run", "seeds", "steps", "mean_return", "std_return"], rows)
    return f"{len(rows)} points from {sum(len(list((logs / t).glob('*.csv'))) for t in tasks)} logs"


def fig_snapshots(out: Path, ctx: dict) -> str:
    import matplotlib.pyplot as plt

    from ..env.evaluate import evaluate
    from .plots import snapshots
    from ..scenario import Scenario

    s = Scenario.load(DIAGRAMS / "formation.yaml").with_options(agents=100)
    res = evaluate(s, episodes=1, progress=False)
    pos = res.rollout["positions"]
    fig = snapshots(res.rollout, s.space, f"formation, {s.policy}, N = 100 (return {res.returns[0]:.2f})")
    write_figure(out / "snapshots.png", fig)
    plt.close(fig)
    rows = [[t, i, float(pos[t, i, 0]), float(pos[t, i, 1])] for t in (0, 5, 10, 50) for i in range(pos.shape[1])]
    write_csv(out / "snapshots.csv", ["t", "agent", "x", "y"], rows)
    return f"return {res.returns[0]:.3f}"


def fig_objective_vs_n(out: Path, ctx: dict) -> str:
    import matplotlib.pyplot as plt

    tasks = ("aggregation", "formation", "moving_gaussian")
    fig, axes = plt.subplots(1, len(tasks), figsize=(13, 3.8))
    rows, notes = [], []
    for ax, task in zip(axes, tasks):
        r = _sweep(out, f"objective_vs_n_{task}", DIAGRAMS / f"{task}.yaml",
                   {"agents": NS, "limit": [False]}, ctx["episodes"], ctx)
        lim = _sweep(out, f"limit_{task}", DIAGRAMS / f"{task}.yaml", {"agents": [10], "limit": [True]}, 1, ctx)[0]
        n = np.array([int(x["agents"]) for x in r])
        m = np.array([_num(x["return_mean"]) for x in r])
        ci = np.array([_num(x["return_ci95"]) for x in r])
        ax.errorbar(n, m, yerr=ci, fmt="o-", ms=3, capsize=2, label=f"MFC (shipped), {ctx['episodes']} episodes")
        marl = _marl_points(out, task, ctx)
        budget = MARL_STEPS["quick" if ctx.get("quick") else "full" if ctx.get("full") else "default"]
        ax.errorbar([p[0] for p in marl], [p[1] for p in marl], yerr=[p[2] for p in marl], fmt="s-", ms=3,
                    capsize=2, label=f"MARL trained at N ({budget:,} steps)")
        rows += [[task, "marl", a, b, c, "", ""] for a, b, c in marl]
        lr, le = _num(lim["limit_return"]), _num(lim["limit_error"])
        ax.axhline(lr, color="k", ls="--", lw=1, label=f"mean-field limit {lr:.2f} +- {le:.2f}")
        ax.axhspan(lr - le, lr + le, color="k", alpha=0.08)
        ax.set_xscale("log")
        ax.set_xlabel("N")
        ax.set_ylabel("J_N")
        ax.set_title(task, fontsize=10)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        rows += [[task, "mfc", int(a), float(b), float(c), lr, le] for a, b, c in zip(n, m, ci)]
        notes.append(f"{task}: J_1000 {m[-1]:.2f} vs limit {lr:.2f}")
    fig.tight_layout()
    write_figure(out / "objective_vs_n.png", fig)
    plt.close(fig)
    write_csv(out / "objective_vs_n.csv", ["task", "controller", "agents", "return_mean", "return_ci95", "limit_return",
                                       "limit_error"], rows)
    return "; ".join(notes)


def fig_open_loop(out: Path, ctx: dict) -> str:
    import matplotlib.pyplot as plt

    tasks = ("aggregation", "formation")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    rows = []
    for ax, task in zip(axes, tasks):
        r = _sweep(out, f"open_loop_{task}", DIAGRAMS / f"{task}.yaml",
                   {"control": ["closed_loop", "open_loop"], "agents": [5, 20, 100, 300, 1000]}, ctx["episodes"], ctx)
        for ctl in ("closed_loop", "open_loop"):
            sub = [x for x in r if x["control"] == ctl]
            n = [int(x["agents"]) for x in sub]
            m = [_num(x["return_mean"]) for x in sub]
            ci = [_num(x["return_ci95"]) for x in sub]
            ax.errorbar(n, m, yerr=ci, fmt="o-", ms=3, capsize=2, label=ctl.replace("_", " "))
            rows += [[task, ctl, a, b, c] for a, b, c in zip(n, m, ci)]
        ax.set_xscale("log")
        ax.set_xlabel("N")
        ax.set_ylabel("J_N")
        ax.set_title(f"{task}, shipped policy", fontsize=10)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    write_figure(out / "open_loop.png", fig)
    plt.close(fig)
    write_csv(out / "open_loop.csv", ["task", "control", "agents", "return_mean", "return_ci95"], rows)
    return f"{len(rows)} cells"


def fig_avoidance(out: Path, ctx: dict) -> str:
    import matplotlib.pyplot as plt

    c_reps = [None, 1e-4, 1e-3, 1e-2, 0.1]
    r = _sweep(out, "avoidance", DIAGRAMS / "aggregation.yaml",
               {"max_speed": [None, 0.5], "c_rep": c_reps, "agents": [10, 50, 100, 300]}, ctx["episodes"], ctx)
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    rows = []
    colour = {c: f"C{i}" for i, c in enumerate(c_reps)}        # one colour per c_rep in both panels
    for col, v in enumerate(("", "0.5")):
        for c in c_reps:
            ckey = "" if c is None else f"{c}"
            sub = [x for x in r if x["max_speed"] == v and x["c_rep"] == ckey]
            if not sub or (c is None and v):
                continue
            n = [int(x["agents"]) for x in sub]
            m = [_num(x["return_mean"]) for x in sub]
            ci = [_num(x["return_ci95"]) for x in sub]
            dm = [_num(x["min_distance_min"]) for x in sub]
            st = [x["stable"] for x in sub]
            lab = "no avoidance" if c is None else f"c_rep {c:g}" + ("" if all(s == "True" for s in st) else " (unstable)")
            axes[0, col].errorbar(n, m, yerr=ci, fmt="o-", ms=3, capsize=2, label=lab, color=colour[c])
            axes[1, col].plot(n, dm, "o-", ms=3, label=lab, color=colour[c])
            rows += [[v or "none", "off" if c is None else c, a, b, e, d, s] for a, b, e, d, s in zip(n, m, ci, dm, st)]
        axes[0, col].set_title(f"aggregation, shipped policy, speed limit {v or 'none'}", fontsize=9)
        axes[1, col].set_xlabel("N")
        for ax in axes[:, col]:
            ax.set_xscale("log")
            ax.grid(alpha=0.3)
        axes[0, col].legend(fontsize=7)
    axes[0, 0].set_ylabel("J_N")
    axes[1, 0].set_ylabel("minimal inter-agent distance")
    fig.tight_layout()
    write_figure(out / "avoidance.png", fig)
    plt.close(fig)
    write_csv(out / "avoidance.csv", ["max_speed", "c_rep", "agents", "return_mean", "return_ci95", "min_distance_min",
                                 "stable"], rows)
    return f"{len(rows)} cells"


def fig_flight(out: Path, ctx: dict) -> str:
    import matplotlib.pyplot as plt

    from ..env.evaluate import evaluate
    from ..flight.config import Arena, Fleet
    from ..flight.planning.plan import plan_scenario
    from .plots import snapshots
    from ..scenario import Scenario

    arena, fleet = Arena.load(shipped_file("flight/arena.yaml")), Fleet.load(shipped_file("flight/crazyflies.yaml"))
    s = plan_scenario(Scenario.load(DIAGRAMS / "moving_gaussian_flight.yaml"), arena, fleet)
    res = evaluate(s, episodes=ctx["episodes"], progress=False)
    m = res.metrics()
    fig = snapshots(res.rollout, s.space, f"flight scenario: {s.agents} agents, open loop, c_rep "
                                          f"{s.avoidance.c_rep:g}, speed limit {s.avoidance.max_speed:g}")
    write_figure(out / "flight.png", fig)
    plt.close(fig)
    write_csv(out / "flight.csv", ["episodes", "return_mean", "return_ci95", "min_distance_min", "min_distance_mean",
                              "stable"],
         [[m["episodes"], m["return"]["mean"], m["return"]["ci95"], m["min_distance"]["min"],
           m["min_distance"]["mean"], m["avoidance"]["stable"]]])
    return f"return {m['return']['mean']:.2f} +- {m['return']['ci95']:.2f}, min distance {m['min_distance']['min']:.3f}"


_FIGS = {"curves": fig_curves, "snapshots": fig_snapshots, "objective_vs_n": fig_objective_vs_n,
         "open_loop": fig_open_loop, "avoidance": fig_avoidance, "flight": fig_flight}


def reproduce(out: str | Path, full: bool = False, episodes: int | None = None, only: list[str] | None = None,
              backend: str = "local", workers: int | None = None, address: str | None = None,
              progress: bool = True, log=print, quick: bool = False) -> dict[str, str]:
    """Write every figure (PNG + CSV) under ``out``; returns one line per figure.
    ``quick``: a smoke run (N in {2, 5} or so, 2,000-particle limits)."""
    names = list(only or FIGURES)
    bad = [n for n in names if n not in _FIGS]
    if bad:
        raise ConfigError("--only", bad[0], ", ".join(FIGURES))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = {"episodes": episodes or (100 if full else 10), "backend": backend, "workers": workers, "address": address,
           "progress": progress, "quick": quick, "full": full}
    done = {}
    for n in names:
        t0 = time.perf_counter()
        summary = _FIGS[n](out, ctx)
        done[n] = f"{summary} ({time.perf_counter() - t0:.0f} s)"
        log(f"{n}: {done[n]}")
    return done
