"""All-or-nothing upload of a plan to a Crazyswarm2 fleet with stock cflib.

For every drone, in parallel (one thread each, every wait bounded):

1. connect (cflib's ``fully_connected``, bounded by ``connect_timeout``);
2. set ``commander.enHighLevel = 1`` and wait for the drone to confirm it;
3. check the trajectory memory is large enough, write the Poly4D pieces from
   address 0 (cflib's ``TrajectoryMemory``), read them back and compare byte
   for byte;
4. define trajectory 1 (offset 0, n pieces) with the high-level commander.

A timeout or a lost link is transient: the drone's attempt is retried (at most
``retries`` more times) on a fresh connection, and the report says so. A
memory too small, a failed write, and a read-back that still differs after the
retries are final. Only when every drone passed may :func:`fly` run: take off
together, start every trajectory at once, land; Ctrl-C or any error in flight
sends land, then stop, to every drone.

cflib's ``udp://`` driver has its resend timers off (``needs_resending =
False``: a lost reply would wait forever); for ``udp://`` links they are turned
on after opening, as the radio driver has them.
"""
from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass, field

from ..errors import UploadError
from .config import Fleet
from .planfile import PlanFile
from .poly import PiecewisePoly

TRAJECTORY_ID = 1


class _Transient(Exception):
    """A failure worth another attempt (timeout, lost link)."""


class _Final(Exception):
    """A failure no retry can fix."""


@dataclass
class DroneResult:
    name: str
    uri: str
    ok: bool = False
    error: str = ""
    retries: list[str] = field(default_factory=list)
    seconds: float = 0.0
    bytes: int = 0
    pieces: int = 0

    def describe(self) -> str:
        r = f"; retried {len(self.retries)}x ({'; '.join(self.retries)})" if self.retries else ""
        what = f"ok: {self.pieces} pieces ({self.bytes} bytes) written, read back identical, defined" if self.ok \
            else f"FAILED: {self.error}"
        return f"{self.name} ({self.uri}): {what}{r} [{self.seconds:.2f} s]"


@dataclass
class UploadReport:
    results: dict[str, DroneResult]
    seconds: float

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.results.values())

    @property
    def failures(self) -> dict[str, str]:
        return {n: r.error for n, r in self.results.items() if not r.ok}


def _init_cflib() -> None:
    import cflib.crtp

    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()


class _Link:
    """One connected Crazyflie with bounded waits."""

    def __init__(self, uri: str, cache_dir: str, connect_timeout: float):
        from cflib.crazyflie import Crazyflie

        self.uri = uri
        self.cf = Crazyflie(rw_cache=cache_dir)
        self.lost = threading.Event()
        self.lost_why = ""
        connected, failed = threading.Event(), threading.Event()
        self.cf.fully_connected.add_callback(lambda _u: connected.set())

        def on_fail(_u, msg):
            self.lost_why = str(msg).splitlines()[0] if msg else "connection failed"
            failed.set()
            self.lost.set()

        def on_lost(_u, msg):
            self.lost_why = str(msg).splitlines()[0] if msg else "link lost"
            self.lost.set()

        self.cf.connection_failed.add_callback(on_fail)
        self.cf.connection_lost.add_callback(on_lost)
        self.cf.open_link(uri)
        if self.cf.link is not None and uri.startswith("udp://"):
            self.cf.link.needs_resending = True
        t_end = time.monotonic() + connect_timeout
        while not connected.is_set():
            if failed.is_set():
                self.close()
                raise _Transient(f"connection failed ({self.lost_why})")
            if time.monotonic() > t_end:
                self.close()
                raise _Transient(f"no answer within {connect_timeout:g} s while connecting")
            connected.wait(0.02)

    def wait(self, ev: threading.Event, timeout: float, what: str) -> None:
        t_end = time.monotonic() + timeout
        while not ev.wait(0.02):
            if self.lost.is_set():
                raise _Transient(f"link lost while {what} ({self.lost_why})")
            if time.monotonic() > t_end:
                raise _Transient(f"no answer within {timeout:g} s while {what}")

    def close(self) -> None:
        try:
            self.cf.close_link()
        except Exception:       # closing a half-open link must never raise
            pass


