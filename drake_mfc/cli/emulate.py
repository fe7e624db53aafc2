"""``drake-mfc emulate``: emulated Crazyflies on loopback UDP."""
from __future__ import annotations

from ..core.errors import DrakeMfcError
from ._common import DEFAULT_FLEET, int_at_least, nonneg_float, nonneg_int, positive_float, positive_int, unit_float
from ._flight import EMULATED_RADIO_RATE, print_emulated


def register(sub) -> None:
    em = sub.add_parser("emulate", help="emulated Crazyflies on loopback UDP (for dry runs and tests)",
                        description="Serve emulated Crazyflies on loopback UDP ports (one emulated Crazyradio a "
                                    "loopback host, 127.0.0.R, with its broadcast address) that behave like the "
                                    "firmware (tables of contents of real size, typed parameters, logging, "
                                    "supervisor arming, Kalman estimator, battery, high-level commander with "
                                    "replies, flying the uploaded trajectory in real time). Each records what it "
                                    "received; fault options apply to --faulty drones (default: all).")
    src = em.add_mutually_exclusive_group()
    src.add_argument("--fleet", default=DEFAULT_FLEET, metavar="FILE",
                     help=f"emulate the robots of this crazyflies.yaml, standing on their initial_position "
                          f"(default: {DEFAULT_FLEET})")
    src.add_argument("--drones", type=positive_int, metavar="K", help="emulate K drones cf01.. instead")
    em.add_argument("--base-port", type=int_at_least(1024), default=19850, metavar="P",
                    help="with --drones: the first UDP port (default: 19850)")
    em.add_argument("--rate", type=nonneg_float, default=EMULATED_RADIO_RATE, metavar="R",
                    help=f"round trips per second the drones of one loopback host share, as one Crazyradio (default: "
                         f"{EMULATED_RADIO_RATE:g}; 0: no limit)")
    em.add_argument("--loss", type=unit_float, default=0.0, metavar="P", help="drop received packets with probability P")
    em.add_argument("--delay", type=nonneg_float, default=0.0, metavar="S", help="delay every reply by S seconds")
    em.add_argument("--silent-after", type=nonneg_int, metavar="N", help="stop answering after N packets")
    em.add_argument("--memory-size", type=positive_int, default=4096, metavar="B",
                    help="trajectory memory in bytes (default: 4096)")
    em.add_argument("--corrupt-readback", action="store_true", help="flip a bit in memory read-backs")
    em.add_argument("--battery", type=positive_float, default=4.15, metavar="V", help="battery voltage (default: 4.15)")
    em.add_argument("--refuse-arming", action="store_true", help="refuse the supervisor's arming request")
    em.add_argument("--wrong-spot", type=float, nargs=3, metavar=("DX", "DY", "DZ"),
                    help="stand this far (m) from the fleet file's initial_position")
    em.add_argument("--link-lost-after", type=nonneg_float, metavar="S",
                    help="go silent S seconds after the trajectory starts")
    em.add_argument("--drift-after", type=nonneg_float, metavar="S",
                    help="drift off the plan (0.5 m/s) S seconds after the trajectory starts")
    em.add_argument("--battery-after", type=nonneg_float, metavar="S",
                    help="a failing battery: S s after the first high-level command in the air it reads "
                         "--battery-low volts under load (default 3.5)")
    em.add_argument("--battery-low", type=positive_float, default=3.5, metavar="V",
                    help="what a failing battery reads in flight (default: 3.5)")
    em.add_argument("--weak-after", type=nonneg_float, metavar="S",
                    help="a weak motor: S s after the first high-level command in the air the drone moves at only "
                         "--weak of its setpoint's velocity (it lags a moving setpoint)")
    em.add_argument("--weak", type=positive_float, default=0.5, metavar="F",
                    help="the weak drone's fraction of its setpoint's velocity, in (0, 1] (default: 0.5)")
    em.add_argument("--estimate-drift-after", type=nonneg_float, metavar="S",
                    help="a drifting estimate: S s after the first high-level command in the air the positions "
                         "its estimator fuses walk away from the truth at --estimate-drift-speed m/s along x")
    em.add_argument("--estimate-drift-speed", type=nonneg_float, default=0.05, metavar="V",
                    help="the estimate's drift in m/s (default: 0.05)")
    em.add_argument("--push-after", type=nonneg_float, metavar="S",
                    help="a gust: S seconds after its first high-level command in the air (the trajectory's start, "
                         "or the closed loop's first go_to) the drone is pushed --push metres off its setpoint, and "
                         "its controller flies it back")
    em.add_argument("--push", type=float, nargs=3, metavar=("DX", "DY", "DZ"), default=(0.5, 0.0, 0.0),
                    help="the gust's displacement in metres (default: 0.5 0 0)")
    em.add_argument("--controller-fixed", type=int, choices=range(1, 6), metavar="C",
                    help="run controller C (1 PID, 2 Mellinger, ...) whatever stabilizer.controller is told, as a "
                         "build with its choice compiled out (default: obey the parameter, PID until told)")
    em.add_argument("--no-pm", action="store_true",
                    help="firmware without power management (no pm log group), as the firmware's software in the "
                         "loop (CrazySim)")
    em.add_argument("--protocol-version", type=int, choices=range(1, 21), default=None, metavar="V",
                    help="the CRTP protocol version to report (default: 12; below 12 there is no supervisor port "
                         "and arming goes over the platform port, below 10 no START_TRAJECTORY_2, below 8 no "
                         "GO_TO_2, as older firmware: such a command gets ENOEXEC); with --faulty, only those "
                         "drones speak it (a mixed radio), the others 12")
    em.add_argument("--clock-rate", type=positive_float, default=1.0, metavar="R",
                    help="the drones' clocks run at R of wall time (their log stamps; e.g. 0.9, as a software-in-the-"
                         "loop firmware starved of CPU); default 1")
    em.add_argument("--firmware", metavar="PATH/cf2",
                    help="the Crazyflie firmware itself in the loop: one instance of this software-in-the-loop build "
                         "(bash scripts/build_sitl_firmware.sh) a drone of --fleet, each flying this tool's airframe "
                         "model (the one the firmware's controllers assume) at its URI; the fault options do not apply")
    em.add_argument("--realtime", choices=("auto", "on", "off"), default="auto",
                    help="with --firmware: the instances and the physics at real-time priority (auto: where a core "
                         "is left for the lab's own process; on: always, where the OS allows; off: never)")
    em.add_argument("--faulty", nargs="+", metavar="NAME", help="drones the faults apply to (default: all)")
    em.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    em.add_argument("--record", metavar="FILE.json", help="write what every drone received")
    em.add_argument("--poses-to", type=_host_port, metavar="HOST:PORT",
                    help="send where the drones are (one JSON datagram, {\"bodies\": {name: [[x, y, z], [qx, qy, qz, "
                         "qw]]}}, 100 times a second) to this UDP address: the emulated lab's motion capture "
                         "(upload --emulate listens for it)")
    em.add_argument("--radio", metavar="HOST",
                    help="with --fleet: emulate only the drones on this loopback host (one emulated radio; "
                         "upload --emulate runs one such process a radio)")
    em.set_defaults(func=run)


