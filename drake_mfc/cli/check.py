"""``drake-mfc check``: a plan file's checks, closed loop and separation budget."""
from __future__ import annotations

from pathlib import Path

from ._common import JsonReport, json_option
from ._flight import plan_context, plan_file_args, print_plan_report


def register(sub) -> None:
    ck = sub.add_parser("check", help="check a plan file: pieces, closed loop through a quadrotor model, budget",
                        description="Read PLAN.mcap (CRCs and SHA-256 checked), check its pieces as the drones fly "
                                    "them (memory, speed, acceleration, jerk, bounds, ellipsoid separation), fly "
                                    "them from where the fleet stands through RotorPy's Crazyflie with an SE(3) "
                                    "controller (tracking error, motors, tilt, flown separation) and print the "
                                    "separation budget. Exit status 0 only when every check passes.")
    plan_file_args(ck)
    ck.add_argument("--no-check", action="store_true", help="skip the closed-loop flight (pieces and budget only)")
    ck.add_argument("--figure", metavar="PNG", help="also draw the planned and flown paths and errors")
    json_option(ck)
    ck.set_defaults(func=run)


def run(args) -> int:
    with JsonReport(args, "check") as report:
        return _run(args, report.doc)


def _run(args, doc: dict) -> int:
    import types

    from ..core.errors import PlanError
    from ..flight.planning.plan import check_plan, closed_loop_checks, separation_budget
    from ..flight.formats.planfile import read_plan
    from ..flight.lab.preflight import plan_matches_fleet

    pf = read_plan(args.plan, with_poses=False)
    arena, fleet = plan_context(pf, args)
    problems = plan_matches_fleet(pf, fleet, arena.preflight.position_tolerance, arena.takeoff.height)
    if problems:
        src = fleet.source or "the plan's fleet"
        raise PlanError(f"{args.plan} does not match the fleet it is checked against ({src}: "
                        f"{len(fleet.names)} drones, the plan {len(pf.names)})",
                        [f"{n}: {why}" for n, why in problems.items()])
    names = pf.names
    polys = [pf.polys[n] for n in names]
    checks = check_plan(polys, names, arena, images=[pf.images[n] for n in names],
                        trajectory_format=pf.trajectory_format)
    closed = None
    if not args.no_check:
        closed = closed_loop_checks(polys, names, arena, fleet, checks)
    budget = separation_budget(checks, names, arena, fleet, closed)
    checks.append(budget.check)
    from ..flight.planning.plan import margins

    doc.update({"plan": str(args.plan), "drones": names, "arena": str(arena.source), "fleet": str(fleet.source),
                "margins": margins(checks, polys[0], arena, pf.trajectory_format, "", budget, closed)})
    print(f"check {args.plan}: {len(names)} drones, {polys[0].duration:.1f} s, {polys[0].n_pieces} "
          f"{pf.trajectory_format} pieces per drone; arena {arena.source}, fleet {fleet.source}")
    print_plan_report(checks, closed, budget, arena, args.no_check)
    if args.figure:
        import matplotlib.pyplot as plt

        from ..common.io import write_figure
        from ..studies.plots import plan_figure
        view = types.SimpleNamespace(names=names, polys=polys, arena=arena, closed=closed,
                                     duration=max(p.duration for p in polys))
        fig = plan_figure(view, title=f"check of {args.plan}")
        write_figure(Path(args.figure), fig)
        plt.close(fig)
        print(f"wrote {args.figure}")
    failed = [c for c in checks if not c.ok]
    if failed:
        from ..flight.planning.plan import remedies

        raise PlanError(f"{args.plan} failed {len(failed)} check(s): do not fly it",
                        [c.describe() for c in failed] + remedies(failed, arena))
    print(f"{args.plan}: every check passed")
    return 0
