"""What the flight commands (plan, check, export, upload, fly, emulate) share."""
from __future__ import annotations

from pathlib import Path

from ..core.errors import DrakeMfcError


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
        fw = getattr(closed, "firmware", None)
        if fw is not None:
            t0 = fw.timeline["start"]
            print(f"  firmware controller ({fw.model}, {fw.seconds:.1f} s): motor commands of 65535 (hover "
                  f"{fw.hover_command:.0f}); joints: within {fw.joint_window * 1000:.0f} ms after a piece starts")
            print("    drone   peak   at (s)   at joints   at (s)   between   past full scale (ms)   max error (m)")
            for d in fw.per_drone:
                print(f"    {d['name']:<7} {d['peak_motor']:>6.0f} {d['peak_motor_t'] - t0:>8.2f} "
                      f"{d.get('peak_motor_at_joints', float('nan')):>11.0f} "
                      f"{d.get('peak_motor_at_joints_t', float('nan')) - t0:>8.2f} "
                      f"{d.get('peak_motor_between_joints', float('nan')):>9.0f} {d['saturated_s'] * 1000:>22.0f} "
                      f"{d['max_error']:>15.4f}")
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


class RadioLog:
    """cflib's warnings and errors (its loggers' records and the tracebacks of
    its threads, e.g. callbacks on links that closed) go to ``path`` instead of
    the console, where a fleet that does not answer printed some thirty
    tracebacks before the summary; ``count`` says how many were written (the
    file is made only when there is one)."""

    def __init__(self, path):
        from pathlib import Path

        self.path, self.count = Path(path), 0

    def __enter__(self):
        import logging
        import threading

        log = self

        class _Counting(logging.FileHandler):
            def emit(self, record):
                log.count += 1
                super().emit(record)

        self._handler = _Counting(self.path, delay=True)
        self._handler.setFormatter(logging.Formatter("%(asctime)s %(threadName)s %(name)s %(levelname)s %(message)s"))
        self._logger = logging.getLogger("cflib")
        self._saved = (self._logger.propagate, self._logger.level, threading.excepthook)
        self._logger.addHandler(self._handler)
        self._logger.propagate = False
        self._logger.setLevel(logging.WARNING)

        def hook(a):
            if a.exc_type is SystemExit:
                return
            self._logger.error("exception in thread %s", getattr(a.thread, "name", "?"),
                               exc_info=(a.exc_type, a.exc_value, a.exc_traceback))

        threading.excepthook = hook
        return self

    def __exit__(self, *exc):
        import threading

        self._logger.propagate, level, threading.excepthook = self._saved
        self._logger.setLevel(level)
        self._logger.removeHandler(self._handler)
        self._handler.close()
        return False

    def mention(self) -> str:
        """A clause for the summary naming the file (empty when nothing was written)."""
        return f"; cflib's {self.count} warning(s) and error(s) are in {self.path}" if self.count else ""


def loopback_hint(uris) -> str:
    """For a fleet of loopback URIs that did not answer: where the drones would be."""
    if uris and all(u.startswith(("udp://127.", "udp://localhost")) for u in uris):
        return ("; hint: the fleet's URIs are loopback (udp://127.0.0.1:...), so nothing answers unless emulated "
                "drones listen there: add --emulate (or run 'drake-mfc emulate' beside)")
    return ""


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


def emulated_fleet(fleet, fleet_file=None, faults=None, rate=EMULATED_RADIO_RATE):
    """The emulated fleet for ``--emulate``: in this process for one radio, one
    process a radio for several (:mod:`..flight.twin.processes`)."""
    from urllib.parse import urlparse

    from ..flight.twin.emulator import EmulatedFleet

    hosts = {urlparse(r.uri).hostname for r in fleet.robots}
    if len(hosts) > 1 and fleet_file is not None and not faults:
        from ..flight.twin.processes import RadioProcesses

        return RadioProcesses(fleet, fleet_file, rate)
    return EmulatedFleet.for_fleet(fleet, faults, rate=rate)


def mocap_for(fleet, names, args, emu):
    """The motion-capture forwarder for the robots whose type enables it (None if
    none). Under ``--emulate`` with no system named, the emulated lab's own: it
    sees the emulated drones where they are (a static mock system would show them
    on their spots for the whole flight, and their estimates would stay there)."""
    from ..flight.config import MocapSystem
    from ..flight.lab.setup import MocapForwarder

    tracked = [n for n in names if fleet.uses_mocap(n)]
    if not tracked:
        return None
    system = MocapSystem.parse(args.mocap) if args.mocap else fleet.motion_capture
    source = None
    if system is None and emu is not None:
        system, source = MocapSystem("emulated"), emu.true_poses
    if system is None:
        raise DrakeMfcError(f"robots {', '.join(tracked)} are positioned by motion capture (robot_types "
                            "motion_capture.enabled) but no system is given: add --mocap TYPE@HOST or a "
                            "top-level motion_capture: {type, hostname} to the fleet file")
    fwd = MocapForwarder(system, tracked, source=source)
    try:
        fwd.check()
    except BaseException:
        fwd.close()
        raise
    who = ", ".join(tracked)
    print(f"motion capture: the emulator's, where the drones are; tracking {who}" if source is not None
          else f"motion capture {system.describe()}: tracking {who}; forwarding their poses")
    return fwd


