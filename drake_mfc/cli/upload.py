"""``drake-mfc upload``: a lab flight in steps (set-up, upload, pre-flight, arm, fly, land)."""
from __future__ import annotations

import sys
from pathlib import Path

from ._common import DEFAULT_FLEET, JsonReport, json_option
from ._flight import (RadioLog, emulated_fleet, link_options, live_view, loopback_hint, mocap_for, needs_start,
                      plan_context, print_emulated, rehearsal_report, say_emulating)


def register(sub) -> None:
    up = sub.add_parser("upload", help="set up the fleet, upload a plan (all or nothing), optionally fly it",
                        description="Read PLAN.mcap (CRC-checked) and check it was made for the fleet (the same "
                                    "robots, each starting above its initial_position). Then, for every drone in "
                                    "parallel: connect (bounded; cflib's TOC cache in --toc-cache), check and set "
                                    "the fleet file's firmware_params (all, robot type, robot), write the Poly4D "
                                    "pieces, read them back byte for byte and define the trajectory. --start "
                                    "adds the pre-flight checks (motion capture forwarded where the robot type "
                                    "enables it, estimator reset and settled, each drone on its spot, battery, "
                                    "supervisor), then arms, takes off together, starts every trajectory at once "
                                    "(one broadcast on a shared radio), watches every drone and lands everyone on "
                                    "any fault or Ctrl-C, and writes the flown log beside the plan. If any drone "
                                    "fails, no drone takes off, the exit code is 1 and the report names every "
                                    "failed drone and why.")
    up.add_argument("plan", metavar="PLAN.mcap", help="a plan written by 'drake-mfc plan'")
    up.add_argument("--fleet", metavar="FILE",
                    help="Crazyswarm2 crazyflies.yaml with the drones' URIs and firmware_params (default: the fleet "
                         f"file the plan was made with, as 'check' does; {DEFAULT_FLEET} where that file is gone)")
    up.add_argument("--arena", metavar="FILE",
                    help="arena file with the pre-flight and flight tolerances (default: the one the plan was made "
                         "with, stored in it)")
    up.add_argument("--start", action="store_true",
                    help="after a verified upload: pre-flight checks, arm, take off, fly, land, flown log")
    link_options(up, "connect, set-up, pre-flight, arming, take-off, start, watch, land; log: PLAN.rehearsal.mcap")
    up.add_argument("--flown", metavar="FILE.mcap",
                    help="where to write the flown log (default: PLAN.flown.mcap beside the plan, + .png)")
    up.add_argument("--sequential", action="store_true", help="one drone after another (default: in parallel)")
    up.add_argument("--quiet", action="store_true", help="no progress bar")
    json_option(up)
    up.set_defaults(func=run)


def run(args) -> int:
    with JsonReport(args, "upload") as report:
        rc = _run(args, report.doc)
        report.doc["ok"] = rc == 0
        return rc


def _run(args, doc: dict) -> int:
    import contextlib

    from ..core.errors import UploadError
    from ..flight.lab.link import default_connect_timeout, toc_cache_dir
    from ..flight.formats.planfile import read_plan
    from ..flight.lab.preflight import plan_matches_fleet

    needs_start(args, f"upload {args.plan}")
    plan = read_plan(args.plan)
    if args.fleet is None:                           # the plan's own fleet file, as check uses the plan's fleet
        made_with = plan.metadata.get("fleet_file", "")
        args.fleet = made_with if made_with and Path(made_with).is_file() else DEFAULT_FLEET
        print(f"fleet: {args.fleet}" + (" (the plan was made with it)" if args.fleet == made_with else
                                         f" (the plan's {made_with or 'fleet file'} is not here)"))
    arena, fleet = plan_context(plan, args)
    toc = toc_cache_dir(args.toc_cache)
    # checked here too (upload checks it again), so that nothing starts, motion capture included
    problems = plan_matches_fleet(plan, fleet, arena.preflight.position_tolerance, arena.takeoff.height)
    if problems:
        raise UploadError(f"{args.plan} was not made for {args.fleet}; nothing was sent", problems)
    timeout = args.connect_timeout or default_connect_timeout([fleet.robot(n).uri for n in plan.names])
    emu_ctx = emulated_fleet(fleet, args.fleet) if args.emulate else contextlib.nullcontext(None)
    with emu_ctx as emu:
        if emu is not None:
            say_emulating(fleet, emu)
        view = live_view(args, plan)                # its port taken before any radio traffic
        try:
            mocap = mocap_for(fleet, plan.names, args, emu) if args.start else None
            try:
                with RadioLog(Path(args.plan).with_suffix(".cflib.log")) as radio_log:
                    return _upload_and_fly(args, plan, fleet, arena, toc, timeout, mocap, emu, radio_log, doc, view)
            finally:
                if mocap is not None:
                    mocap.close()
        finally:
            if view is not None:
                view.close()


