"""``drake-mfc graph``: the Drake diagram drawn with Graphviz."""
from __future__ import annotations

from pathlib import Path

from ..core.errors import DrakeMfcError
from ._common import nonneg_float, positive_int, scenario_from_args


_GRAPH_FORMATS = (".dot", ".svg", ".png")


def register(sub) -> None:
    g = sub.add_parser("graph", help="draw the scenario's Drake diagram (Graphviz)",
                       description="Draw the Drake diagram of a scenario with its named systems and ports as "
                                   "Graphviz .dot, .svg or .png (the last two need Graphviz's dot).")
    g.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file, e.g. diagrams/formation.yaml")
    g.add_argument("-o", "--output", required=True, metavar="FILE", help="output file: .dot, .svg or .png")
    g.add_argument("--policy", metavar="P", help="policy or built-in controller (default: the scenario's)")
    g.add_argument("--agents", type=positive_int, metavar="N", help="swarm size (default: the scenario's)")
    g.add_argument("--c-rep", type=nonneg_float, metavar="C", help="draw with collision avoidance on")
    g.add_argument("--no-avoidance", action="store_true", help="draw with collision avoidance off")
    g.add_argument("--open-loop", action="store_true", help="draw the open-loop controller")
    g.add_argument("--closed-loop-flight", metavar="FLEET.yaml",
                   help="draw the diagram 'drake-mfc fly' flies for this fleet: its fleet_plant in the swarm "
                        "plant's place, every other system the simulation's (with --arena)")
    g.add_argument("--arena", metavar="FILE", help="arena file for --closed-loop-flight (default: flight/arena.yaml)")
    g.add_argument("--quiet", action="store_true", help="print nothing but errors")
    g.set_defaults(func=run, seed=None)


def run(args) -> int:
    import shutil
    import subprocess

    from ..diagram.builder import build_diagram
    from ..common.io import atomic_open

    out = Path(args.output)
    if out.suffix not in _GRAPH_FORMATS:
        raise DrakeMfcError(f"-o {out}: unknown format {out.suffix or '(none)'!r}; "
                            f"allowed: {', '.join(_GRAPH_FORMATS)}")
    s = scenario_from_args(args)
    if args.closed_loop_flight:
        from ..flight.config import Arena, Fleet
        from ..flight.lab.closedloop import COMMAND_PERIOD_S, FleetPlant
        from ..flight.planning.plan import plan_scenario
        from ._common import DEFAULT_ARENA

        arena, fleet = Arena.load(args.arena or DEFAULT_ARENA), Fleet.load(args.closed_loop_flight)
        s = plan_scenario(s.replace(control="closed_loop"), arena, fleet, control=None)
        plant = FleetPlant(s, COMMAND_PERIOD_S / arena.seconds_per_unit, lambda: None, lambda *a: None)
        dot_text = build_diagram(s, plant=plant).graphviz(max_depth=1)
    else:
        if args.arena:
            raise DrakeMfcError("--arena goes with --closed-loop-flight FLEET.yaml")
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
