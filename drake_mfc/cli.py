"""The ``drake-mfc`` command line.

    drake-mfc evaluate diagrams/formation.yaml --policy oracle --episodes 100 --out runs/formation

Each subcommand is a small function over a validated :class:`Scenario`; library
errors become one line on stderr and exit code 2, never a traceback.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from .errors import DrakeMfcError


def _int_at_least(low: int):
    """argparse type: an integer >= low."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{v} is not allowed; give an integer >= {low}")
        return v
    return parse


_positive_int, _nonneg_int = _int_at_least(1), _int_at_least(0)


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"{text} is not allowed; give a finite number >= 0")
    return v


def _run_options(p: argparse.ArgumentParser, default_episodes: int = 100) -> None:
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file, e.g. diagrams/formation.yaml")
    p.add_argument("--policy", metavar="P",
                   help="policy file (.safetensors), a shipped policy (policies/<task>) or a built-in "
                        "controller (zero, random, rules, oracle); default: the scenario's policy")
    p.add_argument("--agents", type=_positive_int, metavar="N", help="swarm size (default: the scenario's)")
    p.add_argument("--episodes", type=_positive_int, default=default_episodes, metavar="K",
                   help=f"number of episodes; episode k uses seed S+k (default: {default_episodes})")
    p.add_argument("--seed", type=_nonneg_int, metavar="S", help="seed of episode 0 (default: the scenario's)")
    p.add_argument("--c-rep", type=_nonneg_float, metavar="C",
                   help="switch potential-field collision avoidance on with repulsion coefficient C")
    p.add_argument("--no-avoidance", action="store_true", help="switch collision avoidance off")
    p.add_argument("--max-speed", type=_positive_float, metavar="V",
                   help="avoidance speed limit: saturate each agent's velocity norm at V (swarm units per unit "
                        "time) before every Euler substep (default: the scenario's avoidance.max_speed, null = none)")
    p.add_argument("--open-loop", action="store_true",
                   help="decentralised open-loop control with decision rules fixed by one large-swarm rollout")
    p.add_argument("--out", metavar="DIR", help="output folder (default: runs/<scenario>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _scenario(args):
    from .scenario import Scenario

    if args.c_rep is not None and args.no_avoidance:
        raise DrakeMfcError("--c-rep and --no-avoidance contradict each other; give one of them")
    s = Scenario.load(args.scenario)
    if args.policy is None and getattr(s, "policy_defaulted", False) and not getattr(args, "quiet", False):
        print(f"notice: {args.scenario} has no 'policy:' key; using the default controller {s.policy!r} "
              "(give --policy or add policy: to the file)", file=sys.stderr)
    return s.with_options(agents=args.agents, seed=args.seed, policy=args.policy, c_rep=args.c_rep,
                          open_loop=True if args.open_loop else None,
                          avoidance=False if args.no_avoidance else None,
                          max_speed=getattr(args, "max_speed", None))


def cmd_evaluate(args) -> int:
    from .evaluate import evaluate

    s = _scenario(args)
    out = Path(args.out or Path("runs") / (s.name or s.task))
    _check_out_dir(out)
    if args.limit:
        from .limit import check_memory
        check_memory(args.limit_agents, 1, s.space.dim, False, "mean-field limit swarm")
    res = evaluate(s, episodes=args.episodes, progress=not args.quiet)
    m = res.metrics()
    if args.limit:
        from .limit import limit_return
        lim = limit_return(s, agents=args.limit_agents, progress=not args.quiet)
        m["limit"] = lim.to_dict()
    _write_run(out, s, m, res.rollout, f"{s.name or s.task}: {s.policy}, N = {s.agents}, episode 0 (seed {s.seed})")
    _print_metrics(s, m)
    if "limit" in m:
        li = m["limit"]
        print(f"mean-field limit ({li['method']}, {li['agents']:,} particles x {li['replicas']}): return "
              f"{li['return']:.4f} +- {li['error_estimate']:.4f} (error estimate)")
    print(f"wrote {out}/metrics.json, rollout.npz, snapshots.png, scenario.yaml")
    return 0


def _warn_unstable(m: dict) -> None:
    from .evaluate import stability_warning

    w = stability_warning(m["avoidance"])
    if w:
        print(w, file=sys.stderr)


def _check_out_dir(out: Path) -> None:
    """Refuse an output folder that cannot be one, before any work starts."""
    import os

    if out.exists() and not out.is_dir():
        raise DrakeMfcError(f"--out {out}: is a file; give a folder for the outputs")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK):
        raise DrakeMfcError(f"--out {out}: {probe} is not a writable folder")


def _write_run(out: Path, s, metrics: dict, rollout: dict, title: str) -> None:
    """metrics.json, rollout.npz, snapshots.png and the resolved scenario.yaml (each atomically)."""
    from .io import atomic_open, write_figure, write_json, write_npz
    from .plots import snapshots

    write_json(out / "metrics.json", metrics)
    write_npz(out / "rollout.npz", rollout)
    with atomic_open(out / "scenario.yaml", "w") as f:
        yaml.safe_dump(s.to_dict(), f, sort_keys=False)
    fig = snapshots(rollout, s.space, title)
    write_figure(out / "snapshots.png", fig)
    import matplotlib.pyplot as plt
    plt.close(fig)


def _print_metrics(s, m: dict) -> None:
    r, md = m["return"], m["min_distance"]
    av = ("avoidance off" if s.c_rep is None else f"c_rep = {s.c_rep:g}" + (
        f", max_speed = {s.avoidance.max_speed:g}" if s.avoidance.max_speed is not None else ""))
    print(f"{s.name or s.task}: policy {s.policy}, N = {s.agents}, {m['episodes']} episode(s), "
          f"{'open' if s.open_loop else 'closed'} loop, {av}")
    if m["episodes"] == 1:
        print(f"return {r['mean']:.4f} (one episode: no confidence interval)")
    else:
        print(f"return {r['mean']:.4f} +- {r['ci95']:.4f} (95% CI), std {r['std']:.4f}")
    if md["min"] is None or md["min"] == float("inf"):
        print("min inter-agent distance: none (one agent)")
    else:
        print(f"min inter-agent distance: mean {md['mean']:.4f}, min {md['min']:.4f}")
    a = m.get("avoidance", {})
    if a.get("enabled") and a.get("max_step_ratio") is not None:
        print(f"avoidance {'stable' if a['stable'] else 'UNSTABLE'}: largest substep {a['max_step']:.4g}, "
              f"step ratio {a['max_step_ratio']:.3g} (safe <= {a['stable_fraction']:g})")
    _warn_unstable(m)


