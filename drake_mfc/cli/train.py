"""``drake-mfc train``: PPO in MFC or MARL mode, with presets and resumable runs."""
from __future__ import annotations

import sys
from pathlib import Path

from ..core.errors import DrakeMfcError
from ._common import nonneg_int, positive_int


def ppo_options() -> list[tuple[str, str, object, str]]:
    """(option, PPOConfig field, argparse type, help) for every hyperparameter, in
    the fields' order: each is defined once, in :class:`drake_mfc.learn.config.PPOConfig`."""
    from ..learn.config import PPOConfig
    from ..common.settings import options

    return [(opt, f.name, f.metadata["parse"], f.metadata["help"]) for opt, f in options(PPOConfig)]


def __getattr__(name: str):
    """0.1 names: ``PPO_OPTIONS`` (now :func:`ppo_options`), ``parse_bool`` and
    ``parse_widths`` (now with the settings they parse)."""
    if name == "PPO_OPTIONS":
        return ppo_options()
    if name == "parse_bool":
        from ..common.settings import parse_bool
        return parse_bool
    if name == "parse_widths":
        from ..learn.config import _widths
        return _widths
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def register(sub) -> None:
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
    t.add_argument("--agents", type=positive_int, metavar="N", help="swarm size (default: the scenario's)")
    t.add_argument("--steps", type=positive_int, metavar="S",
                   help="environment steps, at least one train batch (default: 1000000)")
    t.add_argument("--seed", type=nonneg_int, metavar="S", help="seed of the run (default: 0)")
    t.add_argument("--out", required=True, metavar="DIR", help="run folder")
    t.add_argument("--resume", action="store_true",
                   help="continue from DIR/checkpoint.safetensors with every setting it holds (only --steps and "
                        "--checkpoint-every may be given)")
    t.add_argument("--overwrite", action="store_true", help="replace a run already in DIR")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--eval-every", type=nonneg_int, metavar="K",
                   help="score the deterministic policy every K environment steps, after the cloning warm start "
                        "and at the end: (J - J_zero) / (J_oracle - J_zero) over --eval-episodes fixed episodes at "
                        "N = 300 with the exact reward, written to progress.csv (score, eval_return) and "
                        "curve.png; 0: never (default: 50000; may change on --resume)")
    t.add_argument("--eval-episodes", type=positive_int, metavar="E",
                   help="episodes per evaluation, seeds 0..E-1 (default: 20); the zero and oracle references "
                        "are computed once per scenario and cached (~/.cache/drake-mfc/scores)")
    t.add_argument("--stop-at-score", type=float, metavar="X",
                   help="end the run (writing everything) at the first evaluation whose score is at least X, "
                        "e.g. 0.9 (default: run all --steps)")
    from ._common import calibration_options

    calibration_options(t.add_argument_group("the closed loop's observer (MFC; drake-mfc calibrate)"),
                        "at the end, choose the policy's prior agents N0 by measurement (drake-mfc calibrate): ")
    ppo = t.add_argument_group("PPO hyperparameters (the defaults shown are Table I's, what --preset paper uses; "
                                "the shipped and scratch presets change some, and the run prints which)")
    from ..learn.config import PPOConfig

    d = PPOConfig()
    for opt, field, typ, hlp in ppo_options():
        default = getattr(d, field)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        ppo.add_argument(opt, dest=field, type=typ, default=None, metavar="X",
                         help=f"{hlp} (default: {shown})")
    t.set_defaults(func=run, argv=None)


def run(args) -> int:
    from ..learn import PPOConfig, train
    from ..learn.config import preset_key, preset_settings
    from ..learn.run import read_progress, resume_settings
    from ..scenario import Scenario

    out = Path(args.out)
    command = "drake-mfc " + " ".join(sys.argv[1:] if args.argv is None else args.argv)
    hyper = ppo_options()
    given = [opt for opt, field, _, _ in hyper if getattr(args, field) is not None and field != "checkpoint_every"]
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
        kw.update({field: getattr(args, field) for _, field, _, _ in hyper if getattr(args, field) is not None})
        cfg = PPOConfig(mode=args.mode or "mfc", steps=args.steps if args.steps is not None else 1_000_000,
                        seed=args.seed if args.seed is not None else 0, **kw)
        if not args.quiet:
            print(f"train {s.name or s.task}: {_banner(preset, preset_kw, cfg, args, hyper)}", file=sys.stderr)
    from ..learn.run import EVAL_EVERY
    from ..learn.score import EVAL_EPISODES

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
    from ..learn.run import trained_for

    sizes = {"agents": s.agents, "swarm_sizes": list(cfg.swarm_sizes) if cfg.swarm_sizes else None}
    print(f"{s.name or s.task}: PPO {cfg.mode}, {trained_for(sizes)}, {t.steps} steps, {t.iteration} train batches, "
          f"last mean return {last:.3f}{tail}")
    print(f"wrote {out}/policy.safetensors, progress.csv, curve.png, config.yaml, checkpoint.safetensors")
    if cfg.mode == "mfc" and args.calibrate_episodes > 0:
        from ..learn.calibrate import calibrate, write_prior_agents
        from ._common import report

        path = out / "policy.safetensors"
        report(calibrate(s, str(path), args.calibrate_sizes, args.calibrate_grid, args.calibrate_episodes,
                         progress=not args.quiet), path, True, write_prior_agents)
    return 0


#: settings that act only when a run starts by cloning the rules (--init rules)
_CLONING = ("init_episodes", "init_epochs", "init_std", "init_rounds", "init_occupied_only")


def _banner(preset: str, preset_kw: dict, cfg, args, hyper) -> str:
    """What runs: the preset's settings with the values in effect (an option given
    on the command line wins and says so), cloning settings only when it clones."""
    given = {field for _, field, _, _ in hyper if getattr(args, field) is not None}
    shown = []
    for k in sorted(preset_kw):
        if k in _CLONING and cfg.init == "none":
            continue
        v = getattr(cfg, k)
        shown.append(f"{k} {v}" + (f" (given; the preset's {preset_kw[k]})" if k in given and v != preset_kw[k] else ""))
    if cfg.init == "none" and "init" not in preset_kw:
        shown.append("init none (given)")
    return (f"preset {preset}" + (f" ({', '.join(shown)})" if shown else " (Table I)")
            + f", {cfg.steps} steps, batch {cfg.train_batch}, lr {cfg.lr:g}")