def _host_port(text: str) -> tuple[str, int]:
    import argparse

    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"got {text!r}; allowed: HOST:PORT with a UDP port in [1, 65535]")
    return host, int(port)


def run(args) -> int:
    import dataclasses
    import threading

    from ..flight.config import Fleet
    from ..flight.twin.emulator import EmulatedFleet, Faults
    from ..common.io import write_json

    if args.firmware:
        return _firmware_in_the_loop(args)

    if args.drones is not None:
        robots = [(f"cf{i + 1:02d}", f"udp://127.0.0.1:{args.base_port + i}") for i in range(args.drones)]
        fleet = None
    else:
        fleet = Fleet.load(args.fleet)
        if args.radio:
            from urllib.parse import urlparse

            mine = [r for r in fleet.robots if urlparse(r.uri).hostname == args.radio]
            if not mine:
                hosts = sorted({urlparse(r.uri).hostname or "" for r in fleet.robots})
                raise DrakeMfcError(f"--radio {args.radio}: no drone of {args.fleet} is there ({', '.join(hosts)})")
            fleet = dataclasses.replace(fleet, robots=tuple(mine))
        robots = [(r.name, r.uri) for r in fleet.robots]
    names = [n for n, _ in robots]
    faulty = args.faulty or names
    unknown = sorted(set(faulty) - set(names))
    if unknown:
        raise DrakeMfcError(f"--faulty {unknown[0]}: not an emulated drone ({', '.join(names)})")
    f = Faults(loss=args.loss, delay=args.delay, silent_after=args.silent_after, memory_size=args.memory_size,
               corrupt_readback=args.corrupt_readback, battery=args.battery, refuse_arming=args.refuse_arming,
               standing_offset=tuple(args.wrong_spot) if args.wrong_spot else (0.0, 0.0, 0.0),
               link_lost_after=args.link_lost_after, drift_after=args.drift_after,
               controller_fixed=args.controller_fixed, push_after=args.push_after,
               battery_after=args.battery_after, battery_low=args.battery_low,
               weak_after=args.weak_after, weak=args.weak, estimate_drift_after=args.estimate_drift_after,
               estimate_drift_speed=args.estimate_drift_speed,
               push=tuple(args.push) if args.push_after is not None else (0.0, 0.0, 0.0), clock_rate=args.clock_rate)
    faults = {n: f for n in faulty} if f != Faults() else {}
    rate = None if args.rate == 0 else args.rate
    firmware = {"without_logs": ("pm",) if args.no_pm else (),
                **({"protocol_version": {n: args.protocol_version for n in faulty}} if args.protocol_version else {})}
    emu = EmulatedFleet.for_fleet(fleet, faults, rate=rate, **firmware) if fleet is not None else \
        EmulatedFleet(robots, faults, rate=rate, **firmware)
    # Ctrl-C, or SIGTERM, stops it even where SIGINT was ignored when it started: a process started in the
    # background of a non-interactive shell (nohup ... &) inherits SIGINT ignored, and Python then installs no
    # KeyboardInterrupt handler (upload --emulate's radio processes stop on SIGINT, sent as soon as this
    # process says "Ctrl-C to stop": the handlers are in place before it says so).
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    with emu:
        stop_poses = threading.Event()
        if args.poses_to:
            from ..flight.twin.processes import stream_poses

            threading.Thread(target=stream_poses, args=(emu.true_poses, args.poses_to, stop_poses),
                             name="poses-to", daemon=True).start()
        print(f"emulating {len(robots)} Crazyflies: " + ", ".join(f"{n} {u}" for n, u in robots))
        _serve(args.duration)
        stop_poses.set()
        print_emulated(emu)
        if args.record:
            write_json(args.record, {n: {**d.summary(), "t0": d._t0, "log": [{"t": e.t, "kind": e.kind, **e.data}
                                                                 for e in d.events]}
                                     for n, d in emu.drones.items()})
            print(f"wrote {args.record}")
    return 0


