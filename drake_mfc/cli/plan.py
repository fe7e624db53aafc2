"""``drake-mfc plan``: a checked Crazyflie flight plan (MCAP) from the Drake diagram."""
from __future__ import annotations

import sys
from pathlib import Path

from ._common import (DEFAULT_ARENA, DEFAULT_FLEET, DEFAULT_FLIGHT_SCENARIO, JsonReport, check_output, json_option,
                      nonneg_float, nonneg_int, positive_int)
from ._flight import print_plan_report


def register(sub) -> None:
    pl = sub.add_parser("plan", help="make a checked Crazyflie flight plan (MCAP) from the Drake diagram",
                        description="Simulate the scenario's Drake diagram open loop with collision avoidance "
                                    "(one agent per enabled drone of the fleet, starting where the drones stand, "
                                    "the arena's speed limit), ramp the swarm's clock in and out of hover, fit each drone "
                                    "pieces (joints continuous through jerk: the arena's fit_continuity; Poly4D when "
                                    "31 hold them, else the firmware's compressed format), check them at the arena's "
                                    "check rate (fit error, speed, acceleration, jerk, bounds, ellipsoid separation), "
                                    "fly them through RotorPy's Crazyflie with an SE(3) controller (tracking error, "
                                    "motors, tilt, flown separation) and again through the firmware's own "
                                    "jerk feed-forward, Mellinger controller and power distribution (motor commands "
                                    "at the joints against full scale), print the "
                                    "separation budget and, only if every check passes, write PLAN.mcap and "
                                    "PLAN.png. A failing plan is refused with a report and no file.")
    pl.add_argument("scenario", metavar="SCENARIO", nargs="?", default=DEFAULT_FLIGHT_SCENARIO,
                    help=f"scenario YAML (default: {DEFAULT_FLIGHT_SCENARIO}, the moving Gaussian with its shipped policy)")
    pl.add_argument("--arena", default=DEFAULT_ARENA, metavar="FILE", help=f"arena file (default: {DEFAULT_ARENA})")
    pl.add_argument("--fleet", default=DEFAULT_FLEET, metavar="FILE",
                    help=f"Crazyswarm2 crazyflies.yaml (default: {DEFAULT_FLEET})")
    pl.add_argument("--out", metavar="PLAN.mcap", help="plan file (default: flight/plans/<scenario>.mcap); "
                                                        "PLAN.png is written beside it")
    pl.add_argument("--epochs", type=positive_int, metavar="T", help="decision epochs to plan (default: the "
                                                                      "scenario's steps)")
    pl.add_argument("--seed", type=nonneg_int, metavar="S", help="episode seed (default: the scenario's)")
    pl.add_argument("--policy", metavar="P", help="policy file or shipped policy (default: the scenario's)")
    pl.add_argument("--c-rep", type=_c_rep, metavar="C|auto",
                    help="repulsion coefficient (default: the scenario's, at least the arena's c_rep_min, raised "
                         "where that does not close the separation budget, the choice printed; a number given here "
                         "is flown as given or refused); auto: the "
                         "smallest that closes the separation checks and the budget, searched from there by "
                         "doubling then bisecting to 10%% (each try a full plan; the choice is printed)")
    pl.add_argument("--no-check", action="store_true",
                    help="skip the closed-loop check through the quadrotor model (the plan says so; the "
                         "separation budget then assumes the arena's largest tracking error)")
    pl.add_argument("--quiet", action="store_true", help="no progress messages")
    json_option(pl)
    pl.set_defaults(func=run)


def _c_rep(text: str):
    """--c-rep: a number >= 0, or auto."""
    import argparse

    if text == "auto":
        return text
    try:
        return nonneg_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a finite number >= 0, or auto") from None


def run(args) -> int:
    with JsonReport(args, "plan") as report:
        return _run(args, report.doc)


