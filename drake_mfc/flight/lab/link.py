"""The cflib backend of the radio seam (:mod:`.radio`): the link to one
Crazyflie over stock cflib: connect (bounded, with a TOC cache that lasts),
parameters, telemetry log blocks, the trajectory memory, the high-level
commander (and its replies, which cflib does not read), the supervisor, and
broadcasts on a Crazyradio channel.

Connecting downloads the parameter and log tables of contents (firmware 2025:
about 420 parameters and 700 log variables, one round trip an entry) and then
reads every parameter's value. On a Crazyradio this takes seconds a drone, and
drones sharing one radio share its round trips. cflib keeps the tables of
contents in a cache keyed by their CRC (:func:`toc_cache_dir`), so later
connects only read the values. The radio link acknowledges and resends lost
packets; cflib's ``udp://`` driver (the emulator, SITL) has its resend timers
off, so for ``udp://`` links they are turned on after opening, as cflib has
them for the radio.
"""
from __future__ import annotations

import heapq
import itertools
import os
import socket
import struct
import threading
import time
import warnings
from pathlib import Path
from urllib.parse import urlparse

from ...core.errors import ConfigError
from .radio import (CONNECT_BASE_S, CONNECT_PER_DRONE_S, HL_COMMANDS, HL_ERRNO, Backend,  # noqa: F401
                    Broadcast, Clock, DroneLink, Final, Telemetry, Transient, arming_reply, broadcast_radio,
                    broadcast_together, emulated_broadcast_port, default_connect_timeout, hl_reply,
                    hl_start_trajectory, radio_of, start_spread_allowance, PROTOCOL_LATEST)

#: seconds a close waits for the link's incoming-packet thread (it polls its queue every second)
INCOMING_STOP_S = 2.0


def toc_cache_dir(override: str | os.PathLike | None = None) -> Path:
    """Where cflib keeps the tables of contents between runs: ``override``, else
    ``$DRAKE_MFC_TOC_CACHE``, else ``$XDG_CACHE_HOME/drake-mfc/toc`` (default
    ``~/.cache/drake-mfc/toc``). Created if missing."""
    if override is not None:
        p = Path(override)
    elif os.environ.get("DRAKE_MFC_TOC_CACHE"):
        p = Path(os.environ["DRAKE_MFC_TOC_CACHE"])
    else:
        p = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "drake-mfc" / "toc"
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError("--toc-cache", str(p), f"a folder that can be created and written ({e})") from None
    if not os.access(p, os.W_OK):
        raise ConfigError("--toc-cache", str(p), "a writable folder")
    return p


class _Pending:
    """A resend waiting in :class:`_Resends`: what cflib's ``Timer`` gave ``_answer_patterns``."""

    __slots__ = ("fn", "cancelled")

    def __init__(self, fn):
        self.fn, self.cancelled = fn, False

    def cancel(self) -> None:
        self.cancelled = True


class _Resends:
    """Every link's resend timers on one thread. cflib starts a ``threading.Timer``
    (a new thread) for every packet that expects a reply and cancels it when the
    reply comes: about 200 us of CPU and 500 us of wall time a round trip measured
    here, in every link's send path, and a thread per packet in flight (100 links
    uploading: thousands). Here a packet's resend is a heap entry, cancelled the
    same way; the thread wakes only when a resend is due. A resend that blocks
    (a link's lock held elsewhere) holds up only itself: after ``STUCK_S`` the
    next timer starts a fresh thread, and the stuck one ends when it returns."""

    STUCK_S = 1.0

    def __init__(self):
        self._heap: list = []
        self._cv = threading.Condition()
        self._seq = itertools.count()
        self._thread: threading.Thread | None = None
        self._gen = 0
        self._busy_since: float | None = None

    def call_later(self, delay: float, fn) -> _Pending:
        p = _Pending(fn)
        now = time.monotonic()
        due = now + delay
        with self._cv:
            first = not self._heap or due < self._heap[0][0]
            heapq.heappush(self._heap, (due, next(self._seq), p))
            stuck = self._busy_since is not None and now - self._busy_since > self.STUCK_S
            if self._thread is None or not self._thread.is_alive() or stuck:
                self._gen += 1
                self._busy_since = None
                self._thread = threading.Thread(target=self._run, args=(self._gen,), name="cflib-resends",
                                                daemon=True)
                self._thread.start()
            elif first:
                self._cv.notify()
        return p

    def _run(self, gen: int) -> None:
        while True:
            with self._cv:
                while True:
                    if gen != self._gen:
                        return                      # replaced while a resend of this thread was stuck
                    now = time.monotonic()
                    if self._heap and self._heap[0][0] <= now:
                        p = heapq.heappop(self._heap)[2]
                        if not p.cancelled:
                            self._busy_since = now
                            break
                        continue
                    self._cv.wait(self._heap[0][0] - now if self._heap else None)
            try:
                p.fn()
            except Exception:           # a resend on a link that closed meanwhile: cflib's Timer ignores it too
                pass
            with self._cv:
                if gen == self._gen:
                    self._busy_since = None


