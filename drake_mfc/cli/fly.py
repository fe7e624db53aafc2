"""``drake-mfc fly``: the policy flown closed loop, the fleet in the diagram's plant's place."""
from __future__ import annotations

import sys
from pathlib import Path

from ._common import (DEFAULT_ARENA, DEFAULT_FLEET, DEFAULT_FLIGHT_SCENARIO, JsonReport, json_option, nonneg_float,
                      nonneg_int, positive_int, prior_agents_option)
from ._flight import (RadioLog, emulated_fleet, link_options, live_view, loopback_hint, mocap_for, needs_start,
                      print_emulated, rehearsal_report, say_emulating)


def register(sub) -> None:
    p = sub.add_parser("fly", help="fly a scenario's policy closed loop on the fleet (the Drake diagram in real time)",
                       description="Closed loop: the scenario's Drake diagram run on the clock with the fleet in the "
                                   "swarm plant's place. Every 0.2 s of flight the drones' estimates are mapped into "
                                   "the swarm's box; at each decision epoch the policy decides from their histogram "
                                   "(the same policy controller, zero-order hold and potential field as in "
                                   "simulation); each round every drone gets one go_to (the firmware's 7th-order "
                                   "piece from its current setpoint, predicted exactly by the host), checked "
                                   "against the arena's bounds, speed and acceleration limits and every other "
                                   "drone's path (separation ellipsoid) before it is sent: a command that fails is "
                                   "not sent and the drone holds. Set-up and --start's pre-flight, arming, take-off "
                                   "together, watch, landing on any fault or Ctrl-C are the open-loop flight's "
                                   "(upload --start). N is the fleet file's number of robots ('drake-mfc fleet N' "
                                   "writes one). Without --start: connect, set up and check only. Writes the "
                                   "flown log (MCAP: each drone's pose and commanded path, the decisions) and its "
                                   "figure.")
    p.add_argument("scenario", metavar="SCENARIO", nargs="?", default=DEFAULT_FLIGHT_SCENARIO,
                   help=f"scenario YAML with a policy, or a shipped scenario's name (formation, aggregation, ...; "
                        f"default: {DEFAULT_FLIGHT_SCENARIO}); flown with its own control mode's policy, closed "
                        "loop, one agent a drone: N is the fleet's (its robots), not the scenario's agents")
    p.add_argument("--fleet", default=DEFAULT_FLEET, metavar="FILE", help=f"Crazyswarm2 crazyflies.yaml (default: "
                                                                           f"{DEFAULT_FLEET})")
    p.add_argument("--arena", default=DEFAULT_ARENA, metavar="FILE", help=f"arena file (default: {DEFAULT_ARENA})")
    p.add_argument("--start", action="store_true", help="pre-flight checks, arm, take off, fly the closed loop, land")
    p.add_argument("--epochs", type=positive_int, metavar="T", help="decision epochs to fly (default: the scenario's)")
    p.add_argument("--seed", type=nonneg_int, metavar="S", help="episode seed of the decisions (default: the "
                                                                "scenario's)")
    p.add_argument("--policy", metavar="P", help="policy file or shipped policy (default: the scenario's)")
    p.add_argument("--c-rep", type=nonneg_float, metavar="C",
                   help="repulsion coefficient (default: the scenario's, at least the arena's c_rep_min)")
    prior_agents_option(p)
    link_options(p, "connect, set-up, pre-flight, arming, take-off, the closed loop, land: the loop decides from where "
                    "the drones stand")
    p.add_argument("--flown", metavar="FILE.mcap",
                   help="where to write the flown log (default: flight/plans/<scenario>.closed.mcap, a rehearsal's "
                        ".closed.rehearsal.mcap; + .png); refused before connecting where it cannot be written, and "
                        "kept where it exists unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --flown file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    json_option(p)
    p.set_defaults(func=run)


def run(args) -> int:
    with JsonReport(args, "fly") as report:
        rc = _run(args, report.doc)
        report.doc["ok"] = rc == 0
        return rc


def _scenario(args, arena, fleet):
    from ..flight.planning.plan import initial_swarm_positions, plan_scenario
    from ..scenario import Scenario

    s = Scenario.load(args.scenario)
    opts = {k: v for k, v in (("policy", args.policy), ("c_rep", args.c_rep), ("seed", args.seed),
                              ("prior_agents", getattr(args, "prior_agents", None))) if v is not None}
    if opts:
        s = s.with_options(**opts)
    s = s.replace(control="closed_loop")
    s = plan_scenario(s, arena, fleet, args.epochs, control=None)
    initial_swarm_positions(arena, fleet, s)              # the fleet stands in the box, apart
    _check_policy(s)
    return s


def _check_policy(s) -> None:
    """The policy loaded and checked to fit the scenario before any drone is connected: a
    garbage or foreign policy file is refused here, not after the whole fleet is set up."""
    from ..env.resolve import resolve_controller
    from ..env.swarm import SwarmEnv

    resolve_controller(s.policy, SwarmEnv(s, avoidance=False))


def _run(args, doc: dict) -> int:
    import contextlib

    needs_start(args, f"fly {args.scenario}")

    from ..flight.config import Arena, Fleet
    from ..flight.lab.closedloop import hover_plan
    from ..flight.lab.link import default_connect_timeout, toc_cache_dir

    arena, fleet = Arena.load(args.arena), Fleet.load(args.fleet)
    s = _scenario(args, arena, fleet)
    _check_flown(args)
    seed = s.seed if args.seed is None else args.seed
    seconds = s.horizon * s.avoidance.dt * arena.seconds_per_unit
    plan = hover_plan(fleet, arena, seconds, s, seed)
    toc = toc_cache_dir(args.toc_cache)
    timeout = args.connect_timeout or default_connect_timeout([fleet.robot(n).uri for n in fleet.names])
    doc.update({"scenario": str(args.scenario), "task": s.task, "policy": str(s.policy), "drones_n": len(fleet),
                "epochs": s.horizon, "seed": seed, "seconds": seconds})
    emu_ctx = emulated_fleet(fleet, args.fleet) if args.emulate else contextlib.nullcontext(None)
    with emu_ctx as emu:
        if emu is not None:
            say_emulating(fleet, emu)
        view = live_view(args, plan)                # its port taken before any radio traffic
        mocap = mocap_for(fleet, fleet.names, args, emu) if args.start else None
        try:
            out = _flight_dir(args)
            out.parent.mkdir(parents=True, exist_ok=True)
            with RadioLog(out.with_suffix(".cflib.log")) as radio_log:
                return _set_up_and_fly(args, s, seed, plan, fleet, arena, toc, timeout, mocap, emu, radio_log, doc,
                                       view)
        finally:
            if mocap is not None:
                mocap.close()
            if view is not None:
                view.close()


def _flight_dir(args) -> Path:
    """Where the flown log goes: ``--flown``, else ``flight/plans/<scenario>.closed.mcap``
    (a rehearsal's ``.closed.rehearsal.mcap``, so it never replaces a flight's log)."""
    if args.flown:
        return Path(args.flown)
    suffix = ".closed.rehearsal.mcap" if args.rehearse else ".closed.mcap"
    return Path("flight/plans") / f"{Path(args.scenario).stem}{suffix}"


def _check_flown(args) -> Path:
    """The flown log's path refused before any drone is connected where it cannot be written
    (not .mcap, a folder, a folder that cannot be made); an existing ``--flown`` file is kept
    unless ``--overwrite``; the default one is replaced, and that is said."""
    from ..core.errors import DrakeMfcError
    from ._common import check_output

    out = _flight_dir(args)
    check_output(out, (".mcap",), "--flown")          # its folder holds the radio log too
    if args.start:
        if out.exists():
            if args.flown and not args.overwrite:
                raise DrakeMfcError(f"--flown {out}: exists; give another file or add --overwrite to replace it")
            print(f"note: {out} exists (an earlier flight's log); this flight's replaces it")
    return out


def _set_up_and_fly(args, s, seed, plan, fleet, arena, toc, timeout, mocap, emu, radio_log, doc, view=None) -> int:
    from ..diagram.builder import build_diagram
    from ..core.errors import UploadError
    from ..flight.lab.closedloop import fly_closed_loop
    from ..flight.lab.phases import names_text
    from ..flight.lab.link import CflibBackend
    from ..flight.lab.upload import upload

    backend = CflibBackend(udp_broadcasts=emu is not None)
    print(f"connecting to {len(fleet.names)} drones (connect timeout {timeout:g} s, TOC cache {toc})")
    from ..flight.lab.phases import REHEARSAL_PARAMS

    report, links = upload(plan, fleet, arena=arena, preflight=args.start, connect_timeout=timeout,
                           op_timeout=args.timeout, retries=args.retries, progress=not args.quiet,
                           keep_links=args.start, toc_cache=toc, mocap=mocap, backend=backend, trajectories=False,
                           required=REHEARSAL_PARAMS if args.rehearse else (),
                           required_for="the rehearsal's motor override")
    for r in report.results.values():
        print("  " + r.describe())
    doc.update({"emulated": emu is not None, "stage": report.stage, "upload_seconds": report.seconds,
                "drones": {n: {"uri": r.uri, "ok": r.ok, "failure": r.failure, "warnings": r.warnings,
                               "notes": r.notes, "vbat": r.vbat, "battery_watched": r.battery_watched,
                               "protocol_version": r.protocol, "estimate": r.estimate}
                           for n, r in report.results.items()},
                "failures": report.failures})
    if not report.ok:
        silent = report.stage == "connect" and all(r.protocol is None for r in report.results.values())
        print(f"drake-mfc: set-up failed for {len(report.failures)} of {len(report.results)} drone(s): "
              + "; ".join(f"{n}: {w}" for n, w in report.failures.items()) + "; no drone was told to take off"
              + radio_log.mention() + (loopback_hint([fleet.robot(n).uri for n in fleet.names])
                                       if silent and emu is None else ""), file=sys.stderr)
        if emu is not None:
            print_emulated(emu)
        return 1
    print(f"set up {len(report.results)} drones in {report.seconds:.2f} s"
          + ("; every pre-flight check passed" if args.start else " (add --start to fly)"))
    if not args.start:
        if emu is not None:
            print_emulated(emu)
        return 0
    events: list[str] = []
    rc, flight, record = 0, None, None
    if view is not None:
        view.links.update(links)

    def event(message: str) -> None:
        events.append(message)
        if view is not None:
            view.event(message)

    try:
        flight, record = fly_closed_loop(s, links, fleet, arena, plan, backend, seed,
                                         log=lambda m: (print(m), event(m)), rehearse=args.rehearse)
    except UploadError as e:
        flight, record = getattr(e, "flight", None), getattr(e, "record", None)
        print(f"drake-mfc: {e}{radio_log.mention()}", file=sys.stderr)
        event(f"aborted: {e}")
        rc = 1
    if view is not None:
        doc["live"] = {"url": view.url, "messages_sent": view.sent}
    if flight is not None:
        doc["stage"], doc["outcome"] = flight.stage, flight.outcome
        doc["flight"] = {"ok": rc == 0, "stage": flight.stage, "outcome": flight.outcome, "landed": flight.landed,
                         "told_to_land": flight.told_to_land, "faults": flight.faults,
                         "host_stalls": flight.host_stalls, "clock_rates": flight.clock_rates,
                         "left": flight.left,
                         "rehearsal": rehearsal_report(flight.rehearsal)}
        if flight.rehearsal is not None and flight.rehearsal["not_released"]:
            rc = 1
        for n, d in doc["drones"].items():
            d["landed"] = flight.landed_state.get(n, "unknown")
            d["landed_why"] = flight.landed_why.get(n, "" if d["landed"] is True else "not flown")
    if record is not None and record.rewards is not None:
        # the diagram's prediction at the same N, from where the drones stood when the loop began
        import numpy as np

        predicted = build_diagram(s).simulate(seed, initial_positions=np.asarray(record.initial)).episode_return
        lat = record.latency_stats()
        req = arena.separation.horizontal
        doc["flight"]["closed_loop"] = {
            "flown_return": record.flown_return, "diagram_return": predicted, "rounds": len(record.measured),
            "decision_latency_ms": lat, "pose_age_ms_max": 1000 * max(record.pose_age, default=0.0),
            "rounds_late": record.late, "commands_sent": int(sum(record.accepted)),
            "commands_linear": int(sum(record.linear)), "prior_agents": record.prior_agents, "left": record.left,
            "commands_refused": record.refused, "closest_pair_m": record.closest, "separation_required_m": req,
            "radios": _radio_load(fleet, arena, record),
            "tracking_error_max_m": {n: float(e[:, 1].max()) if len(e) else None for n, e in record.tracking.items()}}
        print(f"closed loop: flown return {record.flown_return:.3f} (the diagram predicts {predicted:.3f} at "
              f"N = {s.agents}); decision latency median {lat.get('median_ms', 0):.1f} ms, 99th percentile "
              f"{lat.get('p99_ms', 0):.1f} ms, worst {lat.get('worst_ms', 0):.1f} ms; {len(record.late)} round(s) "
              f"late; {int(sum(record.accepted))} commands sent ({int(sum(record.linear))} linear), "
              f"{len(record.refused)} refused; closest pair {record.closest:.3f} m (separation {req:g} m)"
              + "".join(f"; {e['drone']} left at {e['t']:.1f} s ({e['why']}), {e['flying']} flew on" for e in record.left))
    if flight is not None and any(len(v) for v in flight.samples.values()):
        doc["flight"]["flown"] = _write_flown(args, s, seed, plan, flight, record, events)
    if rc == 0 and flight is not None and flight.landed is not True:
        rc = 1
        print("drake-mfc: the flight ran without a fault, but not every drone was seen landed: "
              + "; ".join(f"{n}: {w}" for n, w in flight.landed_why.items()), file=sys.stderr)
        doc["flight"]["ok"] = False
    if rc == 0:
        print(f"flight done: {names_text(list(fleet.names))} seen landed and stopped; no fault")
    if emu is not None:
        print_emulated(emu)
    return rc


def _radio_load(fleet, arena, record) -> dict:
    """Per radio: its drones, the go_to packets it carried a second of the loop (host to drones)
    and the telemetry packets a second its drones send (one log packet a sample)."""
    from ..flight.lab.radio import radio_of, telemetry_rate

    names = list(fleet.names)
    seconds = len(record.accepted) * record.period * arena.seconds_per_unit
    rates = telemetry_rate(fleet, names, arena.flight.log_rate)
    share = (sum(record.accepted) / len(names)) if names else 0.0          # commands a drone, on average
    out: dict[str, dict] = {}
    for n in names:
        key = "/".join(str(k) for k in radio_of(fleet.robot(n).uri)[1:] if k) or fleet.robot(n).uri
        r = out.setdefault(key, {"drones": 0, "go_to_per_s": 0.0, "telemetry_per_s": 0.0})
        r["drones"] += 1
        r["go_to_per_s"] += share / seconds if seconds else 0.0
        r["telemetry_per_s"] += rates[n]
    return out


def _write_flown(args, s, seed, plan, flight, record, events) -> str:
    import json

    import matplotlib.pyplot as plt

    from ..flight.formats.planfile import write_flown
    from ..common.io import write_figure
    from ..studies.plots import flown_figure

    out = _flight_dir(args)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"control": "closed_loop", "faults": json.dumps(flight.faults),
            "host_stalls": json.dumps(flight.host_stalls), "clock_rates": json.dumps(flight.clock_rates),
            **({"rehearsal": json.dumps(rehearsal_report(flight.rehearsal))} if flight.rehearsal is not None else {})}
    paths = plan.polys
    if record is not None:
        meta["closed_loop"] = json.dumps(record.as_dict())
        meta["tracking_error_max_m"] = json.dumps({n: float(e[:, 1].max()) if len(e) else None
                                                   for n, e in record.tracking.items()})
        paths = record.paths or plan.polys
    plan_meta = {**plan.metadata, "seed": str(seed)}
    write_flown(plan_meta, plan.names, flight.samples, out, meta, polys=paths, events=list(events))
    if record is not None and record.paths:
        from dataclasses import replace

        fig = flown_figure(replace(plan, polys=record.paths), flight, record.tracking)
        write_figure(out.with_suffix(".png"), fig)
        plt.close(fig)
    print(f"wrote the flown log {out}" + (f" and {out.with_suffix('.png')}" if record is not None and record.paths
                                          else ""))
    return str(out)