def live_view(args, plan):
    """The Foxglove live view where --live asks for one (started, its address printed), else None."""
    if args.live is None:
        return None
    from ..flight.lab.live import LiveView

    from ..common.shipped import shipped_file

    view = LiveView(plan, port=args.live).start()
    layout = shipped_file("flight/foxglove_layout.json")
    print(f"live view: {view.url} (Foxglove: Open connection > Foxglove WebSocket; layout "
          f"{layout or 'flight/foxglove_layout.json in the repository'})")
    return view


def link_options(p, flight: str) -> None:
    """The options of a command that connects to the fleet (upload, fly); ``flight``: what its
    --start flies, for --rehearse's and --live's help."""
    from ._common import nonneg_int, positive_float

    p.add_argument("--rehearse", action="store_true",
                   help=f"with --start: the whole sequence ({flight}) with the motors held off by the firmware's "
                        "override (motorPowerSet.enable = 1, m1..m4 = 0; undone after the disarm, also on a fault or "
                        "Ctrl-C), to test radios, positioning, timing and the watchdog on the floor; tracking and "
                        "altitude checks are skipped; where the sequence outlasts the firmware's preflight timeout "
                        "(65.5 s at most) the flight is cut short")
    p.add_argument("--live", nargs="?", const=8765, type=nonneg_int, metavar="PORT",
                   help="with --start: a live view for Foxglove while it flies: a Foxglove WebSocket server on "
                        "127.0.0.1:PORT (default 8765) publishing the flown log's topics (each drone's pose, "
                        "battery and path, the flight's events); in Foxglove open a connection to "
                        "ws://127.0.0.1:PORT and import flight/foxglove_layout.json. Off by default")
    p.add_argument("--emulate", action="store_true",
                   help="first start emulated Crazyflies on the fleet's udp://127.0.0.1 URIs (a dry run)")
    p.add_argument("--mocap", metavar="TYPE[@HOST]",
                   help="motion-capture system for robots whose type enables motion_capture (vicon, optitrack, "
                        "qualisys, vrpn, ...; default: the fleet file's top-level motion_capture)")
    p.add_argument("--connect-timeout", type=positive_float, metavar="S",
                   help="seconds to wait for each connection (default: 10 + 8 per drone sharing a radio, "
                        "e.g. 90 s for 10 drones on one Crazyradio)")
    p.add_argument("--toc-cache", metavar="DIR",
                   help="folder of cflib's table-of-contents cache (default: $DRAKE_MFC_TOC_CACHE or "
                        "~/.cache/drake-mfc/toc)")
    p.add_argument("--timeout", type=positive_float, default=20.0, metavar="S",
                   help="seconds to wait for each step (parameter, write, read-back) (default: 20)")
    p.add_argument("--retries", type=nonneg_int, default=2, metavar="R",
                   help="extra attempts per drone after a timeout, lost link or read-back mismatch (default: 2)")


def needs_start(args, command: str) -> None:
    """--rehearse and --live act on the flight: refused without --start, saying what to add."""
    for opt, given in (("--rehearse", args.rehearse), ("--live", args.live is not None)):
        if given and not args.start:
            raise DrakeMfcError(f"{opt} acts on the flight: add --start ({command} --start {opt})")


def say_emulating(fleet, emu) -> None:
    """The line that says the fleet is emulated, and on which loopback radios."""
    from urllib.parse import urlparse

    hosts = ", ".join(f"{h} ({sum(urlparse(fleet.robot(n).uri).hostname == h for n in fleet.names)})"
                      for h in emu.radios)
    print(f"emulating {len(fleet.names)} Crazyflies on loopback (a dry run: nothing leaves this machine; "
          f"{len(emu.radios)} emulated radio(s) at {EMULATED_RADIO_RATE:g} round trips/s each, one a "
          f"loopback host, broadcasts on each: {hosts})")


def rehearsal_report(reh: dict | None) -> dict | None:
    """What ``--json`` and the flown log say of a rehearsal (None: a flight), the same for
    ``upload --rehearse`` and ``fly --rehearse``."""
    if reh is None:
        return None
    return {"motors_held_off": True, "tracking_checked": False, "altitude_checked": False,
            "preflight_timeout_ms": reh["timeout_ms"], "sequence_s": reh["sequence_s"],
            "trajectory_rehearsed_s": reh["trajectory_s"], "trajectory_shortened": reh["shortened"],
            "override_undone": reh["released"], "override_not_undone": reh["not_released"]}