def cmd_simulate(args) -> int:
    import numpy as np
    from tqdm.auto import tqdm

    from .diagram import build_diagram
    from .evaluate import EvalResult
    from .export import meshcat_html, write_trajectories_mcap
    from .io import atomic_open

    s = _scenario(args)
    out = Path(args.out or Path("runs") / f"{s.name or s.task}-diagram")
    _check_out_dir(out)
    sd = build_diagram(s)
    rollouts = []
    for k in tqdm(range(args.episodes), desc=f"simulate {s.name or s.task}", unit="episode",
                  disable=None if not args.quiet else True, leave=False):
        rollouts.append(sd.simulate(s.seed + k))
    first = rollouts[0]
    av_on = first.max_step is not None
    res = EvalResult(s, s.policy, np.array([r.episode_return for r in rollouts]),
                     np.array([r.min_distance for r in rollouts]), first.arrays(),
                     np.array([r.max_step for r in rollouts]) if av_on else None,
                     np.array([r.max_step_ratio for r in rollouts]) if av_on else None)
    m = res.metrics()
    _write_run(out, s, m, first.arrays(),
               f"{s.name or s.task} (Drake diagram): {s.policy}, N = {s.agents}, episode 0 (seed {s.seed})")
    write_trajectories_mcap(out / "trajectories.mcap", first.positions, s, s.seed)
    written = "metrics.json, rollout.npz, trajectories.mcap, snapshots.png, scenario.yaml"
    if args.html:
        with atomic_open(out / "replay.html", "w") as f:
            f.write(meshcat_html(first.positions, s))
        written += ", replay.html"
    _print_metrics(s, m)
    print(f"wrote {out}/{{{written}}}")
    return 0


_GRAPH_FORMATS = (".dot", ".svg", ".png")


def cmd_graph(args) -> int:
    import shutil
    import subprocess

    from .diagram import build_diagram
    from .io import atomic_open

    out = Path(args.output)
    if out.suffix not in _GRAPH_FORMATS:
        raise DrakeMfcError(f"-o {out}: unknown format {out.suffix or '(none)'!r}; "
                            f"allowed: {', '.join(_GRAPH_FORMATS)}")
    s = _scenario(args)
    dot_text = build_diagram(s).graphviz(max_depth=1)
    if out.suffix == ".dot":
        with atomic_open(out, "w") as f:
            f.write(dot_text)
    else:
        exe = shutil.which("dot")
        if exe is None:
            raise DrakeMfcError("Graphviz's 'dot' program is not installed, so only -o FILE.dot works; "
                                "install it with 'apt-get install graphviz' (Debian/Ubuntu), "
                                "'brew install graphviz' (macOS) or 'conda install graphviz'")
        try:
            p = subprocess.run([exe, f"-T{out.suffix[1:]}"], input=dot_text.encode(), capture_output=True,
                               timeout=120)
        except subprocess.TimeoutExpired:
            raise DrakeMfcError("Graphviz's dot took more than 120 s") from None
        if p.returncode != 0:
            raise DrakeMfcError(f"Graphviz's dot failed: {p.stderr.decode(errors='replace').strip()}")
        with atomic_open(out, "wb") as f:
            f.write(p.stdout)
    if not args.quiet:
        print(f"wrote {out}")
    return 0


def cmd_info(args) -> int:
    import json

    from .learn.policy import load_policy_named

    pol = load_policy_named(args.policy)
    h = dict(pol.header)
    if args.json:
        print(json.dumps({"path": pol.path, **h}, indent=2, default=str))
        return 0
    print(f"{pol.path}")
    order = ("format", "version", "mode", "task", "network", "obs_dim", "act_dim", "hidden", "activation",
             "obs_scale", "slots", "space", "agents", "scenario", "seed", "steps", "command")
    for k in [k for k in order if k in h] + sorted(set(h) - set(order)):
        print(f"  {k}: {h[k]}")
    return 0


def _positive_float(text: str) -> float:
    v = _nonneg_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not allowed; give a number > 0")
    return v


def _unit_float(text: str) -> float:
    v = _nonneg_float(text)
    if v > 1:
        raise argparse.ArgumentTypeError(f"{text} is not allowed; give a number in [0, 1]")
    return v