def _poly4d(poly: PiecewisePoly):
    from cflib.crazyflie.mem import Poly4D

    out = []
    for k in range(poly.n_pieces):
        c = poly.coeffs[k]
        out.append(Poly4D(float(poly.durations[k]), *(Poly4D.Poly([float(v) for v in c[a]]) for a in range(4))))
    return out


def _upload_one(link: _Link, poly: PiecewisePoly, op_timeout: float, res: DroneResult) -> None:
    from cflib.crazyflie.mem import MemoryElement

    cf = link.cf
    ok = threading.Event()
    cf.param.add_update_callback(group="commander", name="enHighLevel",
                                 cb=lambda _n, v: ok.set() if str(v) == "1" else None)
    cf.param.set_value("commander.enHighLevel", "1")
    link.wait(ok, op_timeout, "setting commander.enHighLevel")
    mems = cf.mem.get_mems(MemoryElement.TYPE_TRAJ)
    if not mems:
        raise _Final("the drone reports no trajectory memory")
    mem = mems[0]
    image = poly.pack()
    if mem.size < len(image):
        raise _Final(f"trajectory memory too small: the plan needs {len(image)} bytes ({poly.n_pieces} pieces of 132), "
                     f"the drone has {mem.size}")
    mem.trajectory = _poly4d(poly)
    if b"".join(p.pack() for p in mem.trajectory) != image:
        raise _Final("internal error: cflib's Poly4D packing differs from the plan's bytes")
    done, failed = threading.Event(), threading.Event()
    mem.write_data(lambda _m, _a: done.set(), lambda _m, _a: (failed.set(), done.set()))
    link.wait(done, op_timeout, f"writing {len(image)} bytes")
    if failed.is_set():
        raise _Final(f"the drone refused the write of {len(image)} bytes (memory error)")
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
            raise _Transient("a read of the trajectory memory was already pending")
        link.wait(rd, op_timeout, f"reading back {len(image)} bytes")
    finally:
        cf.mem.mem_read_cb.remove_callback(on_read)
        cf.mem.mem_read_failed_cb.remove_callback(on_read_fail)
    if rfail.is_set():
        raise _Final("the drone refused the read-back of the trajectory memory")
    back = got.get("data", b"")
    if back != image:
        k = next((i for i, (a, b) in enumerate(zip(back, image)) if a != b), min(len(back), len(image)))
        raise _Transient(f"read-back mismatch at byte {k} of {len(image)} "
                         f"(wrote 0x{image[k]:02x}, read {('0x%02x' % back[k]) if k < len(back) else 'nothing'})")
    cf.high_level_commander.define_trajectory(TRAJECTORY_ID, 0, poly.n_pieces)
    res.bytes, res.pieces = len(image), poly.n_pieces


def _worker(name: str, uri: str, poly: PiecewisePoly, cache_dir: str, connect_timeout: float, op_timeout: float,
            retries: int, keep: bool, links: dict, res: DroneResult, tick) -> None:
    t0 = time.monotonic()
    last_transient = ""
    for attempt in range(retries + 1):
        link = None
        try:
            link = _Link(uri, cache_dir, connect_timeout)
            _upload_one(link, poly, op_timeout, res)
            res.ok = True
            if keep:
                links[name] = link
            else:
                link.close()
            break
        except _Final as e:
            res.error = str(e)
            if link:
                link.close()
            break
        except _Transient as e:
            last_transient = str(e)
            if link:
                link.close()
            if attempt < retries:
                res.retries.append(f"attempt {attempt + 1}: {e}")
            else:
                res.error = f"{last_transient} (after {retries + 1} attempts)"
        except Exception as e:     # cflib raising anything else: name it, never hang the fleet
            res.error = f"{type(e).__name__}: {e}"
            if link:
                link.close()
            break
    res.seconds = time.monotonic() - t0
    tick()