def _upload_and_fly(args, plan, fleet, arena, toc, timeout, mocap, emu, radio_log, doc, view=None) -> int:
    import time as _time

    from ..core.errors import UploadError
    from ..flight.lab.phases import REHEARSAL_PARAMS, fly_plan, names_text, tracking_error
    from ..flight.lab.link import CflibBackend
    from ..flight.lab.upload import upload

    backend = CflibBackend(udp_broadcasts=emu is not None)     # the emulator's radios broadcast

    print(f"connecting to {len(plan.names)} drones (connect timeout {timeout:g} s, TOC cache {toc})")
    t0 = _time.monotonic()
    report, links = upload(plan, fleet, arena=arena, preflight=args.start, connect_timeout=timeout,
                           op_timeout=args.timeout, retries=args.retries, parallel=not args.sequential,
                           progress=not args.quiet, keep_links=args.start, toc_cache=toc, mocap=mocap,
                           required=REHEARSAL_PARAMS if args.rehearse else (),
                           required_for="the rehearsal's motor override", backend=backend)
    for r in report.results.values():
        print("  " + r.describe())
    old = sorted({r.protocol for r in report.results.values() if r.protocol is not None and r.protocol < 12})
    if old:
        who = [n for n, r in report.results.items() if r.protocol in old]
        print(f"note: {names_text(who)} speak CRTP protocol {'/'.join(map(str, old))}, older than 12 (an older firmware "
              "release, or a software-in-the-loop build of one): arming goes over the platform port, which does not "
              "answer, so arming is confirmed by the supervisor's state alone")
    unwatched = [n for n, r in report.results.items() if r.protocol is not None and not r.battery_watched]
    if unwatched:
        print(f"note: the battery of {names_text(unwatched)} is not watched (no power management on board; the "
              "fleet file's battery.monitored: false)")
    doc.update({"plan": str(args.plan), "emulated": emu is not None, "stage": report.stage,
                     "upload_seconds": report.seconds,
                     "drones": {n: {"uri": r.uri, "ok": r.ok, "failure": r.failure, "retries": r.retries,
                                    "warnings": r.warnings, "notes": r.notes, "seconds": r.seconds, "bytes": r.bytes,
                                    "pieces": r.pieces, "vbat": r.vbat, "battery_watched": r.battery_watched,
                                    "protocol_version": r.protocol, "estimate": r.estimate}
                                for n, r in report.results.items()},
                     "failures": report.failures})
    if not report.ok:
        what = "connecting and checking the fleet file" if report.stage == "connect" else \
            ("set-up and pre-flight checks" if args.start else "set-up and upload")
        silent = report.stage == "connect" and all(r.protocol is None for r in report.results.values())
        print(f"drake-mfc: {what} failed for {len(report.failures)} of {len(report.results)} drone(s): "
              + "; ".join(f"{n}: {w}" for n, w in report.failures.items())
              + "; no drone was told to take off" + radio_log.mention()
              + (loopback_hint([fleet.robot(n).uri for n in plan.names]) if silent and emu is None else ""),
              file=sys.stderr)
        if emu is not None:
            print_emulated(emu)
        return 1
    print(f"uploaded {len(report.results)} drones in {report.seconds:.2f} s "
          f"({'parallel' if not args.sequential else 'sequential'}); every plan verified on board"
          + ("; every pre-flight check passed" if args.start else ""))
    if not args.start:
        if emu is not None:
            print_emulated(emu)
        return 0
    print(f"{'rehearsing (motors off)' if args.rehearse else 'taking off'} {_time.monotonic() - t0:.1f} s after "
          "the upload began")
    rc, flight, events = 0, None, []              # events: the flown log's /flight/events, and the live view's
    if view is not None:
        view.links.update(links)

    def event(message: str) -> None:
        events.append(message)
        if view is not None:
            view.event(message)

    try:
        flight = fly_plan(plan, links, fleet, arena, rehearse=args.rehearse, log=lambda m: (print(m), event(m)),
                     backend=backend)
    except UploadError as e:
        flight = getattr(e, "flight", None)
        print(f"drake-mfc: {e}{radio_log.mention()}", file=sys.stderr)
        event(f"aborted: {e}")
        rc = 1
    if view is not None:
        doc["live"] = {"url": view.url, "messages_sent": view.sent}
    if flight is not None:
        errors = tracking_error(plan, flight)
        # the last stage reached and how it ended; landed: true only where seen on the ground
        doc["stage"], doc["outcome"] = flight.stage, flight.outcome
        doc["flight"] = {"ok": rc == 0, "stage": flight.stage, "outcome": flight.outcome, "landed": flight.landed,
                         "told_to_land": flight.told_to_land, "aborted_at_s": flight.aborted_at or None,
                         **_figures(flight, errors)}
        for n, d in doc["drones"].items():
            d["landed"] = flight.landed_state.get(n, "unknown")
            d["landed_why"] = flight.landed_why.get(n, "" if d["landed"] is True else "not flown")
    if flight is not None and any(len(v) for v in flight.samples.values()):
        doc["flight"]["flown"] = _write_flown(args, plan, flight, errors, events)
    if flight is not None and flight.rehearsal is not None and flight.rehearsal["not_released"]:
        rc = 1
    if rc == 0 and flight is not None and flight.landed is not True:
        rc = 1                                     # flown without a fault, but not every drone was seen down
        print(f"drake-mfc: the flight ran without a fault, but not every drone was seen landed: "
              + "; ".join(f"{n}: {w}" for n, w in flight.landed_why.items()), file=sys.stderr)
        doc["flight"]["ok"] = False
    if rc == 0:
        print("rehearsal done: every phase ran with the motors held off, every drone disarmed and its override "
              "undone; no fault" if args.rehearse else "flight done: every drone seen landed and stopped; no fault")
    if emu is not None:
        print_emulated(emu)
    return rc


