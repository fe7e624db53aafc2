"""``drake-mfc fleet``: write or check a Crazyswarm2 crazyflies.yaml laid out for the swarm."""
from __future__ import annotations

import argparse
from pathlib import Path


def _floor(text: str) -> tuple[float, float]:
    try:
        x, _, y = text.lower().partition("x")
        out = (float(x), float(y or x))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give the room as WIDTHxDEPTH in metres, e.g. 8x6") from None
    if min(out) <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: both lengths must be > 0")
    return out


def _channels(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(c) for c in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give channels as integers 0..125, e.g. 80,90,100") from None


def register(sub) -> None:
    from ..common.settings import int_at_least, positive_float
    from ._common import DEFAULT_ARENA

    fl = sub.add_parser("fleet", help="write (or --check) a crazyflies.yaml for N drones on R radios",
                        description="Write a Crazyswarm2 crazyflies.yaml for N drones: take-off spots on a grid "
                                    "centred on the arena's origin at the spacing the separation budget admits "
                                    "(the separation radius + twice the closed-loop check's tracking limit + what "
                                    "a late start moves a drone), URIs spread over R Crazyradios in balanced "
                                    "blocks (one channel a radio, at most --per-radio drones each, every address "
                                    "unique), robot types and the other sections kept from a template fleet. "
                                    "Where the grid does not fit the swarm's box as the arena maps it, "
                                    "--arena-out writes the arena scaled onto a larger floor (metres and seconds "
                                    "per unit and the bounds by one factor). With --check FILE: name every "
                                    "problem of an existing file (duplicate addresses, radios over the limit, "
                                    "dongles sharing a channel, spots too close or outside the arena) and exit 1 "
                                    "if there is one.")
    fl.add_argument("drones", metavar="N", nargs="?", type=int_at_least(1), help="how many drones to lay out")
    fl.add_argument("--radios", type=int_at_least(1), default=1, metavar="R",
                    help="Crazyradios to spread them over (default 1; at most 13, one channel each)")
    fl.add_argument("--per-radio", type=int_at_least(1), default=None, metavar="K",
                    help="most drones one radio serves (default 15, as Crazyswarm's 49 on 3; at most 50)")
    fl.add_argument("--spacing", type=positive_float, default=None, metavar="M",
                    help="grid spacing in metres (default: the separation budget's, 0.5 m on the shipped arena)")
    fl.add_argument("--channels", type=_channels, default=None, metavar="CH,CH,...",
                    help="each radio's channel, in order (default 80,90,100,110,120,70,60,...)")
    fl.add_argument("--emulated", action="store_true",
                    help="udp://127.0.0.R:PORT URIs for the emulator (one loopback host a radio) instead of radio://")
    fl.add_argument("--port", type=int, default=19850, help="the first emulated drone's UDP port (default 19850)")
    fl.add_argument("--template", metavar="FILE",
                    help="a crazyflies.yaml whose robot_types, all, motion_capture (every section but robots) "
                         "and first robot's type the new file keeps")
    fl.add_argument("--arena", default=DEFAULT_ARENA, metavar="FILE", help=f"arena file (default: {DEFAULT_ARENA})")
    fl.add_argument("--arena-out", metavar="FILE",
                    help="write the arena scaled to hold the fleet here (needed where it does not fit the given one)")
    fl.add_argument("--floor", type=_floor, metavar="WxD",
                    help="the room's floor in metres (e.g. 8x6), centred on the arena's origin: refuse a fleet "
                         "whose scaled bounds would not fit it")
    fl.add_argument("--out", metavar="FILE", help="the crazyflies.yaml to write (required unless --check)")
    fl.add_argument("--check", metavar="FILE", help="check this crazyflies.yaml instead of writing one")
    fl.set_defaults(func=run)


def run(args) -> int:
    import yaml

    from ..core.errors import DrakeMfcError
    from ..flight.config import Arena, Fleet
    from ..flight.planning.layout import PER_RADIO, check_fleet, fleet_document, layout
    from ..common.io import atomic_open, load_yaml
    from ..common.settings import to_dict
    from ._common import check_output

    arena = Arena.load(args.arena)
    per_radio = args.per_radio or PER_RADIO
    if args.check:
        if args.drones is not None or args.out:
            raise DrakeMfcError("--check FILE checks a file: give no N and no --out with it")
        from ..core.errors import ConfigError

        if not Path(args.check).is_file():
            raise DrakeMfcError(f"--check {args.check}: no such file")
        try:
            fleet = Fleet.load(args.check)
        except ConfigError as e:                   # read, but wrong (a duplicate address, a bad key): a problem
            print(f"  - {e}")
            print(f"{args.check}: 1 problem (the file does not load as a fleet)")
            return 1
        problems = check_fleet(fleet, arena, per_radio)
        for p in problems:
            print("  - " + p)
        print(f"{args.check}: {len(fleet)} drones, " + (f"{len(problems)} problem(s)" if problems else
                                                         "no problems (addresses, radios, channels, spots)"))
        return 1 if problems else 0
    if args.drones is None or not args.out:
        raise DrakeMfcError("give N drones and --out FILE (or --check FILE)")
    out = Path(args.out)
    check_output(out, (".yaml", ".yml"), "--out")
    if args.arena_out:
        check_output(Path(args.arena_out), (".yaml", ".yml"), "--arena-out")
    template = load_yaml(args.template, "fleet template") if args.template else None
    if template is not None and not isinstance(template, dict):
        raise DrakeMfcError(f"--template {args.template}: a crazyflies.yaml mapping, got {type(template).__name__}")
    lay = layout(args.drones, arena, radios=args.radios, per_radio=per_radio, spacing=args.spacing,
                 channels=args.channels, emulated=args.emulated, base_port=args.port, floor=args.floor)
    if lay.factor > 1 and not args.arena_out:
        raise DrakeMfcError(f"{args.drones} drones {lay.spacing:g} m apart do not fit the swarm's box as "
                            f"{args.arena} maps it: give --arena-out FILE for the arena scaled {lay.factor:g}x "
                            f"(metres_per_unit {lay.arena.metres_per_unit:g}), or a smaller --spacing")
    doc = fleet_document(lay, template)
    problems = check_fleet(Fleet.from_dict(doc, str(out)), lay.arena, per_radio)   # as Fleet.load reads it back
    if problems:                                                      # the layout's own rules: never expected
        raise DrakeMfcError("the layout breaks its own rules: " + "; ".join(problems))
    header = (f"# Crazyswarm2 fleet file written by drake-mfc fleet: {args.drones} drones on {args.radios} "
              f"radio(s), {lay.spacing:g} m grid\n")
    with atomic_open(out, "w") as f:
        f.write(header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    if args.arena_out:
        with atomic_open(Path(args.arena_out), "w") as f:
            f.write(f"# {args.arena} scaled {lay.factor:g}x by drake-mfc fleet to hold {args.drones} drones "
                    f"{lay.spacing:g} m apart\n" + yaml.safe_dump(to_dict(lay.arena), sort_keys=False,
                                                                   default_flow_style=None))
    per = {}
    for i, u in enumerate(lay.uris):
        key = u.rsplit(":", 1)[0] if args.emulated else u.rsplit("/", 1)[0]
        per[key] = per.get(key, 0) + 1
    print(f"wrote {out}: {args.drones} drones, {lay.spacing:g} m apart, "
          + ", ".join(f"{k} x {v}" for k, v in per.items()))
    if args.arena_out:
        print(f"wrote {args.arena_out}: the arena scaled {lay.factor:g}x (metres_per_unit "
              f"{lay.arena.metres_per_unit:g}, seconds_per_unit {lay.arena.seconds_per_unit:g}, bounds "
              f"{list(lay.arena.bounds.low)} .. {list(lay.arena.bounds.high)})")
    return 0
