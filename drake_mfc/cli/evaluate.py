"""``drake-mfc evaluate``: episodes on the fast batched environment."""
from __future__ import annotations

from pathlib import Path

from ._common import check_out_dir, positive_int, print_metrics, run_options, scenario_from_args, write_run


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
    e.set_defaults(func=run)


def run(args) -> int:
    from ..evaluate import evaluate

    s = scenario_from_args(args)
    out = Path(args.out or Path("runs") / (s.name or s.task))
    check_out_dir(out)
    if args.limit:
        from ..limit import check_memory
        check_memory(args.limit_agents, 1, s.space.dim, False, "mean-field limit swarm")
    res = evaluate(s, episodes=args.episodes, progress=not args.quiet)
    m = res.metrics()
    if args.limit:
        from ..limit import limit_return
        lim = limit_return(s, agents=args.limit_agents, progress=not args.quiet)
        m["limit"] = lim.to_dict()
    write_run(out, s, m, res.rollout, f"{s.name or s.task}: {s.policy}, N = {s.agents}, episode 0 (seed {s.seed})")
    print_metrics(s, m)
    if "limit" in m:
        li = m["limit"]
        print(f"mean-field limit ({li['method']}, {li['agents']:,} particles x {li['replicas']}): return "
              f"{li['return']:.4f} +- {li['error_estimate']:.4f} (error estimate)")
    print(f"wrote {out}/metrics.json, rollout.npz, snapshots.png, scenario.yaml")
    return 0