def _run(args, doc: dict) -> int:
    import time

    from ..core.errors import PlanError

    from ..flight.config import Arena, Fleet
    from ..flight.planning.plan import make_plan, plan_scenario
    from ..flight.formats.planfile import write_plan
    from ..common.io import write_figure
    from ..studies.plots import plan_figure
    from ..scenario import Scenario

    arena, fleet = Arena.load(args.arena), Fleet.load(args.fleet)
    auto = args.c_rep == "auto"
    s = Scenario.load(args.scenario).with_options(seed=args.seed, policy=args.policy,
                                                  c_rep=None if auto else args.c_rep)
    out = Path(args.out or Path("flight/plans") / f"{s.name or s.task}.mcap")
    check_output(out, (".mcap",), "--out")
    png = out.with_suffix(".png")
    t0 = time.perf_counter()
    if not args.quiet:
        c_rep = plan_scenario(s, arena, fleet).avoidance.c_rep
        print(f"planning {s.name or s.task}: {len(fleet)} drones ({', '.join(fleet.names)}), policy {s.policy}, "
              f"open loop, c_rep = {c_rep:g}{' (the arena c_rep_min)' if c_rep != s.avoidance.c_rep else ''}, "
              f"speed limit {arena.speed_margin:g} x v_max"
              + ("" if args.no_check or not arena.closed_loop.enabled else "; then the closed-loop check"),
              file=sys.stderr)
    doc.update({"scenario": s.name or s.task, "plan": str(out), "png": str(png), "drones": fleet.names,
                "policy": s.policy})
    closed_loop = False if args.no_check else None
    try:
        if auto:
            from ..flight.planning.plan import plan_smallest_repulsion

            print("--c-rep auto: searching the smallest repulsion that keeps the drones apart", file=sys.stderr)
            plan, tried = plan_smallest_repulsion(s, arena, fleet, args.epochs,
                                                  closed_loop=closed_loop,
                                                  log=None if args.quiet else lambda m: print(m, file=sys.stderr))
            doc["c_rep_search"] = [{"c_rep": c, "outcome": what} for c, what in tried]
            print(f"--c-rep auto: c_rep = {plan.scenario.avoidance.c_rep:.4g}, the smallest tried that closes the "
                  f"separation ({len(tried)} plans tried)")
        elif args.c_rep is None:
            # the scenario's repulsion; where only the separation budget fails, the one that closes it
            from ..flight.planning.plan import plan_closing_separation

            plan, tried = plan_closing_separation(s, arena, fleet, args.epochs, closed_loop=closed_loop,
                                                  log=None if args.quiet else lambda m: print(m, file=sys.stderr))
            if len(tried) > 1:
                first, chosen = tried[0][0], plan.scenario.avoidance.c_rep
                doc["c_rep_search"] = [{"c_rep": c, "outcome": what} for c, what in tried]
                print(f"c_rep = {chosen:.4g} chosen: the default {first:g} does not close the separation budget "
                      f"for these {len(fleet)} drones ({sum(1 for _, w in tried if 'pieces only' not in w)} full "
                      f"plans and {sum(1 for _, w in tried if 'pieces only' in w)} of the pieces alone; give "
                      "--c-rep C to fly another)", file=sys.stderr)
        else:
            plan = make_plan(s, arena, fleet, epochs=args.epochs, closed_loop=closed_loop)
    except PlanError as e:
        if getattr(e, "plan", None) is not None:
            doc["margins"] = e.plan.margins
        raise
    # the plan and its figure land together or not at all: the figure is drawn and written beside its final
    # name first, then the plan is renamed into place, then the figure (Ctrl-C in between leaves neither new file)
    import os

    import matplotlib.pyplot as plt
    fig = plan_figure(plan)
    staged = png.with_name(f".{png.name}.{os.getpid()}.png")
    try:
        write_figure(staged, fig)
        plt.close(fig)
        write_plan(plan, out)
        os.replace(staged, png)
    finally:
        staged.unlink(missing_ok=True)
    m = plan.margins
    print(f"plan {out}: {len(plan.names)} drones, {plan.epochs} epochs = {plan.duration:.1f} s "
          f"(ramps of {arena.ramp_duration:g} s in and out), {m['pieces_per_drone']} pieces per drone in the "
          f"{plan.trajectory_format} format ({plan.format_reason}; {max(len(i) for i in plan.images)} of 4096 bytes), "
          f"{plan.continuity_reason}; return {plan.episode_return:.3f} (swarm units); "
          f"{time.perf_counter() - t0:.1f} s")
    print_plan_report(plan.checks, plan.closed, plan.budget, arena, args.no_check or not arena.closed_loop.enabled)
    print(f"wrote {out} and {png}")
    doc.update({"epochs": plan.epochs, "seed": plan.seed, "c_rep": plan.scenario.avoidance.c_rep,
                "return": plan.episode_return, "seconds": time.perf_counter() - t0, "margins": m})
    return 0
