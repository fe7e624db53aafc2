"""All-or-nothing set-up of a plan on a Crazyswarm2 fleet with stock cflib: the ground phase.

Before any radio traffic the plan is checked against the fleet (the same
robots, each plan starting above its robot's ``initial_position``;
:func:`preflight.plan_matches_fleet`). Then, for every drone in parallel (one
thread each, every wait bounded), in two stages so that nothing is written to
any drone while another one is still unreachable or misconfigured:

1. connect (:class:`link.Link`; cflib's TOC cache in a folder that lasts) and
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

from ...errors import UploadError
from ..config import Arena, Fleet
from .link import Final, Link, Transient, default_connect_timeout, init_cflib, toc_cache_dir
from ..formats.planfile import PlanFile
from ..planning.poly import PiecewisePoly
from .preflight import check_spot, estimate_of, plan_matches_fleet, supervisor_problem
from .setup import (FLIGHT_GROUP, POSE_LOG, MocapForwarder, battery_verdict, check_params, settle_estimator,
                    write_params)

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
    estimate: list[float] | None = None
    _writes: list = field(default_factory=list, repr=False)

    def fail(self, why: str) -> None:
        self.problems.append(why)
        self.ok = False

    @property
    def failure(self) -> str:
        return "; ".join(([self.error] if self.error else []) + self.problems)

    def describe(self) -> str:
        r = f"; retried {len(self.retries)}x ({'; '.join(self.retries)})" if self.retries else ""
        extra = "".join(f"; {w}" for w in self.notes + [f"warning: {w}" for w in self.warnings])
        if not self.ok and not self.failure:
            what = "not set up"
        elif self.ok:
            what = f"ok: {self.pieces} pieces ({self.bytes} bytes) written, read back identical, defined"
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


def _poly4d(poly: PiecewisePoly):
    from cflib.crazyflie.mem import Poly4D

    out = []
    for k in range(poly.n_pieces):
        c = poly.coeffs[k]
        out.append(Poly4D(float(poly.durations[k]), *(Poly4D.Poly([float(v) for v in c[a]]) for a in range(4))))
    return out


def upload_trajectory(link: Link, poly: PiecewisePoly, op_timeout: float, res: DroneResult,
                      image: bytes | None = None, fmt: str = "poly4d") -> None:
    """Write the trajectory-memory image (Poly4D pieces, or the compressed format's
    bytes) from address 0 with cflib, read it back byte for byte, define trajectory 1."""
    from cflib.crazyflie.high_level_commander import HighLevelCommander
    from cflib.crazyflie.mem import MemoryElement

    from ..planning.compressed import cflib_elements

    cf = link.cf
    mems = cf.mem.get_mems(MemoryElement.TYPE_TRAJ)
    if not mems:
        raise Final("the drone reports no trajectory memory")
    mem = mems[0]
    if fmt == "poly4d":
        image = poly.pack() if image is None else image
        mem.trajectory = _poly4d(poly)
    else:
        mem.trajectory = cflib_elements(image)
    if mem.size < len(image):
        raise Final(f"trajectory memory too small: the plan needs {len(image)} bytes ({poly.n_pieces} {fmt} pieces), "
                     f"the drone has {mem.size}")
    if b"".join(p.pack() for p in mem.trajectory) != image:
        raise Final(f"internal error: cflib's {fmt} packing differs from the plan's bytes")
    done, failed = threading.Event(), threading.Event()
    mem.write_data(lambda _m, _a: done.set(), lambda _m, _a: (failed.set(), done.set()))
    link.wait(done, op_timeout, f"writing {len(image)} bytes")
    if failed.is_set():
        raise Final(f"the drone refused the write of {len(image)} bytes (memory error)")
    got: dict[str, bytes] = {}
    rd, rfail = threading.Event(), threading.Event()

    def on_read(m, addr, data):
        if m.id == mem.id:
            got["data"] = bytes(data)
            rd.set()

    def on_read_fail(m, addr, data):
        if m.id == mem.id:
            rfail.set()
            rd.set()

    cf.mem.mem_read_cb.add_callback(on_read)
    cf.mem.mem_read_failed_cb.add_callback(on_read_fail)
    try:
        if not cf.mem.read(mem, 0, len(image)):
            raise Transient("a read of the trajectory memory was already pending")
        link.wait(rd, op_timeout, f"reading back {len(image)} bytes")
    finally:
        cf.mem.mem_read_cb.remove_callback(on_read)
        cf.mem.mem_read_failed_cb.remove_callback(on_read_fail)
    if rfail.is_set():
        raise Final("the drone refused the read-back of the trajectory memory")
    back = got.get("data", b"")
    if back != image:
        k = next((i for i, (a, b) in enumerate(zip(back, image)) if a != b), min(len(back), len(image)))
        raise Transient(f"read-back mismatch at byte {k} of {len(image)} "
                         f"(wrote 0x{image[k]:02x}, read {('0x%02x' % back[k]) if k < len(back) else 'nothing'})")
    kind = (HighLevelCommander.TRAJECTORY_TYPE_POLY4D if fmt == "poly4d"
            else HighLevelCommander.TRAJECTORY_TYPE_POLY4D_COMPRESSED)
    cf.high_level_commander.define_trajectory(TRAJECTORY_ID, 0, poly.n_pieces, type=kind)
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


def upload(plan: PlanFile, fleet: Fleet, *, arena: Arena | None = None, preflight: bool = False,
           connect_timeout: float | None = None, op_timeout: float = 20.0, retries: int = 2,
           parallel: bool = True, progress: bool = True, keep_links: bool = False, toc_cache=None,
           mocap: MocapForwarder | None = None) -> tuple[UploadReport, dict]:
    """Set every drone up and upload its pieces (and, with ``preflight``, run the
    on-board checks); returns the report and (with ``keep_links``, when every
    drone passed) the open links, for :func:`fly.fly`. Raises :class:`UploadError`
    when the plan was not made for this fleet (nothing is sent then)."""
    from tqdm.auto import tqdm

    arena = arena or Arena()
    problems = plan_matches_fleet(plan, fleet, arena.preflight_position_tolerance, arena.takeoff_height)
    if problems:
        raise UploadError(f"the plan was not made for the fleet {fleet.source or ''}".rstrip(), problems)
    if connect_timeout is None:
        connect_timeout = default_connect_timeout([fleet.robot(n).uri for n in plan.names])
    cache = toc_cache_dir(toc_cache)
    init_cflib()
    names = list(plan.names)
    results = {n: DroneResult(n, fleet.robot(n).uri) for n in names}
    links: dict[str, Link] = {}
    lock = threading.Lock()
    t0 = time.monotonic()
    starts = {n: time.monotonic() for n in names}

    def connect(n: str) -> Link:
        res = results[n]
        for attempt in range(retries + 1):
            try:
                return Link(res.uri, cache, connect_timeout)
            except Transient as e:
                if attempt < retries:
                    res.retries.append(f"attempt {attempt + 1}: {e}")
                else:
                    raise Transient(f"{e} (after {retries + 1} attempts)") from None
        raise AssertionError("unreachable")

    # -- stage 1: connect, check the parameters against the drone's TOC -------------
    def stage_connect(n: str) -> None:
        res = results[n]
        try:
            link = connect(n)
            with lock:
                links[n] = link
            res._writes, res.notes = check_params(link, fleet, n)
        except (Transient, Final) as e:
            res.error = str(e)

    bar = tqdm(total=2 * len(names), desc="upload", unit="step", disable=None if progress else True, leave=False)

    def tick():
        with lock:
            bar.update(1)

    bound1 = (retries + 1) * (connect_timeout + 5) + 5
    _run_parallel(names, stage_connect, bound1, results, parallel, tick)
    if any(r.error for r in results.values()):
        bar.close()
        for link in links.values():
            link.close()
        for r in results.values():
            r.seconds = time.monotonic() - starts[r.name]
            if not r.error:
                r.notes.append("connected and checked; nothing written, since another drone failed")
        return UploadReport(results, time.monotonic() - t0, "connect"), {}

    # -- stage 2: set up, upload, (pre-flight) -----------------------------------
    def set_up(n: str, link: Link) -> None:
        res = results[n]
        write_params(link, res._writes, op_timeout)
        if link.has_param("hlCommander.groupmask"):
            link.set_param("hlCommander.groupmask", FLIGHT_GROUP, op_timeout)
        tel = link.telemetry.get("pose") or link.start_log("pose", POSE_LOG, arena.flight_log_rate, op_timeout)
        upload_trajectory(link, plan.polys[n], op_timeout, res, plan.images.get(n), plan.trajectory_format)
        res.vbat = float(tel.get()["pm.vbat"])
        if not preflight:
            return
        err, warn = battery_verdict(res.vbat, fleet, n)
        if err:
            res.fail(err)
        if warn:
            res.warnings.append(warn)
        if mocap is not None and fleet.uses_mocap(n):
            mocap.attach(n, link)
        try:
            settle_estimator(link, arena.preflight_settle_timeout, arena.preflight_settle_variance)
        except Final as e:
            res.fail(str(e))
        else:
            time.sleep(2.5 / arena.flight_log_rate)          # a fresh pose after the settle
            est = estimate_of(link)
            res.estimate = [float(v) for v in est]
            spot = check_spot(est, n, fleet, arena.preflight_position_tolerance)
            if spot:
                res.fail(spot)
        sv = supervisor_problem(int(link.telemetry["pose"].get()["supervisor.info"]))
        if sv:
            res.fail(sv)

    def stage_setup(n: str) -> None:
        res = results[n]
        link = links[n]
        for attempt in range(retries + 1):
            res.problems.clear()
            try:
                set_up(n, link)
                res.ok = not res.problems
                return
            except Final as e:
                res.error = str(e)
                return
            except Transient as e:
                link.close()
                if attempt >= retries:
                    res.error = f"{e} (after {retries + 1} attempts)"
                    return
                res.retries.append(f"attempt {attempt + 1}: {e}")
                try:
                    link = connect(n)
                except Transient as e2:
                    res.error = str(e2)
                    return
                with lock:
                    links[n] = link

    bound2 = (retries + 1) * (connect_timeout + arena.preflight_settle_timeout + 6 * op_timeout) + 5
    _run_parallel(names, stage_setup, bound2, results, parallel, tick)
    bar.close()
    for r in results.values():
        r.seconds = time.monotonic() - starts[r.name]
    report = UploadReport(results, time.monotonic() - t0, "setup")
    if not (keep_links and report.ok):
        for n, link in links.items():
            if mocap is not None:
                mocap.detach(n)
            link.close()
        return report, {}
    return report, links
