"""What the flight commands (plan, check, export, upload, emulate) share."""
from __future__ import annotations


def print_plan_report(checks, closed, budget, arena, no_check: bool) -> None:
    """Every check, the closed-loop figures per drone and the separation budget."""
    for c in checks:
        if c.name != "separation_budget":
            print("  " + c.describe())
    if closed is not None:
        lim = closed.limits
        print(f"  closed loop ({closed.model}, {arena.closed_loop.rate:g} Hz, take-off to landing, "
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


def plan_context(pf, args):
    """The arena and fleet a plan file is checked against: the files given, else
    the copies recorded in the plan."""
    import yaml as _yaml

    from ..flight.config import Arena, Fleet

    arena = Arena.load(args.arena) if args.arena else Arena.from_dict(
        _yaml.safe_load(pf.metadata.get("arena", "")) or {}, "the plan's arena")
    fleet = Fleet.load(args.fleet) if args.fleet else Fleet.from_dict(
        _yaml.safe_load(pf.metadata.get("fleet", "")) or {}, "the plan's fleet")
    return arena, fleet


def plan_file_args(p) -> None:
    p.add_argument("plan", metavar="PLAN.mcap", help="a plan written by 'drake-mfc plan'")
    p.add_argument("--arena", metavar="FILE", help="arena file (default: the copy recorded in the plan)")
    p.add_argument("--fleet", metavar="FILE", help="Crazyswarm2 crazyflies.yaml (default: the copy in the plan)")


def print_emulated(emu) -> None:
    for name, d in emu.drones.items():
        sm = d.summary()
        ev = ", ".join(f"{k} {v}" for k, v in sm["events"].items() if k not in ("mem_read", "mem_write")) or "nothing"
        err = f"; errors: {'; '.join(sm['errors'])}" if sm["errors"] else ""
        print(f"  emulated {name} ({sm['uri']}): {sm['packets']} packets ({sm['dropped']} dropped); {ev}; "
              f"{sm['state']} at {sm['position']}{err}")


#: round trips a second the emulated fleet shares, as one Crazyradio serves them
EMULATED_RADIO_RATE = 1000.0