def upload(plan: PlanFile, fleet: Fleet, *, connect_timeout: float = 5.0, op_timeout: float = 20.0,
           retries: int = 2, parallel: bool = True, progress: bool = True,
           keep_links: bool = False) -> tuple[UploadReport, dict]:
    """Upload every drone's pieces; returns the report and (with ``keep_links``)
    the open links of the drones that passed, for :func:`fly`."""
    from tqdm.auto import tqdm

    missing = [n for n in plan.names if n not in fleet.names]
    if missing:
        raise UploadError("the plan names drones the fleet file does not enable",
                          {n: "not an enabled robot of the fleet file" for n in missing})
    _init_cflib()
    results = {n: DroneResult(n, fleet.robot(n).uri) for n in plan.names}
    links: dict = {}
    bar = tqdm(total=len(plan.names), desc="upload", unit="drone", disable=None if progress else True, leave=False)
    lock = threading.Lock()

    def tick():
        with lock:
            bar.update(1)

    per_drone = (retries + 1) * (connect_timeout + 3 * op_timeout) + 5
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="drake-mfc-toc-") as cache:
        threads = []
        for n in plan.names:
            args = (n, results[n].uri, plan.polys[n], cache, connect_timeout, op_timeout, retries, keep_links,
                    links, results[n], tick)
            th = threading.Thread(target=_worker, args=args, name=f"upload-{n}", daemon=True)
            threads.append(th)
            th.start()
            if not parallel:
                th.join(per_drone)
        t_end = time.monotonic() + per_drone
        for n, th in zip(plan.names, threads):
            th.join(max(0.0, t_end - time.monotonic()))
            if th.is_alive() and not results[n].error:
                results[n].error = f"did not finish within {per_drone:.0f} s"
                results[n].ok = False
    bar.close()
    return UploadReport(results, time.monotonic() - t0), links


def _flight_params(plan: PlanFile) -> dict:
    import yaml

    a = yaml.safe_load(plan.metadata.get("arena", "{}")) or {}
    return {"takeoff_height": float(a.get("takeoff", {}).get("height", 1.0)),
            "takeoff_duration": float(a.get("takeoff", {}).get("duration", 3.0)),
            "landing_height": float(a.get("landing", {}).get("height", 0.0)),
            "landing_duration": float(a.get("landing", {}).get("duration", 3.0)),
            "duration": float(plan.metadata.get("duration_s", max(p.duration for p in plan.polys.values())))}


def fly(plan: PlanFile, links: dict, log=print, sleep=time.sleep) -> None:
    """Take off together, start every trajectory at once, land, stop. Ctrl-C or any
    error (a lost link included) sends land, then stop, to every drone."""
    fp = _flight_params(plan)
    names = list(links)

    def all_(what, fn):
        for n in names:
            fn(links[n].cf.high_level_commander)
        log(f"{what}: {', '.join(names)}")

    def wait(seconds):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            lost = [n for n in names if links[n].lost.is_set()]
            if lost:
                raise UploadError("lost the link in flight", {n: links[n].lost_why or "link lost" for n in lost})
            sleep(min(0.05, max(0.0, t_end - time.monotonic())))

    try:
        all_("take off", lambda hl: hl.takeoff(fp["takeoff_height"], fp["takeoff_duration"]))
        wait(fp["takeoff_duration"] + 0.5)
        all_("start trajectory", lambda hl: hl.start_trajectory(TRAJECTORY_ID, 1.0, relative_position=False))
        wait(fp["duration"])
        all_("land", lambda hl: hl.land(fp["landing_height"], fp["landing_duration"]))
        wait(fp["landing_duration"] + 0.5)
        all_("stop", lambda hl: hl.stop())
    except BaseException:
        log("aborting the flight: land, then stop, every drone")
        for n in names:
            try:
                links[n].cf.high_level_commander.land(fp["landing_height"], fp["landing_duration"])
            except Exception:
                pass
        try:
            time.sleep(fp["landing_duration"])
        except KeyboardInterrupt:
            pass
        for n in names:
            try:
                links[n].cf.high_level_commander.stop()
            except Exception:
                pass
        raise
    finally:
        for n in names:
            links[n].close()