RESENDS = _Resends()
_LAB_CRAZYFLIE = None


def lab_crazyflie():
    """cflib's ``Crazyflie`` with its resend timers on :data:`RESENDS` instead of a
    ``threading.Timer`` a packet; the same packets, patterns and timeouts
    (``Crazyflie.send_packet`` of cflib 0.1.34, whose attributes it checks; the
    stock class where they differ)."""
    global _LAB_CRAZYFLIE
    if _LAB_CRAZYFLIE is not None:
        return _LAB_CRAZYFLIE
    from cflib.crazyflie import Crazyflie

    class LabCrazyflie(Crazyflie):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            if not (hasattr(self, "_answer_patterns") and hasattr(self, "_send_lock")):
                self.send_packet = super().send_packet           # another cflib: its own timers

        def send_packet(self, pk, expected_reply=(), resend=False, timeout=0.2):
            if not pk.is_data_size_valid():
                raise Exception("Data part of packet is too large")
            with self._send_lock:
                link = self.link
                if link is None:
                    return
                if len(expected_reply) > 0 and not resend and link.needs_resending:
                    pattern = (pk.header,) + tuple(expected_reply)
                    self._answer_patterns[pattern] = RESENDS.call_later(
                        timeout, lambda: self._no_answer_do_retry(pk, pattern))
                elif resend:
                    pattern = expected_reply
                    if self._answer_patterns.get(pattern):
                        self._answer_patterns[pattern] = RESENDS.call_later(
                            timeout, lambda: self._no_answer_do_retry(pk, pattern))
                link.send_packet(pk)
                self.packet_sent.call(pk)

    _LAB_CRAZYFLIE = LabCrazyflie
    return LabCrazyflie


def init_cflib() -> None:
    import cflib.crtp

    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()
    # firmware before CRTP protocol 12 (SITL builds, older releases) arms over the platform port: cflib
    # warns at every request with its own text and source line; set-up names it once, in this tool's words
    warnings.filterwarnings("ignore", message="The supervisor subsystem requires CRTP protocol version 12")