def _firmware_in_the_loop(args) -> int:
    """``--firmware``: the fleet's drones as instances of the firmware itself (flight/twin/sitl.py)."""
    import signal

    from ..flight.config import Fleet
    from ..flight.twin.sitl import SitlFleet

    if args.drones is not None:
        raise DrakeMfcError("--firmware flies the drones of a fleet file (--fleet), standing on their "
                            "initial_position: --drones is for the emulator")
    fleet = Fleet.load(args.fleet)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    with SitlFleet(fleet, args.firmware, realtime={"auto": "auto", "on": True, "off": False}[args.realtime]) as sitl:
        print(f"firmware in the loop: {len(fleet)} instance{'' if len(fleet) == 1 else 's'} of {args.firmware}"
              + (" at real-time priority" if sitl.realtime else
                 " (not at real-time priority: " + ("--realtime off" if args.realtime == "off" else
                                                    "no core would be left for the lab's process"
                                                    if not sitl.spare_core and args.realtime == "auto"
                                                    else "the OS does not allow it")
                 + "; a starved instance's clock runs slow, and the tool's reports say so)") + ": "
              + ", ".join(f"{r.name} {r.uri}" for r in fleet.robots))
        _serve(args.duration)
        rate = sitl.physics_rate()
        for n, d in sitl.summary().items():
            print(f"  {n} ({d['uri']}): at {d['position']}; {d['motor_packets']} motor packets, "
                  f"{d['relayed'][0]} packets from the lab, {d['relayed'][1]} to it"
                  + ("" if d["running"] else "; its instance had exited"))
        print(f"  physics: {rate:.3f} of real time ({sitl.late_steps} resumptions after falling behind)")
    return 0


def _serve(duration: float | None) -> None:
    """Until Ctrl-C (or SIGTERM), or ``duration`` seconds; says so first (the line a caller waits for)."""
    import time

    t_end = time.monotonic() + duration if duration else None
    try:
        print("Ctrl-C to stop" + (f" (or after {duration:g} s)" if duration else ""), flush=True)
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
