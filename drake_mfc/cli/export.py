"""``drake-mfc export``: a plan for Crazyswarm2 (CSV, crazyflies.yaml, fly_plan.py)."""
from __future__ import annotations

from pathlib import Path

from ._flight import plan_context, plan_file_args


def register(sub) -> None:
    ex = sub.add_parser("export", help="write a plan for a lab's own stack (Crazyswarm2)",
                        description="Write a plan for Crazyswarm2: --crazyswarm2 DIR gets each drone's "
                                    "uav_trajectories CSV, a crazyflies.yaml of exactly the robots in the plan and "
                                    "fly_plan.py on crazyflie_py (take off, upload, start together, land). DIR must "
                                    "not exist; nothing is written on any error.")
    plan_file_args(ex)
    ex.add_argument("--crazyswarm2", metavar="DIR", required=True, help="folder to create")
    ex.set_defaults(func=run)


def run(args) -> int:
    from ..flight.formats.crazyswarm2 import export_crazyswarm2
    from ..flight.formats.planfile import read_plan

    import yaml as _yaml

    from ..common.io import load_yaml

    pf = read_plan(args.plan, with_poses=False)
    arena, fleet = plan_context(pf, args)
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