class Link(DroneLink):
    """One connected Crazyflie over cflib, with bounded waits.

    cflib, once it has a drone's parameter table of contents, asks for the value
    of every parameter (about 420 round trips, each with a resend timer thread
    of its own) and lets ``set_value`` write only after all have come back. A
    flight reads no value it does not ask for (:meth:`get_param` asks), so by
    default (``read_all_params=False``) the link skips those reads and counts
    the drone connected once the tables of contents and memories are in (as
    Crazyswarm2's C++ backend can skip its parameters, ``enable_parameters``);
    every write is still confirmed by the drone's echo. Where this cflib lacks the hooks it
    relies on, it connects the stock way."""

    def __init__(self, uri: str, cache_dir: str | os.PathLike, connect_timeout: float,
                 read_all_params: bool = False):
        from cflib.crtp.crtpstack import CRTPPort

        self.uri = uri
        self.clock = Clock()
        self.cf = lab_crazyflie()(rw_cache=str(cache_dir))
        stats = getattr(self.cf, "link_statistics", None)
        if stats is not None:
            # cflib (0.1.28+) pings every link 10 times a second to measure its latency, in a thread a
            # link: 150 of a radio's ~1,000 round trips for 15 drones, and 100 links' pings took 44% of a
            # core of the lab's interpreter on their own (benchmarks/lab_scale.py). Nothing here reads it.
            stats.start = lambda: None
        self.lost = threading.Event()
        self.lost_why = ""
        self.hl_errors: list[str] = []
        self.hl_replies: list[tuple[str, int]] = []
        self.arm_reply: tuple[bool, bool] | None = None
        self._arm_event = threading.Event()
        self.telemetry: dict[str, Telemetry] = {}
        connected, failed = threading.Event(), threading.Event()
        param = self.cf.param
        lazy = not read_all_params and isinstance(getattr(param, "_initialized", None), threading.Event)
        if lazy:
            def tocs_in(_u):
                param._initialized.set()                 # set_value may write: the TOC is all it needs
                connected.set()

            param.request_update_of_all_params = lambda: None      # no value is read unless asked for
            self.cf.connected.add_callback(tocs_in)
        else:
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
        self.cf.add_port_callback(CRTPPort.SETPOINT_HL, self._on_hl)
        self.cf.add_port_callback(CRTPPort.SUPERVISOR, self._on_supervisor)
        self.cf.open_link(uri)
        if self.cf.link is not None and uri.startswith("udp://"):
            self.cf.link.needs_resending = True
        t_end = time.monotonic() + connect_timeout
        while not connected.is_set():
            if failed.is_set():
                self.close()
                raise Transient(f"connection failed ({self.lost_why})")
            if time.monotonic() > t_end:
                self.close()
                raise Transient(f"no answer within {connect_timeout:g} s while connecting (downloading the "
                                "tables of contents; raise --connect-timeout for a large fleet on one radio)")
            connected.wait(0.02)

    # -- replies cflib does not read --------------------------------------------
    def _on_hl(self, pk) -> None:
        reply = hl_reply(bytes(pk.data))
        if reply is not None:
            self.hl_replies.append(reply[:2])
            if reply[2]:
                self.hl_errors.append(reply[2])

    def _on_supervisor(self, pk) -> None:
        reply = arming_reply(bytes(pk.data)) if pk.channel == 1 else None
        if reply is not None:
            self.arm_reply = reply
            self._arm_event.set()

    def request_arming(self, arm: bool, timeout: float) -> tuple[bool, bool] | None:
        """Send the supervisor's arming request; ``(success, is_armed)`` or None without a reply."""
        self._arm_event.clear()
        self.arm_reply = None
        self.cf.supervisor.send_arming_request(arm)
        if self.cf.platform.get_protocol_version() < 12:
            return None                          # legacy firmware answers on the platform port
        self._arm_event.wait(timeout)
        return self.arm_reply

    # -- parameters -------------------------------------------------------------
    def has_param(self, name: str) -> bool:
        return self.cf.param.toc.get_element_by_complete_name(name) is not None

    def has_log(self, name: str) -> bool:
        return self.cf.log.toc.get_element_by_complete_name(name) is not None

    @property
    def protocol_version(self) -> int:
        return int(self.cf.platform.get_protocol_version())

    def param_type(self, name: str) -> str:
        return self.cf.param.toc.get_element_by_complete_name(name).ctype

    def param_read_only(self, name: str) -> bool:
        return self.cf.param.toc.get_element_by_complete_name(name).access == 1

    def set_param(self, name: str, value: float, timeout: float) -> float:
        """Write a parameter and wait for the drone's confirmation; returns the value it confirms."""
        return self._param_reply(name, lambda: self.cf.param.set_value(name, value), timeout, f"setting {name}")

    def get_param(self, name: str, timeout: float) -> float:
        """Ask the drone for the value (cflib's update request) and wait for its reply."""
        return self._param_reply(name, lambda: self.cf.param.request_param_update(name), timeout, f"reading {name}")

    def _param_reply(self, name: str, send, timeout: float, what: str) -> float:
        """``send()``, then the value the drone answers for ``name`` (cflib's update callback)."""
        group, _, short = name.partition(".")
        got: dict = {}
        ev = threading.Event()

        def cb(_n, v):
            got["v"] = v
            ev.set()

        self.cf.param.add_update_callback(group=group, name=short, cb=cb)
        try:
            send()
            self.wait(ev, timeout, what)
        finally:
            try:
                self.cf.param.remove_update_callback(group=group, name=short, cb=cb)
            except Exception:
                pass
        return float(got["v"])

    def start_log(self, key: str, variables: list[str], rate_hz: float, timeout: float) -> Telemetry:
        """Start a log block of ``variables`` at ``rate_hz``; waits for its first sample."""
        from cflib.crazyflie.log import LogConfig

        missing = [v for v in variables if self.cf.log.toc.get_element_by_complete_name(v) is None]
        if missing:
            raise Final(f"the firmware has no log variable {', '.join(missing)}")
        period = max(10, int(round(1000.0 / rate_hz / 10.0)) * 10)
        conf = LogConfig(name=key, period_in_ms=period)
        for v in variables:
            conf.add_variable(v, self.cf.log.toc.get_element_by_complete_name(v).ctype)
        tel = Telemetry(variables, self.clock)
        conf.data_received_cb.add_callback(tel.on_data)
        conf.error_cb.add_callback(lambda _c, msg: setattr(tel, "error", str(msg)))
        self.cf.log.add_config(conf)
        conf.start()
        self.telemetry[key] = tel
        t_end = time.monotonic() + timeout
        while tel.count == 0:
            if tel.error:
                raise Final(f"the drone refused the log block {key} ({tel.error})")
            if self.lost.is_set():
                raise Transient(f"link lost while starting the {key} log ({self.lost_why})")
            if time.monotonic() > t_end:
                raise Transient(f"no {key} log data within {timeout:g} s")
            time.sleep(0.01)
        return tel

    # -- trajectory memory ------------------------------------------------------------
    def _trajectory_memory(self):
        from cflib.crazyflie.mem import MemoryElement

        mems = self.cf.mem.get_mems(MemoryElement.TYPE_TRAJ)
        if not mems:
            raise Final("the drone reports no trajectory memory")
        return mems[0]

    def trajectory_memory_size(self) -> int:
        return self._trajectory_memory().size

    def write_trajectory(self, image: bytes, poly, fmt: str, timeout: float) -> None:
        """With cflib's own trajectory elements (Poly4D pieces, or the compressed
        format's start and segments), checked to pack to exactly ``image``."""
        from ..planning.compressed import cflib_elements

        mem = self._trajectory_memory()
        mem.trajectory = _poly4d(poly) if fmt == "poly4d" else cflib_elements(image)
        if b"".join(p.pack() for p in mem.trajectory) != image:
            raise Final(f"internal error: cflib's {fmt} packing differs from the plan's bytes")
        done, failed = threading.Event(), threading.Event()
        mem.write_data(lambda _m, _a: done.set(), lambda _m, _a: (failed.set(), done.set()))
        self.wait(done, timeout, f"writing {len(image)} bytes")
        if failed.is_set():
            raise Final(f"the drone refused the write of {len(image)} bytes (memory error)")

    def read_trajectory(self, n_bytes: int, timeout: float) -> bytes:
        cf, mem = self.cf, self._trajectory_memory()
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
            if not cf.mem.read(mem, 0, n_bytes):
                raise Transient("a read of the trajectory memory was already pending")
            self.wait(rd, timeout, f"reading back {n_bytes} bytes")
        finally:
            cf.mem.mem_read_cb.remove_callback(on_read)
            cf.mem.mem_read_failed_cb.remove_callback(on_read_fail)
        if rfail.is_set():
            raise Final("the drone refused the read-back of the trajectory memory")
        return got.get("data", b"")

    # -- high-level commander, supervisor, localization ----------------------------------
    def define_trajectory(self, trajectory_id: int, n_pieces: int, compressed: bool) -> None:
        from cflib.crazyflie.high_level_commander import HighLevelCommander

        kind = (HighLevelCommander.TRAJECTORY_TYPE_POLY4D_COMPRESSED if compressed
                else HighLevelCommander.TRAJECTORY_TYPE_POLY4D)
        self.cf.high_level_commander.define_trajectory(trajectory_id, 0, n_pieces, type=kind)

    def takeoff(self, height_m: float, duration_s: float) -> None:
        self.cf.high_level_commander.takeoff(height_m, duration_s)

    def land(self, height_m: float, duration_s: float) -> None:
        self.cf.high_level_commander.land(height_m, duration_s)

    def stop(self) -> None:
        self.cf.high_level_commander.stop()

    def start_trajectory(self, trajectory_id: int) -> None:
        self.cf.high_level_commander.start_trajectory(trajectory_id, 1.0, relative_position=False)

    def go_to(self, position, duration_s: float, linear: bool = False) -> None:
        x, y, z = (float(v) for v in position)
        self.cf.high_level_commander.go_to(x, y, z, 0.0, float(duration_s), linear=bool(linear))

    def send_extpose(self, position, quaternion) -> None:
        self.cf.extpos.send_extpose(*position, *quaternion)

    def send_extpos(self, position) -> None:
        self.cf.extpos.send_extpos(*position[:3])

    def close(self) -> None:
        """Stop the link's incoming-packet thread first, then close: cflib's
        memory module sends a write's next chunk from that thread while holding
        its write lock, and a send on a socket closed under it raises into the
        link-error callback, which takes the same lock: that thread and this
        close then wait forever (seen under load at 100 drones, a retry closing
        a link mid-upload). With the thread stopped no callback runs during the
        close."""
        incoming = getattr(self.cf, "incoming", None)
        if incoming is not None and incoming is not threading.current_thread() and incoming.is_alive():
            incoming.stop()
            incoming.join(INCOMING_STOP_S)
        try:
            self.cf.close_link()
        except Exception:       # closing a half-open link must never raise
            pass


