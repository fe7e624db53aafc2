"""The radio link to one Crazyflie: connect (bounded, with a TOC cache that lasts),
telemetry log blocks, the supervisor's replies and the high-level commander's
replies (which cflib does not read).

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

import os
import struct
import threading
import time
from collections import deque
from pathlib import Path
from urllib.parse import urlparse

from ...errors import ConfigError

#: seconds a connect may take: a base plus this much per drone sharing its radio (see
#: :func:`default_connect_timeout`)
CONNECT_BASE_S, CONNECT_PER_DRONE_S = 10.0, 8.0
HL_ERRNO = {2: "ENOENT", 5: "EIO", 7: "E2BIG", 8: "ENOEXEC (not allowed: e.g. a compressed trajectory "
            "with time scale != 1)", 12: "ENOMEM", 16: "EBUSY (the supervisor blocks flight: not armed, "
            "tumbled or locked)", 22: "EINVAL"}
HL_COMMANDS = {0: "set_group_mask", 1: "takeoff", 2: "land", 3: "stop", 4: "go_to", 5: "start_trajectory",
               6: "define_trajectory", 7: "takeoff", 8: "land", 9: "takeoff_with_velocity",
               10: "land_with_velocity", 11: "spiral", 12: "go_to", 13: "start_trajectory"}


class Transient(Exception):
    """A failure worth another attempt (timeout, lost link)."""


class Final(Exception):
    """A failure no retry can fix."""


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


def radio_of(uri: str) -> tuple:
    """Which links share a transport: ``radio://N/CH/RATE/...`` by dongle, channel
    and data rate (one Crazyradio serves them in turn); every ``udp://`` link to
    one host as one (the emulator models one radio); anything else on its own."""
    u = urlparse(uri)
    if u.scheme == "radio":
        parts = (u.netloc + u.path).split("/")
        return ("radio", parts[0], parts[1] if len(parts) > 1 else "", parts[2] if len(parts) > 2 else "")
    if u.scheme == "udp":
        return ("udp", u.hostname)
    return (u.scheme, uri)


def default_connect_timeout(uris: list[str]) -> float:
    """A bound on one drone's connect that fits a fleet on one radio: a cold connect
    is about 1,540 round trips (two tables of contents and every parameter's value),
    about 1.5 s a drone at 1,000 round trips a second; drones on one radio wait
    for each other, so the bound grows with the most drones sharing one:
    ``10 s + 8 s x that count`` (about 5x the cold time measured on the emulated
    radio, ``benchmarks/flight_start.py``)."""
    groups: dict[tuple, int] = {}
    for u in uris:
        groups[radio_of(u)] = groups.get(radio_of(u), 0) + 1
    return CONNECT_BASE_S + CONNECT_PER_DRONE_S * max(groups.values(), default=1)


def init_cflib() -> None:
    import cflib.crtp

    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()


class Telemetry:
    """A cflib log block's samples: the latest with its arrival time, and (while
    ``recording``) every sample as ``(monotonic time, {variable: value})``."""

    def __init__(self, names: list[str]):
        self.names = list(names)
        self.lock = threading.Lock()
        self.latest: dict[str, float] = {}
        self.t_latest = 0.0
        self.count = 0
        self.history: list[tuple[float, dict]] = []
        self.recording = False
        self.window: deque = deque(maxlen=10)
        self.error = ""

    def on_data(self, _ts, data, _conf) -> None:
        now = time.monotonic()
        with self.lock:
            self.latest = dict(data)
            self.t_latest = now
            self.count += 1
            self.window.append(dict(data))
            if self.recording:
                self.history.append((now, dict(data)))

    def age(self) -> float:
        with self.lock:
            return time.monotonic() - self.t_latest if self.count else float("inf")

    def get(self) -> dict[str, float]:
        with self.lock:
            return dict(self.latest)


class Link:
    """One connected Crazyflie with bounded waits."""

    def __init__(self, uri: str, cache_dir: str | os.PathLike, connect_timeout: float):
        from cflib.crazyflie import Crazyflie
        from cflib.crtp.crtpstack import CRTPPort

        self.uri = uri
        self.cf = Crazyflie(rw_cache=str(cache_dir))
        self.lost = threading.Event()
        self.lost_why = ""
        self.hl_errors: list[str] = []
        self.hl_replies: list[tuple[str, int]] = []
        self.arm_reply: tuple[bool, bool] | None = None
        self._arm_event = threading.Event()
        self.telemetry: dict[str, Telemetry] = {}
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
        d = bytes(pk.data)
        if len(d) == 4:                       # the firmware's reply: command, data[1], data[2], errno
            cmd, err = d[0], d[3]
            self.hl_replies.append((HL_COMMANDS.get(cmd, str(cmd)), err))
            if err:
                self.hl_errors.append(f"{HL_COMMANDS.get(cmd, f'command {cmd}')} refused: "
                                      f"{HL_ERRNO.get(err, f'errno {err}')}")

    def _on_supervisor(self, pk) -> None:
        d = bytes(pk.data)
        if pk.channel == 1 and len(d) >= 3 and d[0] == 0x81:
            self.arm_reply = (bool(d[1]), bool(d[2]))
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

    # -- waits ----------------------------------------------------------------
    def wait(self, ev: threading.Event, timeout: float, what: str) -> None:
        t_end = time.monotonic() + timeout
        while not ev.wait(0.02):
            if self.lost.is_set():
                raise Transient(f"link lost while {what} ({self.lost_why})")
            if time.monotonic() > t_end:
                raise Transient(f"no answer within {timeout:g} s while {what}")

    def has_param(self, name: str) -> bool:
        return self.cf.param.toc.get_element_by_complete_name(name) is not None

    def param_type(self, name: str) -> str:
        return self.cf.param.toc.get_element_by_complete_name(name).ctype

    def set_param(self, name: str, value: float, timeout: float) -> float:
        """Write a parameter and wait for the drone's confirmation; returns the value it confirms."""
        group, _, short = name.partition(".")
        got: dict = {}
        ev = threading.Event()

        def cb(_n, v):
            got["v"] = v
            ev.set()

        self.cf.param.add_update_callback(group=group, name=short, cb=cb)
        try:
            self.cf.param.set_value(name, value)
            self.wait(ev, timeout, f"setting {name}")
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
        tel = Telemetry(variables)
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

    def close(self) -> None:
        try:
            self.cf.close_link()
        except Exception:       # closing a half-open link must never raise
            pass