def _backend_options(p: argparse.ArgumentParser) -> None:
    """The sweep engine's options, shared by ``sweep`` and ``reproduce``."""
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: processes on this machine (default); ray: Ray tasks (a local Ray on 127.0.0.1, "
                        "or an existing cluster with --address)")
    p.add_argument("--address", metavar="ADDR", help="an existing Ray cluster, e.g. 10.0.0.5:6379 or ray://host:10001")
    p.add_argument("--workers", type=_positive_int, metavar="K", help="parallel cells (default: the cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("true", "yes", "1", "on"):
        return True
    if t in ("false", "no", "0", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r}: give true or false")


def _widths(text: str) -> tuple[int, ...]:
    try:
        w = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated layer widths, e.g. 256,256") from None
    if not w or min(w) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: layer widths must be >= 1")
    return w


#: (option, PPOConfig field, argparse type, help) for every hyperparameter
_PPO_OPTIONS = [
    ("--lr", "lr", _positive_float, "Adam learning rate (preset shipped: 3e-4; paper, Table I: 5e-5)"),
    ("--lr-schedule", "lr_schedule", str, "constant, or linear (lr x (1 - steps so far / --steps))"),
    ("--reward-scale", "reward_scale", _positive_float, "factor on the rewards the value net and GAE see (logged "
                                                        "returns stay unscaled; 0.01 makes returns of order 1)"),
    ("--gamma", "gamma", _unit_float, "discount factor"),
    ("--lambda", "lam", _unit_float, "GAE lambda"),
    ("--kl-coeff", "kl_coeff", _nonneg_float, "initial KL penalty coefficient"),
    ("--kl-target", "kl_target", _nonneg_float, "KL target of the coefficient adaptation"),
    ("--clip", "clip", _positive_float, "surrogate ratio clip"),
    ("--vf-clip", "vf_clip", _positive_float, "clamp of the squared value error"),
    ("--vf-coeff", "vf_coeff", _nonneg_float, "value loss coefficient"),
    ("--entropy-coeff", "entropy_coeff", _nonneg_float, "entropy bonus coefficient"),
    ("--train-batch", "train_batch", _positive_int, "environment steps per train batch"),
    ("--minibatch", "minibatch", _positive_int, "samples per SGD minibatch"),
    ("--sgd-iters", "sgd_iters", _positive_int, "SGD passes per train batch"),
    ("--hidden", "hidden", _widths, "hidden layer widths of both networks"),
    ("--network", "network", str, "policy network: mlp (the paper's) or binwise (one network shared by the bins, "
                                  "reading the task slots as each bin sees them; task_allocation_slots only)"),
    ("--num-envs", "num_envs", _positive_int, "swarms stepped together"),
    ("--train-target-samples", "target_samples", _positive_int,
     "formation / moving Gaussian: target samples of the training reward (evaluation keeps the scenario's)"),
    ("--obs-scale", "obs_scale", _positive_float, "constant factor on observations inside the networks"),
    ("--init", "init", str, "warm start: none, or rules (behaviour cloning of the task's rules controller "
                            "before PPO; MFC only)"),
    ("--init-episodes", "init_episodes", _positive_int, "--init rules: episodes to clone from (their steps count)"),
    ("--init-std", "init_std", _positive_float, "--init rules: action standard deviation after cloning"),
    ("--init-epochs", "init_epochs", _positive_int, "--init rules: passes of the cloning regression"),
    ("--init-rounds", "init_rounds", _nonneg_int, "--init rules: DAgger rounds (episodes acting with the cloned "
                                                   "policy, labelled by the rules, then a refit)"),
    ("--init-occupied-only", "init_occupied_only", _bool,
     "--init rules: true: the cloning regression counts only the bins that hold agents"),
    ("--bc-coeff", "bc_coeff", _nonneg_float, "weight of a behaviour-cloning term in the PPO loss (squared distance "
                                              "of the policy mean to the rules controller's rules; 0: plain PPO)"),
    ("--init-log-std", "init_log_std", float, "a policy's initial log standard deviation without a warm start; "
                                             "None: RLlib's initialisation, about 0"),
    ("--checkpoint-every", "checkpoint_every", _nonneg_int, "train batches between checkpoints (0: only at the end)"),
]


def cmd_train(args) -> int:
    from .learn import PPOConfig, train
    from .learn.config import preset_key, preset_settings
    from .learn.run import read_progress, resume_settings
    from .scenario import Scenario

    out = Path(args.out)
    command = "drake-mfc " + " ".join(sys.argv[1:] if args.argv is None else args.argv)
    given = [opt for opt, field, _, _ in _PPO_OPTIONS if getattr(args, field) is not None and field != "checkpoint_every"]
    given += [o for o, v in (("--mode", args.mode), ("--seed", args.seed), ("--agents", args.agents),
                             ("--preset", args.preset), ("--overwrite", args.overwrite or None)) if v is not None]
    if args.resume:
        if given:
            raise DrakeMfcError(f"--resume takes every setting from {out}/checkpoint.safetensors; only --steps and "
                                f"--checkpoint-every may be given (got {', '.join(given)})")
        s, saved = resume_settings(out)
        asked = Scenario.load(args.scenario)
        if {**asked.to_dict(), "name": ""} != {**s.to_dict(), "name": ""}:
            raise DrakeMfcError(f"--resume: {args.scenario} is not the scenario the run in {out} was trained on "
                                f"(see {out}/config.yaml)")
        cfg = saved.replace(**{k: v for k, v in (("steps", args.steps), ("checkpoint_every", args.checkpoint_every))
                               if v is not None})
        if args.steps is None:
            raise DrakeMfcError(f"--resume: give --steps larger than the run's {saved.steps} to continue it")
        print(f"resuming {out}: {cfg.mode}, seed {cfg.seed}, every setting from the checkpoint; "
              f"--steps {cfg.steps}", file=sys.stderr)
    else:
        s = Scenario.load(args.scenario).with_options(agents=args.agents)
        preset = args.preset or "shipped"
        preset_kw = preset_settings(preset, preset_key(s), args.mode or "mfc")
        kw = dict(preset_kw)
        kw.update({field: getattr(args, field) for _, field, _, _ in _PPO_OPTIONS if getattr(args, field) is not None})
        cfg = PPOConfig(mode=args.mode or "mfc", steps=args.steps if args.steps is not None else 1_000_000,
                        seed=args.seed if args.seed is not None else 0, **kw)
        if not args.quiet:
            shown = ", ".join(f"{k} {v}" for k, v in sorted(preset_kw.items()))
            print(f"train {s.name or s.task}: preset {preset}" + (f" ({shown})" if shown else " (Table I)")
                  + f", {cfg.steps} steps, batch {cfg.train_batch}, lr {cfg.lr:g}", file=sys.stderr)
    from .learn.run import EVAL_EVERY
    from .learn.score import EVAL_EPISODES

    t = train(s, cfg, out, resume=args.resume, progress=not args.quiet, command=command, overwrite=args.overwrite,
              eval_every=EVAL_EVERY if args.eval_every is None else args.eval_every,
              eval_episodes=EVAL_EPISODES if args.eval_episodes is None else args.eval_episodes,
              stop_score=args.stop_at_score)
    all_rows = read_progress(out / "progress.csv")
    rows = [r for r in all_rows if r["mean_return"] == r["mean_return"]]
    last = rows[-1]["mean_return"] if rows else float("nan")
    scored = [r for r in all_rows if r["score"] == r["score"]]
    tail = ""
    if scored:
        tail = f", score {scored[-1]['score']:.3f} (best {max(r['score'] for r in scored):.3f})"
        for goal in (0.8, 0.9):
            hit = next((r for r in scored if r["score"] >= goal), None)
            if hit is not None:
                tail += f"; {goal} first at {hit['steps']} steps, {hit['elapsed_s']:.0f} s"
    print(f"{s.name or s.task}: PPO {cfg.mode}, N = {s.agents}, {t.steps} steps, {t.iteration} train batches, "
          f"last mean return {last:.3f}{tail}")
    print(f"wrote {out}/policy.safetensors, progress.csv, curve.png, config.yaml, checkpoint.safetensors")
    return 0


DEFAULT_FLIGHT_SCENARIO = "diagrams/moving_gaussian_flight.yaml"
DEFAULT_ARENA = "flight/arena.yaml"
DEFAULT_FLEET = "flight/crazyflies.yaml"


def _check_output(path: Path, suffixes: tuple[str, ...], option: str) -> None:
    """Refuse a bad output path before any work starts."""
    if path.suffix not in suffixes:
        raise DrakeMfcError(f"{option} {path}: give a file ending in {' or '.join(suffixes)}")
    if path.is_dir():
        raise DrakeMfcError(f"{option} {path}: is a folder; give a file name")
    _check_out_dir(path.parent)


def _print_plan_report(checks, closed, budget, arena, no_check: bool) -> None:
    """Every check, the closed-loop figures per drone and the separation budget."""
    for c in checks:
        if c.name != "separation_budget":
            print("  " + c.describe())
    if closed is not None:
        lim = closed.limits
        print(f"  closed loop ({closed.model}, {arena.closed_loop_rate:g} Hz, take-off to landing, "
              f"{closed.seconds:.1f} s): thrust limit {lim['thrust_max']:.3f} N (hover {lim['hover_thrust']:.3f} N), "
              f"motors up to {lim['rotor_speed_max']:.0f} rad/s")
        print(f"    times from the trajectory start (take-off at {-closed.timeline['start']:g} s)")
        print("    drone   max error (m)   at (s)   RMS (m)   peak thrust (N)   peak motor (rad/s)   peak tilt (deg)")
        for d in closed.per_drone:
            print(f"    {d['name']:<7} {d['max_error']:>13.4f} {d['max_error_t'] - closed.timeline['start']:>8.2f} {d['rms_error']:>9.4f} "
                  f"{d['peak_thrust']:>17.3f} {d['peak_motor']:>20.0f} {d['peak_tilt']:>17.1f}")
        tl = closed.timeline
        print(f"    departure (first 2 s of the trajectory): largest error "
              f"{closed.error_in(tl['start'], tl['start'] + 2.0):.4f} m; take-off "
              f"{closed.error_in(0.0, tl['start']):.4f} m; landing {closed.error_in(tl['end'], tl['done']):.4f} m")
    elif no_check:
        print("  closed-loop check skipped (--no-check): tracking, motors, tilt and flown separation were not "
              "checked; the budget assumes 2 x closed_loop.max_tracking_error")
    print("  " + budget.describe())


def cmd_plan(args) -> int:
    import time

    from .flight.config import Arena, Fleet
    from .flight.plan import make_plan, plan_scenario
    from .flight.planfile import write_plan
    from .io import write_figure
    from .plots import plan_figure
    from .scenario import Scenario

    arena, fleet = Arena.load(args.arena), Fleet.load(args.fleet)
    s = Scenario.load(args.scenario).with_options(seed=args.seed, policy=args.policy, c_rep=args.c_rep)
    out = Path(args.out or Path("flight/plans") / f"{s.name or s.task}.mcap")
    _check_output(out, (".mcap",), "--out")
    png = out.with_suffix(".png")
    t0 = time.perf_counter()
    if not args.quiet:
        c_rep = plan_scenario(s, arena, fleet).avoidance.c_rep
        print(f"planning {s.name or s.task}: {len(fleet)} drones ({', '.join(fleet.names)}), policy {s.policy}, "
              f"open loop, c_rep = {c_rep:g}{' (the arena c_rep_min)' if c_rep != s.avoidance.c_rep else ''}, "
              f"speed limit {arena.speed_margin:g} x v_max"
              + ("" if args.no_check or not arena.closed_loop_enabled else "; then the closed-loop check"),
              file=sys.stderr)
    plan = make_plan(s, arena, fleet, epochs=args.epochs, closed_loop=False if args.no_check else None)
    write_plan(plan, out)
    import matplotlib.pyplot as plt
    fig = plan_figure(plan)
    write_figure(png, fig)
    plt.close(fig)
    m = plan.margins
    print(f"plan {out}: {len(plan.names)} drones, {plan.epochs} epochs = {plan.duration:.1f} s "
          f"(ramps of {arena.ramp_duration:g} s in and out), {m['pieces_per_drone']} pieces per drone in the "
          f"{plan.trajectory_format} format ({plan.format_reason}; {max(len(i) for i in plan.images)} of 4096 bytes); "
          f"return {plan.episode_return:.3f} (swarm units); {time.perf_counter() - t0:.1f} s")
    _print_plan_report(plan.checks, plan.closed, plan.budget, arena, args.no_check or not arena.closed_loop_enabled)
    print(f"wrote {out} and {png}")
    return 0


def _plan_context(pf, args):
    """The arena and fleet a plan file is checked against: the files given, else
    the copies recorded in the plan."""
    import yaml as _yaml

    from .flight.config import Arena, Fleet

    arena = Arena.load(args.arena) if args.arena else Arena.from_dict(
        _yaml.safe_load(pf.metadata.get("arena", "")) or {}, "the plan's arena")
    fleet = Fleet.load(args.fleet) if args.fleet else Fleet.from_dict(
        _yaml.safe_load(pf.metadata.get("fleet", "")) or {}, "the plan's fleet")
    return arena, fleet


def _plan_file_args(p) -> None:
    p.add_argument("plan", metavar="PLAN.mcap", help="a plan written by 'drake-mfc plan'")
    p.add_argument("--arena", metavar="FILE", help="arena file (default: the copy recorded in the plan)")
    p.add_argument("--fleet", metavar="FILE", help="Crazyswarm2 crazyflies.yaml (default: the copy in the plan)")


def cmd_check(args) -> int:
    import types

    from .errors import PlanError
    from .flight.plan import check_plan, closed_loop_checks, separation_budget
    from .flight.planfile import read_plan
    from .flight.preflight import plan_matches_fleet

    pf = read_plan(args.plan, with_poses=False)
    arena, fleet = _plan_context(pf, args)
    problems = plan_matches_fleet(pf, fleet, arena.preflight_position_tolerance, arena.takeoff_height)
    if problems:
        raise PlanError(f"{args.plan} does not match the fleet it is checked against", problems)
    names = pf.names
    polys = [pf.polys[n] for n in names]
    checks = check_plan(polys, names, arena, images=[pf.images[n] for n in names],
                        trajectory_format=pf.trajectory_format)
    closed = None
    if not args.no_check:
        closed = closed_loop_checks(polys, names, arena, fleet, checks)
    budget = separation_budget(checks, names, arena, fleet, closed)
    checks.append(budget.check)
    print(f"check {args.plan}: {len(names)} drones, {polys[0].duration:.1f} s, {polys[0].n_pieces} "
          f"{pf.trajectory_format} pieces per drone; arena {arena.source}, fleet {fleet.source}")
    _print_plan_report(checks, closed, budget, arena, args.no_check)
    if args.figure:
        import matplotlib.pyplot as plt

        from .io import write_figure
        from .plots import plan_figure
        view = types.SimpleNamespace(names=names, polys=polys, arena=arena, closed=closed,
                                     duration=max(p.duration for p in polys))
        fig = plan_figure(view, title=f"check of {args.plan}")
        write_figure(Path(args.figure), fig)
        plt.close(fig)
        print(f"wrote {args.figure}")
    failed = [c for c in checks if not c.ok]
    if failed:
        from .flight.plan import remedies

        raise PlanError(f"{args.plan} failed {len(failed)} check(s): do not fly it",
                        [c.describe() for c in failed] + remedies(failed, arena))
    print(f"{args.plan}: every check passed")
    return 0


def cmd_export(args) -> int:
    from .flight.crazyswarm2 import export_crazyswarm2
    from .flight.planfile import read_plan

    import yaml as _yaml

    from .io import load_yaml

    pf = read_plan(args.plan, with_poses=False)
    arena, fleet = _plan_context(pf, args)
    # the lab's own file (types, firmware parameters, broadcasts) where there is one, else the plan's copy
    recorded = pf.metadata.get("fleet_file", "")
    src = args.fleet or (recorded if recorded and Path(recorded).is_file() else None)
    raw = load_yaml(src, "fleet") if src else _yaml.safe_load(pf.metadata.get("fleet", "")) or {}
    written = export_crazyswarm2(pf, raw, arena, Path(args.crazyswarm2), plan_path=args.plan)
    print(f"wrote {len(written)} files to {args.crazyswarm2}: " + ", ".join(p.name for p in written))
    print(f"fly it with Crazyswarm2: ros2 launch crazyflie launch.py crazyflies_yaml_file:="
          f"{Path(args.crazyswarm2).resolve() / 'crazyflies.yaml'}, then python3 "
          f"{Path(args.crazyswarm2) / 'fly_plan.py'}")
    return 0


def _print_emulated(emu) -> None:
    for name, d in emu.drones.items():
        sm = d.summary()
        ev = ", ".join(f"{k} {v}" for k, v in sm["events"].items() if k not in ("mem_read", "mem_write")) or "nothing"
        err = f"; errors: {'; '.join(sm['errors'])}" if sm["errors"] else ""
        print(f"  emulated {name} ({sm['uri']}): {sm['packets']} packets ({sm['dropped']} dropped); {ev}; "
              f"{sm['state']} at {sm['position']}{err}")


#: round trips a second the emulated fleet shares, as one Crazyradio serves them
EMULATED_RADIO_RATE = 1000.0


def _emulated_fleet(fleet, faults=None, rate=EMULATED_RADIO_RATE):
    from .flight.emulator import EmulatedFleet

    return EmulatedFleet.for_fleet(fleet, faults, rate=rate)


def _mocap_for(fleet, names, args, emulated: bool):
    """The motion-capture forwarder for the robots whose type enables it (None if none)."""
    from .flight.config import MocapSystem
    from .flight.setup import MocapForwarder

    tracked = [n for n in names if fleet.uses_mocap(n)]
    if not tracked:
        return None
    system = MocapSystem.parse(args.mocap) if args.mocap else fleet.motion_capture
    if system is None and emulated:
        bodies = ";".join(f"{n}({x},{y},{z},1,0,0,0)" for n in tracked
                          for x, y, z in [fleet.robot(n).initial_position])
        system = MocapSystem("mock", (("rigid_bodies", bodies), ("frequency", "50")))
    if system is None:
        raise DrakeMfcError(f"robots {', '.join(tracked)} are positioned by motion capture (robot_types "
                            "motion_capture.enabled) but no system is given: add --mocap TYPE@HOST or a "
                            "top-level motion_capture: {type, hostname} to the fleet file")
    fwd = MocapForwarder(system, tracked)
    try:
        fwd.check()
    except BaseException:
        fwd.close()
        raise
    print(f"motion capture {system.describe()}: tracking {', '.join(tracked)}; forwarding extpose")
    return fwd


def cmd_upload(args) -> int:
    import contextlib

    from .errors import UploadError
    from .flight.link import default_connect_timeout, toc_cache_dir
    from .flight.planfile import read_plan
    from .flight.preflight import plan_matches_fleet

    plan = read_plan(args.plan)
    arena, fleet = _plan_context(plan, args)          # --fleet defaults to flight/crazyflies.yaml here
    toc = toc_cache_dir(args.toc_cache)
    # checked here too (upload checks it again), so that nothing starts, motion capture included
    problems = plan_matches_fleet(plan, fleet, arena.preflight_position_tolerance, arena.takeoff_height)
    if problems:
        raise UploadError(f"{args.plan} was not made for {args.fleet}; nothing was sent", problems)
    timeout = args.connect_timeout or default_connect_timeout([fleet.robot(n).uri for n in plan.names])
    emu_ctx = _emulated_fleet(fleet) if args.emulate else contextlib.nullcontext(None)
    with emu_ctx as emu:
        if emu is not None:
            print(f"emulating {len(emu.drones)} Crazyflies on 127.0.0.1 (a dry run: nothing leaves this machine; "
                  f"one emulated radio at {EMULATED_RADIO_RATE:g} round trips/s)")
        mocap = _mocap_for(fleet, plan.names, args, emu is not None) if args.start else None
        try:
            return _upload_and_fly(args, plan, fleet, arena, toc, timeout, mocap, emu)
        finally:
            if mocap is not None:
                mocap.close()


def _upload_and_fly(args, plan, fleet, arena, toc, timeout, mocap, emu) -> int:
    import time as _time

    from .errors import UploadError
    from .flight.fly import fly, tracking_error
    from .flight.upload import upload

    print(f"connecting to {len(plan.names)} drones (connect timeout {timeout:g} s, TOC cache {toc})")
    t0 = _time.monotonic()
    report, links = upload(plan, fleet, arena=arena, preflight=args.start, connect_timeout=timeout,
                           op_timeout=args.timeout, retries=args.retries, parallel=not args.sequential,
                           progress=not args.quiet, keep_links=args.start, toc_cache=toc, mocap=mocap)
    for r in report.results.values():
        print("  " + r.describe())
    if not report.ok:
        what = "connecting and checking the fleet file" if report.stage == "connect" else \
            ("set-up and pre-flight checks" if args.start else "set-up and upload")
        print(f"drake-mfc: {what} failed for {len(report.failures)} of {len(report.results)} drone(s): "
              + "; ".join(f"{n}: {w}" for n, w in report.failures.items())
              + "; no drone was told to take off", file=sys.stderr)
        if emu is not None:
            _print_emulated(emu)
        return 1
    print(f"uploaded {len(report.results)} drones in {report.seconds:.2f} s "
          f"({'parallel' if not args.sequential else 'sequential'}); every plan verified on board"
          + ("; every pre-flight check passed" if args.start else ""))
    if not args.start:
        if emu is not None:
            _print_emulated(emu)
        return 0
    print(f"taking off {_time.monotonic() - t0:.1f} s after the upload began")
    rc, flight = 0, None
    try:
        flight = fly(plan, links, fleet, arena)
    except UploadError as e:
        flight = getattr(e, "flight", None)
        print(f"drake-mfc: {e}", file=sys.stderr)
        rc = 1
    if flight is not None and any(len(v) for v in flight.samples.values()):
        _write_flown(args, plan, flight, tracking_error(plan, flight))
    if rc == 0:
        print("flight done: every drone landed and stopped; no fault")
    if emu is not None:
        _print_emulated(emu)
    return rc


def _write_flown(args, plan, flight, errors) -> None:
    import json

    import matplotlib.pyplot as plt

    from .flight.planfile import write_flown
    from .io import write_figure
    from .plots import flown_figure

    out = Path(args.flown) if args.flown else Path(args.plan).with_suffix(".flown.mcap")
    meta = {"start_method": flight.start_method, "start_spread_s": repr(flight.start_spread),
            "takeoff_spread_s": repr(flight.takeoff_spread), "faults": json.dumps(flight.faults),
            "tracking_error_max_m": json.dumps({n: float(e[:, 1].max()) if len(e) else None
                                                for n, e in errors.items()}),
            "vbat_min_v": json.dumps({n: float(s[:, 4].min()) if len(s) else None
                                      for n, s in flight.samples.items()})}
    write_flown(plan.metadata, plan.names, flight.samples, out, meta)
    fig = flown_figure(plan, flight, errors)
    write_figure(out.with_suffix(".png"), fig)
    plt.close(fig)
    worst = {n: f"{e[:, 1].max():.3f}" for n, e in errors.items() if len(e)}
    print(f"wrote the flown log {out} and {out.with_suffix('.png')}; largest tracking error (m): "
          + ", ".join(f"{n} {v}" for n, v in worst.items()))


def cmd_emulate(args) -> int:
    import time as _time

    from .flight.config import Fleet
    from .flight.emulator import EmulatedFleet, Faults
    from .io import write_json

    if args.drones is not None:
        robots = [(f"cf{i + 1:02d}", f"udp://127.0.0.1:{args.base_port + i}") for i in range(args.drones)]
        fleet = None
    else:
        fleet = Fleet.load(args.fleet)
        robots = [(r.name, r.uri) for r in fleet.robots]
    names = [n for n, _ in robots]
    faulty = args.faulty or names
    unknown = sorted(set(faulty) - set(names))
    if unknown:
        raise DrakeMfcError(f"--faulty {unknown[0]}: not an emulated drone ({', '.join(names)})")
    f = Faults(loss=args.loss, delay=args.delay, silent_after=args.silent_after, memory_size=args.memory_size,
               corrupt_readback=args.corrupt_readback, battery=args.battery, refuse_arming=args.refuse_arming,
               standing_offset=tuple(args.wrong_spot) if args.wrong_spot else (0.0, 0.0, 0.0),
               link_lost_after=args.link_lost_after, drift_after=args.drift_after)
    faults = {n: f for n in faulty} if f != Faults() else {}
    rate = None if args.rate == 0 else args.rate
    emu = EmulatedFleet.for_fleet(fleet, faults, rate=rate) if fleet is not None else \
        EmulatedFleet(robots, faults, rate=rate)
    with emu:
        print(f"emulating {len(robots)} Crazyflies: " + ", ".join(f"{n} {u}" for n, u in robots))
        print("Ctrl-C to stop" + (f" (or after {args.duration:g} s)" if args.duration else ""), flush=True)
        t_end = _time.monotonic() + args.duration if args.duration else None
        try:
            while t_end is None or _time.monotonic() < t_end:
                _time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        _print_emulated(emu)
        if args.record:
            write_json(args.record, {n: {**d.summary(), "log": [{"t": e.t, "kind": e.kind, **e.data}
                                                                 for e in d.events]}
                                     for n, d in emu.drones.items()})
            print(f"wrote {args.record}")
    return 0


def cmd_sweep(args) -> int:
    from .sweep import SweepSpec, run_sweep

    spec = SweepSpec.load(args.sweep)
    out = Path(args.out or Path("runs/sweeps") / Path(args.sweep).stem)
    _check_out_dir(out)
    n = len(spec.cells())
    if not args.quiet:
        print(f"sweep {args.sweep}: {n} {spec.kind} cells, backend {args.backend}"
              + (f" at {args.address}" if args.address else "") + f", out {out}", file=sys.stderr)
    rep = run_sweep(spec, out, backend=args.backend, workers=args.workers, address=args.address,
                    progress=not args.quiet)
    print(f"{rep.total} cells: {rep.skipped} already done, {rep.ran} run, {len(rep.failures)} failed; "
          f"{rep.seconds:.1f} s; wrote {rep.results_csv}")
    for cid, why in rep.failures.items():
        print(f"  cell {cid} failed: {why}", file=sys.stderr)
    return 1 if rep.failures else 0


def cmd_reproduce(args) -> int:
    import time

    from .reproduce import reproduce

    out = Path(args.out)
    _check_out_dir(out)
    t0 = time.perf_counter()
    reproduce(out, full=args.full, episodes=args.episodes, only=args.only, backend=args.backend,
              workers=args.workers, address=args.address, progress=not args.quiet, quick=args.quick)
    print(f"wrote {out}/*.png and *.csv in {time.perf_counter() - t0:.0f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(
        prog="drake-mfc",
        description="Learned mean-field control of robot swarms: train policies, evaluate them on the "
                    "batched environment, simulate and draw the Drake diagram, plan and upload Crazyflie "
                    "flights.")
    p.add_argument("--version", action="version", version=f"drake-mfc {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    e = sub.add_parser("evaluate", help="run episodes on the fast batched environment",
                       description="Run K episodes of a policy on the batched swarm environment and write "
                                   "DIR/metrics.json, DIR/rollout.npz (episode 0), DIR/snapshots.png and the "
                                   "resolved DIR/scenario.yaml.")
    _run_options(e)
    e.add_argument("--limit", action="store_true",
                   help="also compute the mean-field limit J(pi) (deterministic tasks; 100,000 particles x 4, "
                        "W1 tasks on a 48 x 48 grid against the exact target) into metrics.json 'limit'")
    e.add_argument("--limit-agents", type=_positive_int, default=100_000, metavar="M",
                   help="particles per replica of the limit (default: 100000)")
    e.set_defaults(func=cmd_evaluate)

    sm = sub.add_parser("simulate", help="run the Drake diagram and export the run",
                        description="Simulate K episodes of the scenario's Drake diagram (plant, controller, "
                                    "zero-order hold, potential-field avoidance, task source, reward meter) and "
                                    "write DIR/metrics.json, DIR/rollout.npz, DIR/trajectories.mcap (episode 0, "
                                    "ROS 2 PoseStamped per agent), DIR/snapshots.png, DIR/scenario.yaml and, "
                                    "with --html, DIR/replay.html (a self-contained Meshcat replay).")
    _run_options(sm, default_episodes=1)
    sm.add_argument("--html", action="store_true", help="also write a self-contained Meshcat replay page")
    sm.set_defaults(func=cmd_simulate)

    g = sub.add_parser("graph", help="draw the scenario's Drake diagram (Graphviz)",
                       description="Draw the Drake diagram of a scenario with its named systems and ports as "
                                   "Graphviz .dot, .svg or .png (the last two need Graphviz's dot).")
    g.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file, e.g. diagrams/formation.yaml")
    g.add_argument("-o", "--output", required=True, metavar="FILE", help="output file: .dot, .svg or .png")
    g.add_argument("--policy", metavar="P", help="policy or built-in controller (default: the scenario's)")
    g.add_argument("--agents", type=_positive_int, metavar="N", help="swarm size (default: the scenario's)")
    g.add_argument("--c-rep", type=_nonneg_float, metavar="C", help="draw with collision avoidance on")
    g.add_argument("--no-avoidance", action="store_true", help="draw with collision avoidance off")
    g.add_argument("--open-loop", action="store_true", help="draw the open-loop controller")
    g.add_argument("--quiet", action="store_true", help="print nothing but errors")
    g.set_defaults(func=cmd_graph, seed=None)

    inf = sub.add_parser("info", help="print a policy file's header (task, sizes, training command)",
                         description="Print the JSON header of a policy file (or a shipped policy policies/<task>) "
                                     "without loading anything but tensors and JSON.")
    inf.add_argument("policy", metavar="POLICY", help="policy.safetensors or a shipped name, e.g. policies/formation")
    inf.add_argument("--json", action="store_true", help="print the header as JSON")
    inf.set_defaults(func=cmd_info)

    pl = sub.add_parser("plan", help="make a checked Crazyflie flight plan (MCAP) from the Drake diagram",
                        description="Simulate the scenario's Drake diagram open loop with collision avoidance "
                                    "(one agent per enabled drone of the fleet, starting where the drones stand, "
                                    "the arena's speed limit), ramp the swarm's clock in and out of hover, fit each drone "
                                    "pieces (C2 joints; Poly4D when 31 hold them, else the firmware's compressed "
                                    "format), check them at the arena's check rate (fit error, speed, acceleration, "
                                    "jerk, bounds, ellipsoid separation), fly them through RotorPy's Crazyflie with "
                                    "an SE(3) controller (tracking error, motors, tilt, flown separation), print the "
                                    "separation budget and, only if every check passes, write PLAN.mcap and "
                                    "PLAN.png. A failing plan is refused with a report and no file.")
    pl.add_argument("scenario", metavar="SCENARIO", nargs="?", default=DEFAULT_FLIGHT_SCENARIO,
                    help=f"scenario YAML (default: {DEFAULT_FLIGHT_SCENARIO}, the moving Gaussian with its shipped policy)")
    pl.add_argument("--arena", default=DEFAULT_ARENA, metavar="FILE", help=f"arena file (default: {DEFAULT_ARENA})")
    pl.add_argument("--fleet", default=DEFAULT_FLEET, metavar="FILE",
                    help=f"Crazyswarm2 crazyflies.yaml (default: {DEFAULT_FLEET})")
    pl.add_argument("--out", metavar="PLAN.mcap", help="plan file (default: flight/plans/<scenario>.mcap); "
                                                        "PLAN.png is written beside it")
    pl.add_argument("--epochs", type=_positive_int, metavar="T", help="decision epochs to plan (default: the "
                                                                      "scenario's steps)")
    pl.add_argument("--seed", type=_nonneg_int, metavar="S", help="episode seed (default: the scenario's)")
    pl.add_argument("--policy", metavar="P", help="policy file or shipped policy (default: the scenario's)")
    pl.add_argument("--c-rep", type=_nonneg_float, metavar="C", help="repulsion coefficient (default: the scenario's)")
    pl.add_argument("--no-check", action="store_true",
                    help="skip the closed-loop check through the quadrotor model (the plan says so; the "
                         "separation budget then assumes the arena's largest tracking error)")
    pl.add_argument("--quiet", action="store_true", help="no progress messages")
    pl.set_defaults(func=cmd_plan)

    ck = sub.add_parser("check", help="check a plan file: pieces, closed loop through a quadrotor model, budget",
                        description="Read PLAN.mcap (CRCs and SHA-256 checked), check its pieces as the drones fly "
                                    "them (memory, speed, acceleration, jerk, bounds, ellipsoid separation), fly "
                                    "them from where the fleet stands through RotorPy's Crazyflie with an SE(3) "
                                    "controller (tracking error, motors, tilt, flown separation) and print the "
                                    "separation budget. Exit status 0 only when every check passes.")
    _plan_file_args(ck)
    ck.add_argument("--no-check", action="store_true", help="skip the closed-loop flight (pieces and budget only)")
    ck.add_argument("--figure", metavar="PNG", help="also draw the planned and flown paths and errors")
    ck.set_defaults(func=cmd_check)

    ex = sub.add_parser("export", help="write a plan for a lab's own stack (Crazyswarm2)",
                        description="Write a plan for Crazyswarm2: --crazyswarm2 DIR gets each drone's "
                                    "uav_trajectories CSV, a crazyflies.yaml of exactly the robots in the plan and "
                                    "fly_plan.py on crazyflie_py (take off, upload, start together, land). DIR must "
                                    "not exist; nothing is written on any error.")
    _plan_file_args(ex)
    ex.add_argument("--crazyswarm2", metavar="DIR", required=True, help="folder to create")
    ex.set_defaults(func=cmd_export)

    sw = sub.add_parser("sweep", help="run a grid of evaluations or training runs (local processes or Ray)",
                        description="Run every cell of a sweep file (a scenario, a grid and shared settings; see "
                                    "drake_mfc/sweep.py) as its own evaluation or training run, each stored in "
                                    "DIR/cells/<id>.json; a rerun skips finished cells and redoes missing or broken "
                                    "ones; DIR/results.csv has one row per cell.")
    sw.add_argument("sweep", metavar="SWEEP.yaml", help="sweep file")
    _backend_options(sw)
    sw.add_argument("--out", metavar="DIR", help="sweep folder (default: runs/sweeps/<sweep file name>)")
    sw.set_defaults(func=cmd_sweep)

    rp = sub.add_parser("reproduce", help="regenerate the paper's figures (PNG + CSV) through the sweep engine",
                        description="Write the paper's experiments as figures with the numbers behind each "
                                    "(see drake_mfc/reproduce.py): training curves, formation snapshots, J_N against "
                                    "N with the mean-field limit, closed against open loop, collision avoidance, "
                                    "the flight scenario. Evaluations run as sweeps under DIR/sweeps, so a rerun "
                                    "resumes. Default: 10 episodes per cell; --full: the paper's 100.")
    rp.add_argument("--out", default="runs/reproduce", metavar="DIR", help="output folder (default: runs/reproduce)")
    rp.add_argument("--full", action="store_true", help="100 episodes per cell (the paper's); default 10")
    rp.add_argument("--episodes", type=_positive_int, metavar="K", help="episodes per cell (overrides --full)")
    rp.add_argument("--only", nargs="+", metavar="FIGURE",
                    help="curves, snapshots, objective_vs_n, open_loop, avoidance, flight (default: all)")
    rp.add_argument("--quick", action="store_true", help="a smoke run: two small N per figure, small limits")
    _backend_options(rp)
    rp.set_defaults(func=cmd_reproduce)

    up = sub.add_parser("upload", help="set up the fleet, upload a plan (all or nothing), optionally fly it",
                        description="Read PLAN.mcap (CRC-checked) and check it was made for the fleet (the same "
                                    "robots, each starting above its initial_position). Then, for every drone in "
                                    "parallel: connect (bounded; cflib's TOC cache in --toc-cache), check and set "
                                    "the fleet file's firmware_params (all, robot type, robot), write the Poly4D "
                                    "pieces, read them back byte for byte and define the trajectory. --start "
                                    "adds the pre-flight checks (motion capture forwarded where the robot type "
                                    "enables it, estimator reset and settled, each drone on its spot, battery, "
                                    "supervisor), then arms, takes off together, starts every trajectory at once "
                                    "(one broadcast on a shared radio), watches every drone and lands everyone on "
                                    "any fault or Ctrl-C, and writes the flown log beside the plan. If any drone "
                                    "fails, no drone takes off, the exit code is 1 and the report names every "
                                    "failed drone and why.")
    up.add_argument("plan", metavar="PLAN.mcap", help="a plan written by 'drake-mfc plan'")
    up.add_argument("--fleet", default=DEFAULT_FLEET, metavar="FILE",
                    help=f"Crazyswarm2 crazyflies.yaml with the drones' URIs (default: {DEFAULT_FLEET})")
    up.add_argument("--arena", metavar="FILE",
                    help="arena file with the pre-flight and flight tolerances (default: the one the plan was made "
                         "with, stored in it)")
    up.add_argument("--start", action="store_true",
                    help="after a verified upload: pre-flight checks, arm, take off, fly, land, flown log")
    up.add_argument("--emulate", action="store_true",
                    help="first start emulated Crazyflies on the fleet's udp://127.0.0.1 URIs (a dry run)")
    up.add_argument("--mocap", metavar="TYPE[@HOST]",
                    help="motion-capture system for robots whose type enables motion_capture (vicon, optitrack, "
                         "qualisys, vrpn, ...; default: the fleet file's top-level motion_capture)")
    up.add_argument("--connect-timeout", type=_positive_float, metavar="S",
                    help="seconds to wait for each connection (default: 10 + 8 per drone sharing a radio, "
                         "e.g. 90 s for 10 drones on one Crazyradio)")
    up.add_argument("--toc-cache", metavar="DIR",
                    help="folder of cflib's table-of-contents cache (default: $DRAKE_MFC_TOC_CACHE or "
                         "~/.cache/drake-mfc/toc)")
    up.add_argument("--timeout", type=_positive_float, default=20.0, metavar="S",
                    help="seconds to wait for each step (parameter, write, read-back) (default: 20)")
    up.add_argument("--retries", type=_nonneg_int, default=2, metavar="R",
                    help="extra attempts per drone after a timeout, lost link or read-back mismatch (default: 2)")
    up.add_argument("--flown", metavar="FILE.mcap",
                    help="where to write the flown log (default: PLAN.flown.mcap beside the plan, + .png)")
    up.add_argument("--sequential", action="store_true", help="one drone after another (default: in parallel)")
    up.add_argument("--quiet", action="store_true", help="no progress bar")
    up.set_defaults(func=cmd_upload)

    em = sub.add_parser("emulate", help="emulated Crazyflies on loopback UDP (for dry runs and tests)",
                        description="Serve emulated Crazyflies on 127.0.0.1 UDP ports that behave like the "
                                    "firmware (tables of contents of real size, typed parameters, logging, "
                                    "supervisor arming, Kalman estimator, battery, high-level commander with "
                                    "replies, flying the uploaded trajectory in real time). Each records what it "
                                    "received; fault options apply to --faulty drones (default: all).")
    src = em.add_mutually_exclusive_group()
    src.add_argument("--fleet", default=DEFAULT_FLEET, metavar="FILE",
                     help=f"emulate the robots of this crazyflies.yaml, standing on their initial_position "
                          f"(default: {DEFAULT_FLEET})")
    src.add_argument("--drones", type=_positive_int, metavar="K", help="emulate K drones cf01.. instead")
    em.add_argument("--base-port", type=_int_at_least(1024), default=19850, metavar="P",
                    help="with --drones: the first UDP port (default: 19850)")
    em.add_argument("--rate", type=_nonneg_float, default=EMULATED_RADIO_RATE, metavar="R",
                    help=f"round trips per second the fleet shares, as one Crazyradio (default: "
                         f"{EMULATED_RADIO_RATE:g}; 0: no limit)")
    em.add_argument("--loss", type=_unit_float, default=0.0, metavar="P", help="drop received packets with probability P")
    em.add_argument("--delay", type=_nonneg_float, default=0.0, metavar="S", help="delay every reply by S seconds")
    em.add_argument("--silent-after", type=_nonneg_int, metavar="N", help="stop answering after N packets")
    em.add_argument("--memory-size", type=_positive_int, default=4096, metavar="B",
                    help="trajectory memory in bytes (default: 4096)")
    em.add_argument("--corrupt-readback", action="store_true", help="flip a bit in memory read-backs")
    em.add_argument("--battery", type=_positive_float, default=4.15, metavar="V", help="battery voltage (default: 4.15)")
    em.add_argument("--refuse-arming", action="store_true", help="refuse the supervisor's arming request")
    em.add_argument("--wrong-spot", type=float, nargs=3, metavar=("DX", "DY", "DZ"),
                    help="stand this far (m) from the fleet file's initial_position")
    em.add_argument("--link-lost-after", type=_nonneg_float, metavar="S",
                    help="go silent S seconds after the trajectory starts")
    em.add_argument("--drift-after", type=_nonneg_float, metavar="S",
                    help="drift off the plan (0.5 m/s) S seconds after the trajectory starts")
    em.add_argument("--faulty", nargs="+", metavar="NAME", help="drones the faults apply to (default: all)")
    em.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    em.add_argument("--record", metavar="FILE.json", help="write what every drone received")
    em.set_defaults(func=cmd_emulate)

    t = sub.add_parser("train", help="learn a policy with PPO (MFC or MARL)",
                       description="Train a PPO policy on a scenario's batched environment and write "
                                   "DIR/policy.safetensors, DIR/progress.csv, DIR/curve.png, DIR/config.yaml "
                                   "and DIR/checkpoint.safetensors (every --checkpoint-every batches; continue "
                                   "with --resume). Deterministic for a seed on one machine.")
    t.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file, e.g. diagrams/aggregation.yaml")
    t.add_argument("--mode", choices=("mfc", "marl"),
                   help="mfc: one agent acting with per-bin decision rules; marl: N agents sharing a policy "
                        "(default: mfc)")
    t.add_argument("--preset", choices=("shipped", "paper", "scratch"),
                   help="shipped (default): the settings that trained the shipped policies (behaviour cloning "
                        "of the task's rules, then PPO: aggregation lr 3e-4; formation and moving Gaussian "
                        "lr 3e-5 with 50 training target samples; task allocation lr 3e-5, lambda 0.95; the "
                        "run prints them; a task without shipped settings trains as scratch); scratch: no warm start, "
                        "lr 3e-3 decaying linearly, KL target 0.1, lambda 0.95, rewards x 0.01 for the value net, "
                        "initial log-std 0.5 (benchmarks/time_to_score.py); paper: Table I exactly (lr 5e-5, no warm "
                        "start). Options given explicitly override the preset")
    t.add_argument("--agents", type=_positive_int, metavar="N", help="swarm size (default: the scenario's)")
    t.add_argument("--steps", type=_positive_int, metavar="S",
                   help="environment steps, at least one train batch (default: 1000000)")
    t.add_argument("--seed", type=_nonneg_int, metavar="S", help="seed of the run (default: 0)")
    t.add_argument("--out", required=True, metavar="DIR", help="run folder")
    t.add_argument("--resume", action="store_true",
                   help="continue from DIR/checkpoint.safetensors with every setting it holds (only --steps and "
                        "--checkpoint-every may be given)")
    t.add_argument("--overwrite", action="store_true", help="replace a run already in DIR")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--eval-every", type=_nonneg_int, metavar="K",
                   help="score the deterministic policy every K environment steps, after the cloning warm start "
                        "and at the end: (J - J_zero) / (J_oracle - J_zero) over --eval-episodes fixed episodes at "
                        "N = 300 with the exact reward, written to progress.csv (score, eval_return) and "
                        "curve.png; 0: never (default: 50000; may change on --resume)")
    t.add_argument("--eval-episodes", type=_positive_int, metavar="E",
                   help="episodes per evaluation, seeds 0..E-1 (default: 20); the zero and oracle references "
                        "are computed once per scenario and cached (~/.cache/drake-mfc/scores)")
    t.add_argument("--stop-at-score", type=float, metavar="X",
                   help="end the run (writing everything) at the first evaluation whose score is at least X, "
                        "e.g. 0.9 (default: run all --steps)")
    ppo = t.add_argument_group("PPO hyperparameters (the defaults shown are Table I's, what --preset paper uses; "
                                "the shipped and scratch presets change some, and the run prints which)")
    d = __import__("drake_mfc.learn.config", fromlist=["PPOConfig"]).PPOConfig()
    for opt, field, typ, hlp in _PPO_OPTIONS:
        default = getattr(d, field)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        ppo.add_argument(opt, dest=field, type=typ, default=None, metavar="X",
                         help=f"{hlp} (default: {shown})")
    t.set_defaults(func=cmd_train, argv=None)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except DrakeMfcError as e:
        print(f"drake-mfc: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("drake-mfc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader of our output went away (drake-mfc info --json | head): not an error of ours;
        # point stdout at devnull so the interpreter's final flush does not fail again
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