def _poly4d(poly):
    """cflib's Poly4D elements of a :class:`~drake_mfc.flight.planning.poly.PiecewisePoly`."""
    from cflib.crazyflie.mem import Poly4D

    out = []
    for k in range(poly.n_pieces):
        c = poly.coeffs[k]
        out.append(Poly4D(float(poly.durations[k]), *(Poly4D.Poly([float(v) for v in c[a]]) for a in range(4))))
    return out


class Broadcaster(Broadcast):
    """One packet to every drone on a Crazyradio channel at once: the nRF firmware
    also listens on the broadcast address ``0xFFE7E7E7E7`` without acknowledging,
    so the packet is sent ``repeats`` times (Crazyswarm2's ``broadcasts``
    settings), as Crazyswarm2 does. Only for fleets whose links share one dongle,
    channel and data rate (:func:`radio_of`)."""

    ADDRESS = (0xFF, 0xE7, 0xE7, 0xE7, 0xE7)

    def __init__(self, uri: str, repeats: int, delay_ms: float, opener=None):
        key = radio_of(uri)
        if key[0] != "radio":
            raise ConfigError("uri", uri, "a radio:// URI (broadcasts go over a Crazyradio)")
        self.devid = int(key[1])
        self.channel = int(key[2])
        self.datarate = {"250K": 0, "1M": 1, "2M": 2}.get(key[3].upper(), 2)
        self.repeats, self.delay = int(repeats), float(delay_ms) / 1000.0
        if opener is None:
            from cflib.crtp.radiodriver import RadioManager
            opener = RadioManager.open
        self._radio = opener(self.devid)
        self._radio.set_channel(self.channel)
        self._radio.set_data_rate(self.datarate)
        self._radio.set_address(self.ADDRESS)

    def send_hl(self, payload: bytes) -> float:
        """Send a high-level commander packet (port 8, channel 0); returns the
        spread (s) between the first and the last repeat."""
        header = (8 << 4) | 0x0C
        t0 = time.monotonic()
        for k in range(self.repeats):
            self._radio.send_packet([header] + list(payload))
            if self.delay and k + 1 < self.repeats:
                time.sleep(self.delay)
        return time.monotonic() - t0

    def start_trajectory(self, trajectory_id: int, group_mask: int, protocol: int = PROTOCOL_LATEST) -> float:
        return self.send_hl(hl_start_trajectory(trajectory_id, group_mask, protocol))

    def send_copy(self, payload: bytes, port: int = 8, channel: int = 0) -> None:
        self._radio.send_packet([(port << 4) | 0x0C | (channel & 0x03)] + list(payload))

    def close(self) -> None:
        try:
            self._radio.close()
        except Exception:
            pass


