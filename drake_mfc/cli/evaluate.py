"""``drake-mfc evaluate``: episodes on the fast batched environment."""
from __future__ import annotations

from pathlib import Path

from ._common import (JsonReport, check_out_dir, json_option, positive_int, print_metrics, run_options,
                      scenario_from_args, write_run)


def register(sub) -> None:
    e = sub.add_parser("evaluate", help="run episodes on the fast batched environment",
                       description="Run K episodes of a policy on the batched swarm environment and write "
                                   "DIR/metrics.json, DIR/rollout.npz (episode 0), DIR/snapshots.png and the "
                                   "resolved DIR/scenario.yaml.")
    run_options(e)
    e.add_argument("--limit", action="store_true",
                   help="also compute the mean-field limit J(pi) (deterministic tasks; 100,000 particles x 4, "
                        "W1 tasks on a 48 x 48 grid against the exact target) into metrics.json 'limit'")
    e.add_argument("--limit-agents", type=positive_int, default=100_000, metavar="M",
                   help="particles per replica of the limit (default: 100000)")
    e.add_argument("--score", action="store_true",
                   help="also the oracle-normalised score, the number training logs: the policy closed loop at "
                        "N = 300 over 20 fixed episodes, 0 standing still, 1 the oracle (its references are cached; "
                        "for formation about 10 s more, 40 s the first time)")
    json_option(e)
    e.set_defaults(func=run)


def run(args) -> int:
    with JsonReport(args, "evaluate") as report:
        return _run(args, report.doc)


def _score(s) -> tuple[float, str]:
    """Training's score of the scenario's policy (NaN and why where the task has no oracle)."""
    import math

    from ..learn.score import EVAL_AGENTS, EVAL_EPISODES, Scorer
    from ..env.resolve import resolve_controller

    scorer = Scorer(s, EVAL_EPISODES)
    if scorer.refs is None:
        return math.nan, scorer.missing
    _, sc = scorer.controller_score(lambda env: resolve_controller(s.policy, env))
    return sc, f"closed loop, N = {EVAL_AGENTS}, {EVAL_EPISODES} fixed episodes, as training's score"


def _run(args, doc: dict) -> int:
    from ..env.evaluate import evaluate

    s = scenario_from_args(args)
    out = Path(args.out or Path("runs") / (s.name or s.task))
    check_out_dir(out)
    if args.limit:
        from ..studies.limit import check_memory
        check_memory(args.limit_agents, 1, s.space.dim, False, "mean-field limit swarm")
    res = evaluate(s, episodes=args.episodes, progress=not args.quiet)
    m = res.metrics()
    if args.limit:
        from ..studies.limit import limit_return
        lim = limit_return(s, agents=args.limit_agents, progress=not args.quiet)
        m["limit"] = lim.to_dict()
    write_run(out, s, m, res.rollout, f"{s.name or s.task}: {s.policy}, N = {s.agents}, episode 0 (seed {s.seed})")
    print_metrics(s, m)
    if "limit" in m:
        li = m["limit"]
        print(f"mean-field limit ({li['method']}, {li['agents']:,} particles x {li['replicas']}): return "
              f"{li['return']:.4f} +- {li['error_estimate']:.4f} (error estimate)")
    doc.update({"scenario": s.name or s.task, "policy": s.policy, "agents": s.agents, "out": str(out),
                "metrics": m})
    if args.score:
        sc, how = _score(s)
        print(f"score {sc:.3f} of the oracle ({how}; 0 standing still, 1 the oracle)" if sc == sc
              else f"no oracle-normalised score: {how}")
        doc["score"] = {"value": sc, "how": how}
    print(f"wrote {out}/metrics.json, rollout.npz, snapshots.png, scenario.yaml")
    return 0