class Broadcaster:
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

    def start_trajectory(self, trajectory_id: int, group_mask: int) -> float:
        # COMMAND_START_TRAJECTORY_2: group mask, relative position, relative yaw, reversed, id, time scale
        return self.send_hl(struct.pack("<BBBBBBf", 13, group_mask, 0, 0, 0, trajectory_id, 1.0))

    def close(self) -> None:
        try:
            self._radio.close()
        except Exception:
            pass


def broadcast_radio(fleet, names: list[str]) -> str | None:
    """The URI whose radio every drone shares (one dongle, channel and data rate), or None."""
    keys = {radio_of(fleet.robot(n).uri) for n in names}
    if len(keys) == 1 and next(iter(keys))[0] == "radio":
        return fleet.robot(names[0]).uri
    return None


def start_spread_allowance(fleet, names: list[str], arena) -> tuple[float, str]:
    """How far apart in time (s) the drones may start their trajectories, and why:
    a drone that misses the first copy of the start broadcast takes a repeat
    (``(num_repeats - 1) * delay_between_repeats_ms``); without a shared radio the
    upload holds the packets' spread to ``flight.max_start_spread``."""
    if broadcast_radio(fleet, names) is not None:
        b = fleet.broadcasts
        s = (b.num_repeats - 1) * b.delay_between_repeats_ms / 1000.0
        return s, (f"one start broadcast, {b.num_repeats} repeats {b.delay_between_repeats_ms:g} ms apart")
    return arena.flight_max_start_spread, "one start packet per link, spread held to flight.max_start_spread"
