"""The radio seam: how the lab code talks to drones, whatever carries the packets.

Set-up, pre-flight, upload and flight (:mod:`.setup`, :mod:`.preflight`,
:mod:`.upload`, :mod:`.fly`) speak only to the interfaces here, as
Crazyswarm2's scripts speak to one ``Crazyflie`` class whatever its backend:

- :class:`DroneLink`: one connected drone: its parameters, log blocks
  (:class:`Telemetry`), trajectory memory, high-level commander, supervisor
  and localization, each wait bounded;
- :class:`Broadcast`: one packet to every drone on a radio channel;
- :class:`Backend`: what opens those (``connect``, ``broadcaster``) and its
  :class:`Clock` (real time here; a backend may bring a simulated one).

:class:`.link.CflibBackend` is the backend a lab uses (stock cflib: Crazyradio,
``udp://`` for the emulator and SITL). A second driver is a new Backend with
its DroneLink; nothing in the phases changes. Also here: which drones share a
radio (:func:`radio_of`), and what that means for connect bounds and the start.
"""
from __future__ import annotations

import math
import struct
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from urllib.parse import urlparse

#: the CRTP protocol version of today's firmware (crtp.h ``CRTP_PROTOCOL_VERSION``)
PROTOCOL_LATEST = 12
#: the high-level commands by number (crtp_commander_high_level.c)
HL_GO_TO, HL_START_TRAJECTORY, HL_GO_TO_2, HL_SPIRAL, HL_START_TRAJECTORY_2 = 4, 5, 12, 11, 13
#: the protocol version from which the firmware knows a high-level command (the others: every
#: version this tool flies); cflib's high_level_commander falls back on the same versions
HL_SINCE = {HL_GO_TO_2: 8, HL_SPIRAL: 8, HL_START_TRAJECTORY_2: 10}

#: the drone-clock fit of :class:`Telemetry`: the least delayed sample per bucket of this many
#: drone seconds, the last this many buckets (a minute), fitted once they span this many seconds
CLOCK_BUCKET_S, CLOCK_BUCKETS, CLOCK_FIT_SPAN_S = 0.5, 120, 3.0
#: a drone whose clock runs further than this from the host's (as a fraction) is named
CLOCK_RATE_NOTE = 0.01

#: seconds a connect may take: a base plus this much per drone sharing its radio (see
#: :func:`default_connect_timeout`)
CONNECT_BASE_S, CONNECT_PER_DRONE_S = 10.0, 8.0


#: the high-level commander's error numbers and command names, as its 4-byte replies carry them
HL_ERRNO = {2: "ENOENT", 5: "EIO", 7: "E2BIG", 8: "ENOEXEC (not allowed: e.g. a compressed trajectory "
            "with time scale != 1)", 12: "ENOMEM", 16: "EBUSY (the supervisor blocks flight: not armed, "
            "tumbled or locked)", 22: "EINVAL"}
HL_COMMANDS = {0: "set_group_mask", 1: "takeoff", 2: "land", 3: "stop", 4: "go_to", 5: "start_trajectory",
               6: "define_trajectory", 7: "takeoff", 8: "land", 9: "takeoff_with_velocity",
               10: "land_with_velocity", 11: "spiral", 12: "go_to", 13: "start_trajectory"}


def hl_reply(d: bytes) -> tuple[str, int, str | None] | None:
    """The firmware's high-level commander reply ``[command, data[1], data[2], errno]``
    as (command name, errno, error message or None); None for anything else."""
    if len(d) != 4:
        return None
    cmd, err = d[0], d[3]
    msg = f"{HL_COMMANDS.get(cmd, f'command {cmd}')} refused: {HL_ERRNO.get(err, f'errno {err}')}" if err else None
    return HL_COMMANDS.get(cmd, str(cmd)), err, msg


def arming_reply(d: bytes) -> tuple[bool, bool] | None:
    """The supervisor's answer to an arming request (channel 1, ``0x81``): (success, is_armed)."""
    if len(d) >= 3 and d[0] == 0x81:
        return bool(d[1]), bool(d[2])
    return None