class UdpBroadcaster(Broadcast):
    """The emulator's broadcast (``upload --emulate``): every copy a datagram to the
    emulated radio's broadcast address (the port below ``uri``'s, the radio's lowest:
    :func:`.radio.broadcast_uri`), which hands it to every drone of that radio
    without a reply."""

    def __init__(self, uri: str, repeats: int, delay_ms: float):
        key = radio_of(uri)
        if key[0] != "udp":
            raise ConfigError("uri", uri, "a udp:// URI of the emulator")
        self.addr = (key[1], emulated_broadcast_port(urlparse(uri).port))
        self.repeats, self.delay = int(repeats), float(delay_ms)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send_copy(self, payload: bytes, port: int = 8, channel: int = 0) -> None:
        self._sock.sendto(bytes([(port << 4) | 0x0C | (channel & 0x03)]) + bytes(payload), self.addr)

    def start_trajectory(self, trajectory_id: int, group_mask: int, protocol: int = PROTOCOL_LATEST) -> float:
        t0, t1 = broadcast_together([self], hl_start_trajectory(trajectory_id, group_mask, protocol), self.repeats,
                                    self.delay, Clock())
        return t1 - t0

    def close(self) -> None:
        self._sock.close()


class CflibBackend(Backend):
    """Stock cflib: Crazyradio links (``radio://``), the emulator and SITL
    (``udp://``), broadcasts on a Crazyradio channel; real time.
    ``read_all_params``: connect as cflib does by default, reading every
    parameter's value first (:class:`Link`)."""

    def __init__(self, read_all_params: bool = False, udp_broadcasts: bool = False):
        self.read_all_params = read_all_params
        self.udp_broadcasts = udp_broadcasts

    def prepare(self) -> None:
        init_cflib()

    def connect(self, uri: str, cache_dir, connect_timeout: float) -> Link:
        return Link(uri, cache_dir, connect_timeout, self.read_all_params)

    def broadcaster(self, uri: str, repeats: int, delay_ms: float) -> Broadcast:
        if self.udp_broadcasts and radio_of(uri)[0] == "udp":
            return UdpBroadcaster(uri, repeats, delay_ms)
        return Broadcaster(uri, repeats, delay_ms)

