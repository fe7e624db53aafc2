"""All-or-nothing set-up of a plan on a Crazyswarm2 fleet with stock cflib: the ground phase.

Before any radio traffic the plan is checked against the fleet (the same
robots, each plan starting above its robot's ``initial_position``;
:func:`preflight.plan_matches_fleet`). Then, for every drone in parallel (one
thread each, every wait bounded), in two stages so that nothing is written to
any drone while another one is still unreachable or misconfigured:

1. connect (a :class:`radio.DroneLink` from the backend; with cflib, its TOC cache in a folder that lasts) and
   check the fleet file's ``firmware_params`` against the drone's table of
   contents;
2. write the parameters (confirmed), start the pose/battery/supervisor log,
   put the drone in this tool's broadcast group, and write, read back byte for
   byte and define the trajectory; with ``preflight`` also forward motion
   capture, reset the estimator and wait for it to settle, and check the
   drone's spot, its supervisor state and its battery (:mod:`preflight`).

A timeout or a lost link is transient: the drone's stage is retried (at most
``retries`` more times) on a fresh connection, and the report says so. A
missing parameter, a memory too small or a failed write are final. Every
failure of every drone is named in one report; only when every drone passed
may :func:`fly.fly` run.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from ...core.errors import ConfigError, UploadError
from ..config import Arena, Fleet
from .link import CflibBackend, toc_cache_dir
from .radio import (Backend, DroneLink, Final, Transient, broadcast_groups, broadcast_uri, close_links,
                    default_connect_timeout, radio_id, shared_radio_ids, telemetry_rate)
from ..formats.planfile import PlanFile
from ..planning.poly import PiecewisePoly
from .preflight import check_spot, estimate_of, plan_matches_fleet, supervisor_problem
from ..planning.firmware import controller_record
from .setup import (FLIGHT_GROUP, VBAT, MocapForwarder, battery_verdict, check_controller, check_params,
                    pose_log_for, settle_estimator, verify_controller, write_params)

TRAJECTORY_ID = 1


@dataclass
class DroneResult:
    name: str
    uri: str
    ok: bool = False
    error: str = ""
    problems: list[str] = field(default_factory=list)
    retries: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    bytes: int = 0
    pieces: int = 0
    vbat: float | None = None
    #: whether its battery is checked and watched (False: the firmware has no power management)
    battery_watched: bool = True
    #: the CRTP protocol version its firmware speaks (None: not connected)
    protocol: int | None = None
    estimate: list[float] | None = None
    _writes: list = field(default_factory=list, repr=False)
    _log: list = field(default_factory=list, repr=False)

    def fail(self, why: str) -> None:
        self.problems.append(why)
        self.ok = False

    @property
    def failure(self) -> str:
        return "; ".join(([self.error] if self.error else []) + self.problems)

    #: whether a trajectory was to be written (False: the closed loop's set-up)
    trajectory: bool = True

    def describe(self) -> str:
        r = f"; retried {len(self.retries)}x ({'; '.join(self.retries)})" if self.retries else ""
        extra = "".join(f"; {w}" for w in self.notes + [f"warning: {w}" for w in self.warnings])
        if not self.ok and not self.failure:
            what = "not set up"
        elif self.ok:
            what = (f"ok: {self.pieces} pieces ({self.bytes} bytes) written, read back identical, defined"
                    if self.trajectory else "ok: set up (no trajectory written: the closed loop sends go_to)")
            if self.vbat is not None:
                what += f"; battery {self.vbat:.2f} V"
            if self.estimate is not None:
                what += f"; at ({', '.join(f'{v:.2f}' for v in self.estimate)})"
        else:
            what = f"FAILED: {self.failure}"
        return f"{self.name} ({self.uri}): {what}{extra}{r} [{self.seconds:.2f} s]"


@dataclass
class UploadReport:
    results: dict[str, DroneResult]
    seconds: float
    stage: str = "done"

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.results.values())

    @property
    def failures(self) -> dict[str, str]:
        return {n: r.failure for n, r in self.results.items() if not r.ok and r.failure}


def upload_trajectory(link: DroneLink, poly: PiecewisePoly, op_timeout: float, res: DroneResult,
                      image: bytes | None = None, fmt: str = "poly4d") -> None:
    """Write the trajectory-memory image (Poly4D pieces, or the compressed format's
    bytes) from address 0, read it back byte for byte, define trajectory 1."""
    image = poly.pack() if image is None else image
    size = link.trajectory_memory_size()
    if size < len(image):
        raise Final(f"trajectory memory too small: the plan needs {len(image)} bytes ({poly.n_pieces} {fmt} pieces), "
                    f"the drone has {size}")
    link.write_trajectory(image, poly, fmt, op_timeout)
    back = link.read_trajectory(len(image), op_timeout)
    if back != image:
        k = next((i for i, (a, b) in enumerate(zip(back, image)) if a != b), min(len(back), len(image)))
        raise Transient(f"read-back mismatch at byte {k} of {len(image)} "
                        f"(wrote 0x{image[k]:02x}, read {('0x%02x' % back[k]) if k < len(back) else 'nothing'})")
    link.define_trajectory(TRAJECTORY_ID, poly.n_pieces, compressed=fmt != "poly4d")
    res.bytes, res.pieces = len(image), poly.n_pieces


def _run_parallel(names: list[str], work, bound: float, results: dict[str, DroneResult], parallel: bool,
                  tick) -> None:
    """``work(name)`` for every drone in its own thread, joined within ``bound`` seconds."""
    def run(n):
        try:
            work(n)
        except Exception as e:          # never let one drone's surprise hang or hide the others
            results[n].error = results[n].error or f"{type(e).__name__}: {e}"
            results[n].ok = False
        finally:
            tick()

    threads = []
    for n in names:
        th = threading.Thread(target=run, args=(n,), name=f"drone-{n}", daemon=True)
        threads.append(th)
        th.start()
        if not parallel:
            th.join(bound)
    t_end = time.monotonic() + bound
    for n, th in zip(names, threads):
        th.join(max(0.0, t_end - time.monotonic()))
        if th.is_alive():
            results[n].error = results[n].error or f"did not finish within {bound:.0f} s"
            results[n].ok = False


def _retrying(res: DroneResult, retries: int, work, *, after_failure=lambda: None, before_retry=lambda: None):
    """``work()``, again after each :class:`Transient` (at most ``retries`` more
    times, each recorded in ``res.retries``); the last one is raised naming the
    attempts. ``after_failure`` runs after every failed attempt, ``before_retry``
    before the next (a :class:`Transient` from it ends the retries)."""
    for attempt in range(retries + 1):
        try:
            return work()
        except Transient as e:
            after_failure()
            if attempt >= retries:
                raise Transient(f"{e} (after {retries + 1} attempts)") from None
            res.retries.append(f"attempt {attempt + 1}: {e}")
            before_retry()
    raise AssertionError("unreachable")


def pack_mocap(mocap: MocapForwarder, fleet: Fleet, names: list[str], backend: Backend) -> dict[str, str]:
    """Where every tracked drone of ``names`` is on a Crazyradio (or an emulated
    radio that broadcasts), ``mocap`` sends each radio's frames packed on that
    radio's broadcast; a radio where two tracked drones answer to one packed id
    keeps one packet a link (each would fly on the other's pose). Returns a
    warning for each drone of such a radio."""
    tracked = [n for n in names if fleet.uses_mocap(n)]
    groups = broadcast_groups(fleet, tracked, udp=backend.udp_broadcasts) if tracked else None
    if groups is None:
        return {}
    shared = shared_radio_ids(fleet, tracked)
    warnings = {n: f"answers to packed motion-capture id {i} (its address's last byte) with "
                   f"{', '.join(m for m in ns if m != n)} on its radio: that radio's poses go one packet a link"
                for clashes in shared.values() for i, ns in clashes for n in ns}
    mocap.use_broadcasts({key: (backend.broadcaster(broadcast_uri(fleet, ns), 1, 0.0),
                                {n: radio_id(fleet.robot(n).uri) for n in ns})
                          for key, ns in groups.items() if key not in shared})
    return warnings


@dataclass
class _Upload:
    """One upload's state: what every drone's stages read and write."""

    plan: PlanFile
    fleet: Fleet
    arena: Arena
    preflight: bool
    connect_timeout: float
    op_timeout: float
    retries: int
    backend: Backend
    cache: object
    mocap: MocapForwarder | None
    required: tuple[str, ...] = ()
    required_for: str = "this flight"
    #: write and verify each drone's trajectory (False: the closed loop, which commands go_to instead)
    trajectories: bool = True

    def __post_init__(self):
        self.clock = self.backend.clock
        self.names = list(self.plan.names)
        self.results = {n: DroneResult(n, self.fleet.robot(n).uri) for n in self.names}
        for r in self.results.values():
            r.trajectory = self.trajectories
        self.links: dict[str, DroneLink] = {}
        self.lock = threading.Lock()
        self.starts = {n: self.clock.monotonic() for n in self.names}
        #: the on-board controller the plan was checked for (a plan from before it was recorded: the
        #: Mellinger its firmware check flew)
        self.controller = self.plan.controller or controller_record()
        if self.mocap is not None:
            for n, warning in pack_mocap(self.mocap, self.fleet, self.names, self.backend).items():
                self.results[n].warnings.append(warning)
        #: each drone's telemetry rate: flight.log_rate within its radio's budget (:func:`.radio.telemetry_rate`)
        self.log_rates = telemetry_rate(self.fleet, self.names, self.arena.flight.log_rate)
        slowest = min(self.log_rates.values())
        if self.arena.flight.link_timeout < 2.0 / slowest:
            raise ConfigError("flight.link_timeout", self.arena.flight.link_timeout,
                              f"at least two periods of the slowest telemetry (>= {2.0 / slowest:g} s: "
                              f"{slowest:g} Hz within its radio's budget)")

    def connect(self, n: str) -> DroneLink:
        res = self.results[n]
        return _retrying(res, self.retries, lambda: self.backend.connect(res.uri, self.cache, self.connect_timeout))

    def stage_connect(self, n: str) -> None:
        """Stage 1: connect, check the fleet file's parameters against the drone's TOC."""
        res = self.results[n]
        try:
            link = self.connect(n)
            with self.lock:
                self.links[n] = link
            res.protocol = getattr(link, "protocol_version", None)
            res._writes, res.notes = check_params(link, self.fleet, n)
            res._log, note = pose_log_for(link, self.fleet, n)
            res.battery_watched = note is None
            if note:
                res.notes.append(note)
            writes, notes = check_controller(link, self.fleet, n, self.controller)
            res._writes += writes
            res.notes += notes
            missing = [p for p in self.required if not link.has_param(p)]
            if missing:
                raise Final(f"the firmware has no {', '.join(missing)} (needed for {self.required_for})")
        except (Transient, Final) as e:
            res.error = str(e)

    def stage_setup(self, n: str) -> None:
        """Stage 2: set up, upload, (pre-flight); a transient failure is retried on a fresh connection."""
        res = self.results[n]

        def attempt():
            res.problems.clear()
            self.set_up(n, self.links[n])

        def reconnect():
            link = self.connect(n)
            with self.lock:
                self.links[n] = link

        try:
            _retrying(res, self.retries, attempt, after_failure=lambda: self.links[n].close(),
                      before_retry=reconnect)
            res.ok = not res.problems
        except (Final, Transient) as e:
            res.error = str(e)

    def set_up(self, n: str, link: DroneLink) -> None:
        res, arena, op = self.results[n], self.arena, self.op_timeout
        write_params(link, res._writes, op)
        verify_controller(link, self.controller, op)
        if link.has_param("hlCommander.groupmask"):
            link.set_param("hlCommander.groupmask", FLIGHT_GROUP, op)
        tel = link.telemetry.get("pose") or link.start_log("pose", res._log, self.log_rates[n], op)
        if self.trajectories:
            upload_trajectory(link, self.plan.polys[n], op, res, self.plan.images.get(n), self.plan.trajectory_format)
        res.vbat = float(tel.get()[VBAT]) if res.battery_watched else None
        if self.preflight:
            self.check_on_board(n, link)

    def check_on_board(self, n: str, link: DroneLink) -> None:
        """The pre-flight checks: battery, positioning (motion capture, estimator settled), spot, supervisor."""
        res, arena, fleet = self.results[n], self.arena, self.fleet
        err, warn = battery_verdict(res.vbat, fleet, n) if res.vbat is not None else (None, None)
        if err:
            res.fail(err)
        if warn:
            res.warnings.append(warn)
        if self.mocap is not None and fleet.uses_mocap(n):
            self.mocap.attach(n, link)
        try:
            settle_estimator(link, arena.preflight.settle_timeout, arena.preflight.settle_variance)
        except Final as e:
            res.fail(str(e))
        else:
            self.clock.sleep(2.5 / self.log_rates[n])              # a fresh pose after the settle
            est = estimate_of(link)
            res.estimate = [float(v) for v in est]
            spot = check_spot(est, n, fleet, arena.preflight.position_tolerance)
            if spot:
                res.fail(spot)
        sv = supervisor_problem(int(link.telemetry["pose"].get()["supervisor.info"]))
        if sv:
            res.fail(sv)

    def close_all(self) -> None:
        if self.mocap is not None:
            for n in self.links:
                self.mocap.detach(n)
        close_links(self.links.values(), self.backend.concurrent)

    def report(self, t0: float, stage: str) -> UploadReport:
        for r in self.results.values():
            r.seconds = self.clock.monotonic() - self.starts[r.name]
        return UploadReport(self.results, self.clock.monotonic() - t0, stage)


def upload(plan: PlanFile, fleet: Fleet, *, arena: Arena | None = None, preflight: bool = False,
           connect_timeout: float | None = None, op_timeout: float = 20.0, retries: int = 2,
           parallel: bool = True, progress: bool = True, keep_links: bool = False, toc_cache=None,
           mocap: MocapForwarder | None = None, backend: Backend | None = None,
           required: tuple[str, ...] = (), required_for: str = "",
           trajectories: bool = True) -> tuple[UploadReport, dict]:
    """Set every drone up and upload its pieces (and, with ``preflight``, run the
    on-board checks); returns the report and (with ``keep_links``, when every
    drone passed) the open links, for :func:`fly.fly`. Raises :class:`UploadError`
    when the plan was not made for this fleet (nothing is sent then). ``backend``:
    what carries the packets (:mod:`.radio`; default stock cflib). ``required``:
    parameters every drone's firmware must have (checked at connect, before
    anything is written; ``required_for`` says what for). ``trajectories`` False: set up
    and check without writing trajectories (the closed loop's, which sends go_to)."""
    from tqdm.auto import tqdm

    arena = arena or Arena()
    problems = plan_matches_fleet(plan, fleet, arena.preflight.position_tolerance, arena.takeoff.height)
    if problems:
        raise UploadError(f"the plan was not made for the fleet {fleet.source or ''}".rstrip(), problems)
    if connect_timeout is None:
        connect_timeout = default_connect_timeout([fleet.robot(n).uri for n in plan.names])
    cache = toc_cache_dir(toc_cache)
    backend = backend or CflibBackend()
    backend.prepare()
    parallel = parallel and backend.concurrent
    up = _Upload(plan, fleet, arena, preflight, connect_timeout, op_timeout, retries, backend, cache, mocap,
                 tuple(required), required_for or "this flight", trajectories)
    t0 = up.clock.monotonic()
    bar = tqdm(total=2 * len(up.names), desc="upload", unit="step", disable=None if progress else True, leave=False)

    def tick():
        with up.lock:
            bar.update(1)

    bound1 = (retries + 1) * (connect_timeout + 5) + 5
    # A shared table-of-contents cache: the first drone connects alone, so with an
    # empty cache it alone downloads the tables (cflib keys them by their CRC) and
    # every drone of that firmware after it reads them from the cache, instead of
    # every link downloading its own ~1,100 entries at once (100 drones on 7
    # emulated radios: 4 s to connect instead of minutes: benchmarks/lab_scale.py).
    pilot, rest = up.names[:1], up.names[1:]
    _run_parallel(pilot, up.stage_connect, bound1, up.results, parallel, tick)
    _run_parallel(rest, up.stage_connect, bound1, up.results, parallel, tick)
    if any(r.error for r in up.results.values()):
        bar.close()
        close_links(up.links.values(), backend.concurrent)
        for r in up.results.values():
            if not r.error:
                r.notes.append("connected and checked; nothing written, since another drone failed")
        return up.report(t0, "connect"), {}
    bound2 = (retries + 1) * (connect_timeout + arena.preflight.settle_timeout + 6 * op_timeout) + 5
    _run_parallel(up.names, up.stage_setup, bound2, up.results, parallel, tick)
    bar.close()
    report = up.report(t0, "preflight" if preflight else "setup")
    if not (keep_links and report.ok):
        up.close_all()
        return report, {}
    return report, up.links