class Transient(Exception):
    """A failure worth another attempt (timeout, lost link)."""


class Final(Exception):
    """A failure no retry can fix."""


class Clock:
    """Time as the lab code reads and waits on it (real time: ``time``)."""

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


#: the firmware's log timestamps: milliseconds since boot in 24 bits (log.c), wrapping every 4.66 h
STAMP_WRAP_MS = 1 << 24


class Telemetry:
    """A log block's samples, timed by the drone's own clock: the firmware stamps
    every log packet with its milliseconds since boot, so a sample that the host
    read late (a stalled or loaded host) keeps the time it was measured at.

    The drone's clock maps onto the host's as ``host = stamp + offset + skew * stamp``:
    a line under the least-delayed samples (radio latency only). Per :data:`CLOCK_BUCKET_S`
    of drone time the least delayed sample is kept (the last :data:`CLOCK_BUCKETS`); once
    they span :data:`CLOCK_FIT_SPAN_S` the skew is their least-squares slope and the line is
    lowered onto the lowest of them; before, the skew is 0 and the offset the smallest
    ``arrival - stamp`` seen. ``rate`` is the drone's clock rate against the host's
    (``1 / (1 + skew)``: 0.9 for a clock that runs 10 % slow), so a clock that runs slow or
    fast (a starved simulated firmware) still times its samples right. ``t_latest`` is
    the latest sample's measurement time on the host's clock (a sample without a stamp:
    its arrival), ``t_arrival`` when it arrived.
    While ``recording`` every sample is kept as ``(arrival, drone seconds or None,
    {variable: value})``; :meth:`timed_history` gives them on the host's clock."""

    def __init__(self, names: list[str], clock: Clock | None = None):
        self.names = list(names)
        self.clock = clock or Clock()
        self.lock = threading.Lock()
        self.latest: dict[str, float] = {}
        self.t_latest = 0.0
        self.t_arrival = 0.0
        self.offset: float | None = None
        self.count = 0
        self.history: list[tuple[float, float | None, dict]] = []
        self.recording = False
        self.window: deque = deque(maxlen=10)
        self.error = ""
        self._last_ms: int | None = None
        self._wrap_ms = 0
        self.skew = 0.0
        #: per bucket of drone time: (drone seconds, the least arrival - stamp in it)
        self._buckets: deque = deque(maxlen=CLOCK_BUCKETS)

    @property
    def rate(self) -> float:
        """Drone clock seconds per host second (1.0 until the fit has enough span)."""
        return 1.0 / (1.0 + self.skew)

    def _fit_clock(self, drone: float, off: float) -> None:
        """Keep the bucket's least delayed sample; when a bucket closes, refit the line under
        them (twice a second: cheap at 100 drones' 100 Hz); a sample below the line lowers it."""
        key = int(drone // CLOCK_BUCKET_S)
        b = self._buckets
        if b and b[-1][0] == key:
            if off < b[-1][2]:
                b[-1] = (key, drone, off)
        else:
            if len(b) >= 3 and b[-1][1] - b[0][1] >= CLOCK_FIT_SPAN_S:
                n = len(b)
                dm = sum(x[1] for x in b) / n
                om = sum(x[2] for x in b) / n
                sxx = sum((x[1] - dm) ** 2 for x in b)
                if sxx > 0:
                    self.skew = sum((x[1] - dm) * (x[2] - om) for x in b) / sxx
                    self.offset = min(x[2] - self.skew * x[1] for x in b)
            b.append((key, drone, off))
        low = off - self.skew * drone
        if self.offset is None or low < self.offset:
            self.offset = low

    def _drone_seconds(self, ts) -> float | None:
        if ts is None:
            return None
        ms = int(ts)
        if self._last_ms is not None and ms < self._last_ms - STAMP_WRAP_MS // 2:
            self._wrap_ms += STAMP_WRAP_MS                      # the 24-bit stamp wrapped
        self._last_ms = ms
        return (ms + self._wrap_ms) / 1000.0

    def on_data(self, ts, data, _conf) -> None:
        """cflib's log callback: ``ts`` the firmware's stamp (ms), ``data`` the values."""
        now = self.clock.monotonic()
        with self.lock:
            drone = self._drone_seconds(ts)
            if drone is not None:
                self._fit_clock(drone, now - drone)
            self.latest = dict(data)
            self.t_latest = now if drone is None else drone + self.offset + self.skew * drone
            self.t_arrival = now
            self.count += 1
            self.window.append(dict(data))
            if self.recording:
                self.history.append((now, drone, dict(data)))

    def age(self) -> float:
        """Seconds since the latest sample was measured (host clock; inf before any)."""
        with self.lock:
            return self.clock.monotonic() - self.t_latest if self.count else float("inf")

    def get(self) -> dict[str, float]:
        with self.lock:
            return dict(self.latest)

    def to_host(self, drone: float | None, arrival: float) -> float:
        """A sample's measurement time on the host's clock (its arrival where it has no stamp)."""
        return arrival if drone is None or self.offset is None else drone + self.offset + self.skew * drone

    def timed_history(self, since: int = 0) -> list[tuple[float, dict]]:
        """The recorded samples from index ``since`` as ``(host time measured, values)``."""
        with self.lock:
            return [(self.to_host(d, a), s) for a, d, s in self.history[since:]]


class DroneLink(ABC):
    """One connected drone. Every wait is bounded; a lost link sets ``lost``
    (with ``lost_why``); the high-level commander's error replies collect in
    ``hl_errors``; started log blocks are in ``telemetry`` by key."""

    uri: str
    clock: Clock
    lost: threading.Event
    lost_why: str
    hl_errors: list[str]
    telemetry: dict[str, Telemetry]

    def wait(self, ev: threading.Event, timeout: float, what: str) -> None:
        """Until ``ev`` is set; :class:`Transient` on a lost link or after ``timeout``."""
        t_end = self.clock.monotonic() + timeout
        while not ev.wait(0.02):
            if self.lost.is_set():
                raise Transient(f"link lost while {what} ({self.lost_why})")
            if self.clock.monotonic() > t_end:
                raise Transient(f"no answer within {timeout:g} s while {what}")

    @property
    def protocol_version(self) -> int:
        """The CRTP protocol version the drone's firmware reported at connect (the platform
        service's); the packets this tool packs itself take its form (:data:`HL_SINCE`).
        A backend that cannot ask says today's."""
        return PROTOCOL_LATEST

    # -- parameters ---------------------------------------------------------------
    @abstractmethod
    def has_param(self, name: str) -> bool: ...

    @abstractmethod
    def has_log(self, name: str) -> bool:
        """Whether the drone's log table of contents has the variable ``group.name``."""

    @abstractmethod
    def param_type(self, name: str) -> str:
        """The parameter's C type (``uint8_t``, ``float``, ...)."""

    @abstractmethod
    def param_read_only(self, name: str) -> bool: ...

    @abstractmethod
    def set_param(self, name: str, value: float, timeout: float) -> float:
        """Write and wait for the drone's confirmation; returns the value it confirms."""

    @abstractmethod
    def get_param(self, name: str, timeout: float) -> float:
        """Read the drone's value now (a request and its reply)."""

    # -- logging ------------------------------------------------------------------
    @abstractmethod
    def start_log(self, key: str, variables: list[str], rate_hz: float, timeout: float) -> Telemetry:
        """Start a log block; waits for its first sample (:class:`Final` for a
        variable the drone lacks or a block it refuses)."""

    # -- trajectory memory --------------------------------------------------------
    @abstractmethod
    def trajectory_memory_size(self) -> int:
        """Bytes of the trajectory memory (:class:`Final` if the drone has none)."""

    @abstractmethod
    def write_trajectory(self, image: bytes, poly, fmt: str, timeout: float) -> None:
        """Write ``image`` (the plan's bytes of ``poly`` in ``fmt``: poly4d or
        compressed) from address 0; :class:`Final` if the drone refuses it."""

    @abstractmethod
    def read_trajectory(self, n_bytes: int, timeout: float) -> bytes: ...

    # -- high-level commander -----------------------------------------------------
    @abstractmethod
    def define_trajectory(self, trajectory_id: int, n_pieces: int, compressed: bool) -> None: ...

    @abstractmethod
    def takeoff(self, height_m: float, duration_s: float) -> None: ...

    @abstractmethod
    def land(self, height_m: float, duration_s: float) -> None: ...

    @abstractmethod
    def stop(self) -> None: ...

    @abstractmethod
    def start_trajectory(self, trajectory_id: int) -> None:
        """Start the defined trajectory at absolute positions, time scale 1."""

    @abstractmethod
    def go_to(self, position, duration_s: float, linear: bool = False) -> None:
        """The high-level commander's ``go_to`` (COMMAND_GO_TO_2, absolute, yaw 0, every group): one
        7th-order piece from the current setpoint to ``position`` (m) over ``duration_s``
        (:mod:`..planner`): smooth (from the setpoint's motion, at rest at its end) or ``linear``
        (at constant velocity from the setpoint to ``position``; protocol 8 on)."""

    # -- supervisor and localization --------------------------------------------------
    @abstractmethod
    def request_arming(self, arm: bool, timeout: float) -> tuple[bool, bool] | None:
        """The supervisor's arming request; ``(success, is_armed)``, or None
        where the firmware does not answer (protocol < 12)."""

    @abstractmethod
    def send_extpose(self, position, quaternion) -> None:
        """A motion-capture pose (m; x, y, z, w)."""

    @abstractmethod
    def send_extpos(self, position) -> None:
        """A motion-capture position alone (m): a drone tracked without an orientation."""

    @abstractmethod
    def close(self) -> None:
        """Close the link; never raises."""


class Broadcast(ABC):
    """One packet to every drone listening on a radio channel, repeated."""

    @abstractmethod
    def start_trajectory(self, trajectory_id: int, group_mask: int, protocol: int = PROTOCOL_LATEST) -> float:
        """Start the trajectory on every drone of ``group_mask`` in the form ``protocol`` knows
        (:func:`hl_start_trajectory`: the lowest of the radio's drones); returns the spread (s)
        between the first and the last repeat."""

    @abstractmethod
    def send_copy(self, payload: bytes, port: int = 8, channel: int = 0) -> None:
        """One copy of a CRTP packet (default: the high-level commander's, port 8,
        channel 0) on the channel, no acknowledgement (:func:`broadcast_together`
        repeats it; packed motion-capture poses go once a frame)."""

    @abstractmethod
    def close(self) -> None: ...


def common_protocol(versions) -> int:
    """The protocol every drone of a group understands (a broadcast's), the lowest; today's
    where none is known."""
    known = [int(v) for v in versions if v is not None]
    return min(known) if known else PROTOCOL_LATEST


#: the high-level commander's broadcastable packets (crtp_commander_high_level.c; cflib's layout),
#: each in the form the drone's protocol version knows
def hl_start_trajectory(trajectory_id: int, group_mask: int, protocol: int = PROTOCOL_LATEST) -> bytes:
    """COMMAND_START_TRAJECTORY_2 (protocol 10 on): group mask, relative position, relative yaw,
    reversed, id, time scale; before 10 COMMAND_START_TRAJECTORY: the same without relative yaw."""
    if protocol < HL_SINCE[HL_START_TRAJECTORY_2]:
        return struct.pack("<BBBBBf", HL_START_TRAJECTORY, group_mask, 0, 0, trajectory_id, 1.0)
    return struct.pack("<BBBBBBf", HL_START_TRAJECTORY_2, group_mask, 0, 0, 0, trajectory_id, 1.0)


def hl_go_to(position, duration_s: float, group_mask: int = 0, relative: bool = False,
             protocol: int = PROTOCOL_LATEST, linear: bool = False) -> bytes:
    """COMMAND_GO_TO_2 (protocol 8 on): group mask, relative, linear (false: smooth; true: constant
    velocity from the current goal to ``position``), x y z (m), yaw 0, duration (cflib's layout);
    before 8 COMMAND_GO_TO: the same without linear (always smooth; a linear one is refused, as cflib
    refuses it)."""
    x, y, z = (float(v) for v in position)
    if protocol < HL_SINCE[HL_GO_TO_2]:
        if linear:
            raise ValueError(f"a linear go_to needs protocol {HL_SINCE[HL_GO_TO_2]} (GO_TO_2); this firmware "
                             f"speaks {protocol}")
        return struct.pack("<BBBfffff", HL_GO_TO, group_mask, int(relative), x, y, z, 0.0, float(duration_s))
    return struct.pack("<BBBBfffff", HL_GO_TO_2, group_mask, int(relative), int(bool(linear)), x, y, z, 0.0,
                       float(duration_s))


def hl_takeoff(height_m: float, duration_s: float, group_mask: int) -> bytes:
    """COMMAND_TAKEOFF_2: group mask, absolute height, yaw 0, use-current-yaw false, duration (cflib's default yaw)."""
    return struct.pack("<BBff?f", 7, group_mask, height_m, 0.0, False, duration_s)


#: the localization service (crtp_localization_service.c): port, its generic channel, EXT_POSE_PACKED
PORT_LOCALIZATION, LOC_GENERIC, EXT_POSE_PACKED = 6, 1, 9
#: extPosePackedItem: id (the address's last byte), x y z (int16 mm), compressed quaternion; 2 a packet
POSE_ITEM = struct.Struct("<BhhhI")
POSES_PER_PACKET = 2
#: the service's own channel for packed positions (EXT_POSITION_PACKED: no type byte) and its
#: extPositionPackedItem: id, x y z (int16 mm); 4 a packet
LOC_POSITION_PACKED = 2
POSITION_ITEM = struct.Struct("<Bhhh")
POSITIONS_PER_PACKET = 4
_SQRT1_2 = 0.70710678118654752440


def quatcompress(q) -> int:
    """The firmware's ``quatcompress`` (quatcompress.h) of a unit quaternion
    ``(x, y, z, w)``: the largest element's index, then the other three as sign
    bit + 9-bit magnitude over 1/sqrt(2), the largest made positive."""
    q = [float(v) for v in q]
    i_largest = 0
    for i in range(1, 4):
        if abs(q[i]) > abs(q[i_largest]):
            i_largest = i
    negate = q[i_largest] < 0
    comp = i_largest
    for i in range(4):
        if i != i_largest:
            negbit = int((q[i] < 0) ^ negate)
            mag = int(((1 << 9) - 1) * (abs(q[i]) / _SQRT1_2) + 0.5)
            comp = (comp << 10) | (negbit << 9) | mag
    return comp


def quatdecompress(comp: int) -> tuple[float, float, float, float]:
    """The firmware's ``quatdecompress``: ``(x, y, z, w)``."""
    mask = (1 << 9) - 1
    i_largest = comp >> 30
    q = [0.0] * 4
    sum_squares = 0.0
    for i in range(3, -1, -1):
        if i != i_largest:
            mag, negbit = comp & mask, (comp >> 9) & 1
            comp >>= 10
            q[i] = _SQRT1_2 * mag / mask * (-1.0 if negbit else 1.0)
            sum_squares += q[i] * q[i]
    q[i_largest] = math.sqrt(max(0.0, 1.0 - sum_squares))
    return tuple(q)


def radio_id(uri: str) -> int | None:
    """The id a drone answers to in packed localization packets: its radio
    address's last byte (crtp_localization_service.c ``my_id``). An emulated
    drone (``udp://HOST:PORT``) has no radio address; the emulator gives it one
    ending in its port's low byte, so that the drones of one emulated radio
    (consecutive ports) answer to ids of their own. None for any other link."""
    u = urlparse(uri)
    if u.scheme == "udp":
        return u.port & 0xFF if u.port is not None else None
    if u.scheme != "radio":
        return None
    parts = (u.netloc + u.path).strip("/").split("/")
    return int(parts[3], 16) & 0xFF if len(parts) > 3 else 0xE7


def shared_radio_ids(fleet, names: list[str]) -> dict[tuple, list[tuple[int, list[str]]]]:
    """``{radio: [(id, [drones]), ...]}``: drones of one radio that answer to the same
    packed-localization id (:func:`radio_id`), each of which would take the others'
    motion capture for its own; empty where there are none."""
    by: dict[tuple, dict[int, list[str]]] = {}
    for n in names:
        uri = fleet.robot(n).uri
        i = radio_id(uri)
        if i is not None:
            by.setdefault(radio_of(uri), {}).setdefault(i, []).append(n)
    return {k: [(i, ns) for i, ns in ids.items() if len(ns) > 1] for k, ids in by.items()
            if any(len(ns) > 1 for ns in ids.values())}


def _mm(position) -> tuple[int, int, int]:
    """A position (m) as the packed items' int16 millimetres, clamped to their range."""
    return tuple(max(-32768, min(32767, int(round(float(v) * 1000)))) for v in position[:3])


def pack_poses(items) -> list[bytes]:
    """Localization payloads (port 6, channel 1) of ``(id, position m, quaternion
    x y z w)`` items: ``EXT_POSE_PACKED`` then two items a packet, as
    Crazyswarm2 broadcasts motion capture to a radio's drones."""
    out = []
    for k in range(0, len(items), POSES_PER_PACKET):
        body = b"".join(POSE_ITEM.pack(int(i), *_mm(p), quatcompress(q)) for i, p, q in items[k:k + POSES_PER_PACKET])
        out.append(bytes([EXT_POSE_PACKED]) + body)
    return out


def pack_positions(items) -> list[bytes]:
    """Localization payloads (port 6, channel ``LOC_POSITION_PACKED``) of ``(id,
    position m)`` items: four a packet, no type byte (``extPositionPackedHandler``),
    as Crazyswarm2 sends the drones it tracks without an orientation (a single
    marker: the tracker's quaternion is NaN)."""
    return [b"".join(POSITION_ITEM.pack(int(i), *_mm(p)) for i, p in items[k:k + POSITIONS_PER_PACKET])
            for k in range(0, len(items), POSITIONS_PER_PACKET)]


#: the interpreter's switch interval while a broadcast's copies go out (s): long, so that no other thread
#: takes the GIL from the sender between its sends (each send hands it over for the system call only)
BROADCAST_SWITCH_S = 0.02
#: a broadcast on several radios ends with a copy that went out on all of them within TIGHT_ROUND_S: if the
#: last round was wider (the sender preempted between two radios' sends), another round follows, at most
#: TIGHTEN_EXTRA of them. A drone acts on the last copy it hears, so the last round is the start's spread over
#: the radios (100 drones on 7 emulated radios, one run: the last copy over 29.7 ms, the drones within 10.3 ms)
TIGHT_ROUND_S, TIGHTEN_EXTRA = 0.002, 5


def broadcast_together(broadcasts: list[Broadcast], payload: bytes | list[bytes], repeats: int, delay_ms: float,
                       clock: Clock, rounds: list | None = None) -> tuple[float, float]:
    """``payload`` (or one a radio, in ``broadcasts``' order: each in the form its drones'
    protocol knows) on every radio at the same moment: copy k goes out on each
    radio in turn (microseconds apart), then the next after ``delay_ms``, as
    Crazyswarm2 repeats a broadcast. Returns when the first copy went out and
    when the last did (a drone that missed every copy but the last starts then);
    ``rounds`` gets, per copy, when it went out on the first radio and on the
    last (a drone acts on the last copy it hears: the last round's spread is
    the start's spread over radios, and a last round wider than
    :data:`TIGHT_ROUND_S` is followed by another, at most :data:`TIGHTEN_EXTRA`). Under load (100 links' telemetry in the
    same interpreter) the sender holds the GIL between its sends
    (:data:`BROADCAST_SWITCH_S`): with a 0.1-ms switch interval instead, the 15
    copies on 7 radios went out over 72 ms, not 14."""
    payloads = [payload] * len(broadcasts) if isinstance(payload, (bytes, bytearray)) else list(payload)
    if len(payloads) != len(broadcasts):
        raise ValueError(f"{len(payloads)} payloads for {len(broadcasts)} radios")
    real = type(clock) is Clock
    switch = sys.getswitchinterval()
    if real:
        sys.setswitchinterval(BROADCAST_SWITCH_S)
    try:
        t0 = clock.monotonic()
        k, planned = 0, int(repeats)
        while True:
            first = clock.monotonic()
            for b, pl in zip(broadcasts, payloads):
                b.send_copy(pl)
            last = clock.monotonic()
            if rounds is not None:
                rounds.append((first, last))
            k += 1
            if k >= planned and (len(broadcasts) < 2 or last - first <= TIGHT_ROUND_S
                                 or k >= planned + TIGHTEN_EXTRA):
                break
            if delay_ms:
                if real:                                      # time.sleep(0.001) oversleeps by milliseconds
                    until = t0 + k * delay_ms / 1000.0
                    while time.monotonic() < until:
                        pass
                else:
                    clock.sleep(delay_ms / 1000.0)
        return t0, clock.monotonic()
    finally:
        if real:
            sys.setswitchinterval(switch)


class Backend(ABC):
    """Opens links and broadcasts; ``clock`` is the time they all keep.
    ``concurrent``: whether links may be used from several threads at once (the
    upload's per-drone threads); a simulated clock steps one at a time."""

    clock: Clock = Clock()
    concurrent: bool = True
    #: whether udp:// links broadcast (the emulator's radios do; a SITL or a bridge may not)
    udp_broadcasts: bool = False

    def prepare(self) -> None:
        """Once before the first connect (a driver's initialisation)."""

    @abstractmethod
    def connect(self, uri: str, cache_dir, connect_timeout: float) -> DroneLink:
        """A connected link; :class:`Transient` when the drone does not answer in time."""

    @abstractmethod
    def broadcaster(self, uri: str, repeats: int, delay_ms: float) -> Broadcast: ...


# -- which drones share a radio ---------------------------------------------------------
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


#: seconds :func:`close_links` waits for every link to close
CLOSE_BOUND_S = 5.0


def close_links(links, concurrent: bool = True, bound: float = CLOSE_BOUND_S) -> None:
    """Close every link, all at once where the backend allows it: closing a cflib
    link joins its receive and incoming-packet threads, which wait out their 1-s
    timeouts, so links closed one after another took about a second each (30
    emulated drones: 23 s; at once: about one second)."""
    links = list(links)
    if not concurrent or len(links) < 2:
        for link in links:
            link.close()
        return
    threads = [threading.Thread(target=link.close, name="close-link", daemon=True) for link in links]
    for th in threads:
        th.start()
    t_end = time.monotonic() + bound
    for th in threads:
        th.join(max(0.0, t_end - time.monotonic()))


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


def emulated_broadcast_port(lowest_port: int) -> int:
    """The emulator's broadcast address on an emulated radio: the port below its
    drones' lowest (udp://127.0.0.R:P-1), which no drone of that radio can use."""
    return int(lowest_port) - 1


def broadcast_uri(fleet, names: list[str]) -> str:
    """The URI a radio's broadcast is opened with: any drone's on a Crazyradio; on
    an emulated radio the drone with the lowest port (:func:`emulated_broadcast_port`)."""
    uris = [fleet.robot(n).uri for n in names]
    if radio_of(uris[0])[0] == "udp":
        return min(uris, key=lambda u: urlparse(u).port or 0)
    return uris[0]
#: round trips a second one Crazyradio carries (the emulator's radio rate; cflib's radio driver polls at about that)
RADIO_ROUND_TRIPS = 1000.0
#: the share of a radio's round trips the watch's telemetry may take (the rest: mocap, commands, null polls)
TELEMETRY_SHARE = 0.5
#: the slowest telemetry the watch accepts (flight.log_rate's floor)
TELEMETRY_MIN_HZ = 10.0


def telemetry_rate(fleet, names: list[str], log_rate: float) -> dict[str, float]:
    """Each drone's pose-and-battery log rate (Hz): ``flight.log_rate`` unless the
    drones sharing its radio would take more than ``TELEMETRY_SHARE`` of its
    ``RADIO_ROUND_TRIPS`` (one log packet a sample), then that share split
    evenly, never below ``TELEMETRY_MIN_HZ`` (20 Hz up to 25 drones a radio,
    10 Hz at 50). Links that share no radio (udp:// to one host counts as one)
    are budgeted the same way."""
    count: dict[tuple, int] = {}
    for n in names:
        k = radio_of(fleet.robot(n).uri)
        count[k] = count.get(k, 0) + 1
    out = {}
    for n in names:
        share = TELEMETRY_SHARE * RADIO_ROUND_TRIPS / count[radio_of(fleet.robot(n).uri)]
        out[n] = max(TELEMETRY_MIN_HZ, min(float(log_rate), share))
    return out


def broadcast_groups(fleet, names: list[str], udp: bool = False) -> dict[tuple, list[str]] | None:
    """The drones by radio (dongle, channel, data rate), in fleet order, where
    every link is a Crazyradio's (one broadcast a radio reaches them all); None
    where any is not (udp://, ...: one packet per link). ``udp``: emulated
    radios broadcast too (one loopback host a radio, :func:`emulated_broadcast_port`)."""
    groups: dict[tuple, list[str]] = {}
    for n in names:
        key = radio_of(fleet.robot(n).uri)
        if key[0] != "radio" and not (udp and key[0] == "udp"):
            return None
        groups.setdefault(key, []).append(n)
    return groups or None


def broadcast_radio(fleet, names: list[str]) -> str | None:
    """The URI whose radio every drone shares (one dongle, channel and data rate), or None."""
    keys = {radio_of(fleet.robot(n).uri) for n in names}
    if len(keys) == 1 and next(iter(keys))[0] == "radio":
        return fleet.robot(names[0]).uri
    return None


def start_spread_allowance(fleet, names: list[str], arena) -> tuple[float, str]:
    """How far apart in time (s) the drones may start their trajectories, and why:
    a drone acts on the last copy of the start broadcast it hears, so one that
    misses the later copies starts up to ``(num_repeats - 1) * delay_between_repeats_ms``
    before the others (on several radios ``TIGHTEN_EXTRA`` rounds more, which
    :func:`broadcast_together` may add); without a shared radio the upload holds
    the packets' spread to ``flight.max_start_spread``."""
    groups = broadcast_groups(fleet, names)
    if groups is not None:
        b = fleet.broadcasts
        extra = TIGHTEN_EXTRA if len(groups) > 1 else 0
        s = (b.num_repeats - 1 + extra) * b.delay_between_repeats_ms / 1000.0
        radios = "" if len(groups) == 1 else f" on each of {len(groups)} radios at once"
        more = f" (+ up to {extra} to close the last copy over the radios)" if extra else ""
        return s, (f"one start broadcast{radios}, {b.num_repeats} repeats{more} "
                   f"{b.delay_between_repeats_ms:g} ms apart")
    return arena.flight.max_start_spread, "one start packet per link, spread held to flight.max_start_spread"