def _figures(flight, errors) -> dict:
    """What a flight's report keeps (the flown log's metadata and --json): how it
    started, its faults, each drone's largest tracking error and lowest battery."""
    import numpy as np

    reh = flight.rehearsal
    tracked = reh is None
    return {"start_method": flight.start_method, "start_spread_s": flight.start_spread,
            "start_radio_spread_s": flight.start_radio_spread,
            "start_last_radio_spread_s": flight.start_last_radio_spread,
            "takeoff_spread_s": flight.takeoff_spread, "faults": flight.faults, "host_stalls": flight.host_stalls,
            "clock_rates": flight.clock_rates,
            "tracking_error_max_m": {n: float(e[:, 1].max()) if len(e) and tracked else None
                                     for n, e in errors.items()},
            "vbat_min_v": {n: float(np.nanmin(s[:, 4])) if len(s) and np.isfinite(s[:, 4]).any() else None
                           for n, s in flight.samples.items()},
            "rehearsal": rehearsal_report(reh)}


def _write_flown(args, plan, flight, errors, events=()) -> str:
    import json

    import matplotlib.pyplot as plt

    from ..flight.formats.planfile import write_flown
    from ..common.io import write_figure
    from ..studies.plots import flown_figure

    default = ".rehearsal.mcap" if flight.rehearsal is not None else ".flown.mcap"
    out = Path(args.flown) if args.flown else Path(args.plan).with_suffix(default)
    fig = _figures(flight, errors)                # MCAP metadata is text: numbers as repr, the rest as JSON
    meta = {"start_method": fig["start_method"], "start_spread_s": repr(fig["start_spread_s"]),
            "takeoff_spread_s": repr(fig["takeoff_spread_s"]),
            **{k: json.dumps(fig[k]) for k in ("faults", "tracking_error_max_m", "vbat_min_v", "host_stalls", "clock_rates")},
            **({"rehearsal": json.dumps(fig["rehearsal"])} if fig["rehearsal"] is not None else {})}
    write_flown(plan.metadata, plan.names, flight.samples, out, meta, polys=plan.polys, events=list(events))
    fig = flown_figure(plan, flight, errors)
    write_figure(out.with_suffix(".png"), fig)
    plt.close(fig)
    if flight.rehearsal is not None:
        print(f"wrote the rehearsal's log {out} and {out.with_suffix('.png')} (tracking not checked: the motors "
              "were off)")
        return str(out)
    worst = {n: f"{e[:, 1].max():.3f}" for n, e in errors.items() if len(e)}
    what = "largest tracking error up to the abort" if flight.aborted_at else "largest tracking error"
    print(f"wrote the flown log {out} and {out.with_suffix('.png')}; {what} (m): "
          + (", ".join(f"{n} {v}" for n, v in worst.items()) or "none (aborted before the trajectory started)"))
    return str(out)
