"""``drake-mfc simulate``: the Drake diagram run and exported (metrics, MCAP, Meshcat replay)."""
from __future__ import annotations

from pathlib import Path

from ._common import check_out_dir, print_metrics, run_options, scenario_from_args, write_run


def register(sub) -> None:
    sm = sub.add_parser("simulate", help="run the Drake diagram and export the run",
                        description="Simulate K episodes of the scenario's Drake diagram (plant, controller, "
                                    "zero-order hold, potential-field avoidance, task source, reward meter) and "
                                    "write DIR/metrics.json, DIR/rollout.npz, DIR/trajectories.mcap (episode 0, "
                                    "ROS 2 PoseStamped per agent), DIR/snapshots.png, DIR/scenario.yaml and, "
                                    "with --html, DIR/replay.html (a self-contained Meshcat replay).")
    run_options(sm, default_episodes=1)
    sm.add_argument("--html", action="store_true", help="also write a self-contained Meshcat replay page")
    sm.set_defaults(func=run)


def run(args) -> int:
    import numpy as np
    from tqdm.auto import tqdm

    from ..diagram.builder import build_diagram
    from ..env.evaluate import EvalResult
    from ..diagram.export import meshcat_html, write_trajectories_mcap
    from ..common.io import atomic_open

    s = scenario_from_args(args)
    out = Path(args.out or Path("runs") / f"{s.name or s.task}-diagram")
    check_out_dir(out)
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
    write_run(out, s, m, first.arrays(),
               f"{s.name or s.task} (Drake diagram): {s.policy}, N = {s.agents}, episode 0 (seed {s.seed})")
    write_trajectories_mcap(out / "trajectories.mcap", first.positions, s, s.seed)
    written = "metrics.json, rollout.npz, trajectories.mcap, snapshots.png, scenario.yaml"
    if args.html:
        with atomic_open(out / "replay.html", "w") as f:
            f.write(meshcat_html(first.positions, s))
        written += ", replay.html"
    print_metrics(s, m)
    print(f"wrote {out}/{{{written}}}")
    return 0
