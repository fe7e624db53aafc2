"""The twin backend: the radio seam (:mod:`..lab.radio`) served in process by the
emulator's firmware model, on a simulated clock, so a whole lab flight (set-up,
pre-flight, arming, take-off, start, the watched trajectory, landing) runs
faster than real time.

    backend = TwinBackend(fleet, {"cf03": Faults(drift_after=2.0)})
    report, links = upload(plan, fleet, arena=arena, preflight=True, keep_links=True, backend=backend)
    flight = fly_plan(plan, links, fleet, arena, backend=backend)

Each :class:`TwinLink` sends the same CRTP packets as cflib (the parameter
write, the log block's create and start, 24-byte memory chunks, the
high-level commander's and the supervisor's packets, ``extpose``) to the
emulated drone's firmware handlers and reads their replies; the tables of
contents come from the drone's own (a cache that is always warm). The clock
steps every drone at the firmware model's rate and delivers its log packets;
time passes only when the lab code waits (``clock.sleep``), so the upload runs
its drones one after another (``concurrent = False``). The drones' faults act
as on the wire: loss (resent, as the radio link does), delay, silence, a lost
link. Stock cflib over UDP (:class:`..lab.link.CflibBackend` with the
emulator's sockets) stays the end-to-end path; this is the fast one.
"""
from __future__ import annotations

import struct
import threading

from ..lab.radio import (Backend, Broadcast, Clock, DroneLink, Final, Telemetry, Transient, arming_reply,
                         broadcast_together, hl_go_to, hl_reply, hl_start_trajectory, radio_of, PROTOCOL_LATEST)
from .emulator import (EIO, LOG_FMT, PARAM_FMT, PARAM_RONLY, PORT_HL, PORT_LOC, PORT_LOG, PORT_MEM, PORT_PARAM,
                       PORT_PLATFORM, PORT_SUPERVISOR, EmulatedCrazyflie, EmulatedFleet)

#: the firmware's parameter type bytes as cflib names them
PARAM_CTYPES = {0x08: "uint8_t", 0x09: "uint16_t", 0x0A: "uint32_t", 0x0B: "uint64_t", 0x00: "int8_t",
                0x01: "int16_t", 0x02: "int32_t", 0x03: "int64_t", 0x05: "FP16", 0x06: "float", 0x07: "double"}
#: bytes per memory read or write packet (cflib's chunk)
MEM_CHUNK = 24
#: simulated seconds: one round trip, and a resend after a lost packet
ROUND_TRIP_S, RESEND_S = 0.001, 0.01
RESENDS = 10


class SimClock(Clock):
    """Simulated time: ``sleep`` advances it in steps of at most ``step`` seconds,
    stepping every registered ticker ``(now, dt)`` at each; ``monotonic`` reads it."""

    def __init__(self, step: float = 0.01):
        self.t = 0.0
        self.step = float(step)
        self._tickers: list = []
        self._lock = threading.RLock()

    def monotonic(self) -> float:
        return self.t

    def add(self, ticker) -> None:
        self._tickers.append(ticker)

    def sleep(self, seconds: float) -> None:
        with self._lock:
            target = self.t + max(0.0, float(seconds))
            while self.t < target:
                nxt = min(self.t + self.step, target)     # ends exactly on the target
                dt, self.t = nxt - self.t, nxt
                for tick in self._tickers:
                    tick(self.t, dt)


class TwinLink(DroneLink):
    """One emulated drone, talked to in process over CRTP packets."""

    def __init__(self, uri: str, drone: EmulatedCrazyflie, clock: SimClock):
        self.uri, self.drone, self.clock = uri, drone, clock
        self.lost = threading.Event()
        self.lost_why = ""
        self.hl_errors: list[str] = []
        self.hl_replies: list[tuple[str, int]] = []
        self.telemetry: dict[str, Telemetry] = {}
        self._blocks: dict[int, tuple[Telemetry, list[tuple[str, int]]]] = {}
        self._params = {f"{g}.{n}": (i, t) for i, (g, n, t, _) in enumerate(drone.param_toc)}
        self._logs = {f"{g}.{n}": (i, t) for i, (g, n, t) in enumerate(drone.log_toc)}
        self.closed = False
        drone._addr = ("twin", uri)          # connected: the drone now sends its log packets

    # -- the wire ------------------------------------------------------------------
    def send(self, port: int, channel: int, payload: bytes) -> list[tuple[int, int, bytes]] | None:
        """One packet to the drone, resent on loss as the radio link does; its
        replies as (port, channel, payload), or None when it does not answer."""
        d, f = self.drone, self.drone.faults
        for _ in range(RESENDS):
            d.received += 1
            if d._silent or (f.silent_after is not None and d.received > f.silent_after):
                return None
            if f.loss and d._rng.random() < f.loss:
                d.dropped += 1
                self.clock.sleep(RESEND_S)
                continue
            replies = d._handle((port & 0x0F) << 4 | 0x0C | (channel & 0x03), bytes(payload))
            self.clock.sleep(ROUND_TRIP_S + f.delay)
            out = [((r[0] >> 4) & 0x0F, r[0] & 0x03, r[1:]) for r in replies]
            for p, ch, body in out:
                self._on_reply(p, ch, body)
            return out
        return None

    def _request(self, port: int, channel: int, payload: bytes, timeout: float, what: str) -> bytes:
        """The drone's first reply on ``port``; :class:`Transient` when none comes within ``timeout``."""
        for p, _ch, body in self.send(port, channel, payload) or []:
            if p == port:
                return body
        self.clock.sleep(timeout)
        raise Transient(f"no answer within {timeout:g} s while {what}")

    def _on_reply(self, port: int, channel: int, body: bytes) -> None:
        if port == PORT_HL:
            reply = hl_reply(body)
            if reply is not None:
                self.hl_replies.append(reply[:2])
                if reply[2]:
                    self.hl_errors.append(reply[2])

    def on_packet(self, packet: bytes) -> None:
        """A packet the drone sent by itself: log data."""
        if self.closed or (packet[0] >> 4) & 0x0F != PORT_LOG or packet[0] & 0x03 != 2:
            return
        bid, body = packet[1], packet[5:]
        if bid not in self._blocks:
            return
        tel, variables = self._blocks[bid]
        values, off = {}, 0
        for name, fetch in variables:
            fmt = LOG_FMT[fetch]
            (values[name],) = struct.unpack_from(fmt, body, off)
            off += struct.calcsize(fmt)
        tel.on_data(int.from_bytes(packet[2:5], "little"), values, None)     # the firmware's ms stamp

    # -- parameters ----------------------------------------------------------------
    def has_param(self, name: str) -> bool:
        return name in self._params

    def has_log(self, name: str) -> bool:
        return name in self._logs

    @property
    def protocol_version(self) -> int:
        return self.drone.protocol_version

    def param_type(self, name: str) -> str:
        return PARAM_CTYPES[self._params[name][1] & 0x0F]

    def param_read_only(self, name: str) -> bool:
        return bool(self._params[name][1] & PARAM_RONLY)

    def set_param(self, name: str, value: float, timeout: float) -> float:
        i, t = self._params[name]
        fmt = PARAM_FMT[t & 0x0F]
        v = float(value) if fmt in ("<f", "<d", "<e") else int(value)
        echo = self._request(PORT_PARAM, 2, struct.pack("<H", i) + struct.pack(fmt, v), timeout, f"setting {name}")
        return float(struct.unpack_from(fmt, echo, 2)[0])

    def get_param(self, name: str, timeout: float) -> float:
        i, t = self._params[name]
        fmt = PARAM_FMT[t & 0x0F]
        reply = self._request(PORT_PARAM, 1, struct.pack("<H", i), timeout, f"reading {name}")
        return float(struct.unpack_from(fmt, reply, 3)[0])

    # -- logging -------------------------------------------------------------------
    def start_log(self, key: str, variables: list[str], rate_hz: float, timeout: float) -> Telemetry:
        missing = [v for v in variables if v not in self._logs]
        if missing:
            raise Final(f"the firmware has no log variable {', '.join(missing)}")
        bid = len(self._blocks) + 1
        items = [(v, self._logs[v][1]) for v in variables]
        create = bytes([6, bid]) + b"".join(bytes([fetch]) + struct.pack("<H", self._logs[v][0]) for v, fetch in items)
        period_ms = max(10, int(round(1000.0 / rate_hz / 10.0)) * 10)
        for payload, what in ((create, "creating"), (bytes([3, bid, period_ms // 10]), "starting")):
            reply = self._request(PORT_LOG, 1, payload, timeout, f"{what} the {key} log")
            if len(reply) >= 3 and reply[2]:
                raise Final(f"the drone refused the log block {key} (errno {reply[2]})")
        tel = Telemetry(variables, self.clock)
        self._blocks[bid] = (tel, items)
        self.telemetry[key] = tel
        t_end = self.clock.monotonic() + timeout
        while tel.count == 0:
            if self.clock.monotonic() > t_end:
                raise Transient(f"no {key} log data within {timeout:g} s")
            self.clock.sleep(0.01)
        return tel

    # -- trajectory memory -------------------------------------------------------------
    def trajectory_memory_size(self) -> int:
        reply = self._request(PORT_MEM, 0, bytes([2, 0]), 1.0, "reading the memory details")
        return struct.unpack_from("<I", reply, 3)[0]

    def write_trajectory(self, image: bytes, poly, fmt: str, timeout: float) -> None:
        for addr in range(0, len(image), MEM_CHUNK):
            reply = self._request(PORT_MEM, 2, bytes([0]) + struct.pack("<I", addr) + image[addr:addr + MEM_CHUNK],
                                  timeout, f"writing {len(image)} bytes")
            if reply[5] == EIO:
                raise Final(f"the drone refused the write of {len(image)} bytes (memory error)")

    def read_trajectory(self, n_bytes: int, timeout: float) -> bytes:
        out = b""
        for addr in range(0, n_bytes, MEM_CHUNK):
            n = min(MEM_CHUNK, n_bytes - addr)
            reply = self._request(PORT_MEM, 1, bytes([0]) + struct.pack("<IB", addr, n), timeout,
                                  f"reading back {n_bytes} bytes")
            if reply[5] == EIO:
                raise Final("the drone refused the read-back of the trajectory memory")
            out += reply[6:]
        return out

    # -- high-level commander, supervisor, localization (cflib's packet layouts) --------
    def _hl(self, payload: bytes) -> None:
        self.send(PORT_HL, 0, payload)

    def define_trajectory(self, trajectory_id: int, n_pieces: int, compressed: bool) -> None:
        self._hl(struct.pack("<BBBBIB", 6, trajectory_id, 1, 1 if compressed else 0, 0, n_pieces))

    def takeoff(self, height_m: float, duration_s: float) -> None:
        self._hl(struct.pack("<BBff?f", 7, 0, height_m, 0.0, False, duration_s))

    def land(self, height_m: float, duration_s: float) -> None:
        self._hl(struct.pack("<BBff?f", 8, 0, height_m, 0.0, False, duration_s))

    def stop(self) -> None:
        self._hl(struct.pack("<BB", 3, 0))

    def start_trajectory(self, trajectory_id: int) -> None:
        self._hl(hl_start_trajectory(trajectory_id, 0, self.drone.protocol_version))

    def go_to(self, position, duration_s: float, linear: bool = False) -> None:
        self._hl(hl_go_to(position, duration_s, protocol=self.drone.protocol_version, linear=linear))

    def request_arming(self, arm: bool, timeout: float) -> tuple[bool, bool] | None:
        if self.drone.protocol_version < 12:          # as cflib: the platform port, which does not answer
            self.send(PORT_PLATFORM, 0, bytes([0x01, int(arm)]))
            return None
        for port, ch, body in self.send(PORT_SUPERVISOR, 1, bytes([0x01, int(arm)])) or []:
            if port == PORT_SUPERVISOR and ch == 1 and arming_reply(body) is not None:
                return arming_reply(body)
        self.clock.sleep(timeout)
        return None

    def send_extpose(self, position, quaternion) -> None:
        self.send(PORT_LOC, 1, bytes([8]) + struct.pack("<7f", *position, *quaternion))

    def send_extpos(self, position) -> None:
        self.send(PORT_LOC, 0, struct.pack("<3f", *position[:3]))

    def close(self) -> None:
        self.closed = True


class TwinBroadcast(Broadcast):
    """A start packet to every emulated drone sharing the radio, ``repeats`` times
    ``delay_ms`` apart; each copy may be lost (the drone's ``loss``), no reply."""

    def __init__(self, drones: list[EmulatedCrazyflie], repeats: int, delay_ms: float, clock: SimClock):
        self.drones, self.repeats, self.delay, self.clock = drones, int(repeats), float(delay_ms) / 1000.0, clock

    def start_trajectory(self, trajectory_id: int, group_mask: int, protocol: int = PROTOCOL_LATEST) -> float:
        t0, t1 = broadcast_together([self], hl_start_trajectory(trajectory_id, group_mask, protocol), self.repeats,
                                    self.delay * 1000.0, self.clock)
        return t1 - t0

    def send_copy(self, payload: bytes, port: int = PORT_HL, channel: int = 0) -> None:
        for d in self.drones:
            if d._silent or (d.faults.loss and d._rng.random() < d.faults.loss):
                continue
            d._handle((port << 4) | 0x0C | (channel & 0x03), payload)

    def close(self) -> None:
        pass


class TwinBackend(Backend):
    """A fleet's emulated drones in process on one simulated clock. ``faults`` and
    the other keywords are :class:`~.emulator.EmulatedFleet`'s; the drones stand
    on their ``initial_position``, positioned by motion capture where the fleet
    says so."""

    concurrent = False

    def __init__(self, fleet, faults: dict | None = None, *, clock: SimClock | None = None, **kw):
        self.clock = clock or SimClock()
        self.fleet = EmulatedFleet.for_fleet(fleet, faults, clock=self.clock, **kw)
        self.by_uri = {fleet.robot(n).uri: d for n, d in self.fleet.drones.items()}
        self.links: dict[str, TwinLink] = {}
        for uri, d in self.by_uri.items():
            self.clock.add(lambda now, dt, uri=uri, d=d: self._tick(uri, d, now, dt))

    def _tick(self, uri: str, drone: EmulatedCrazyflie, now: float, dt: float) -> None:
        packets = drone.tick(drone.now(), dt)
        link = self.links.get(uri)
        if link is not None:
            for p in packets:
                link.on_packet(p)

    def __getitem__(self, name: str) -> EmulatedCrazyflie:
        return self.fleet[name]

    def connect(self, uri: str, cache_dir, connect_timeout: float) -> TwinLink:
        drone = self.by_uri.get(uri)
        link = TwinLink(uri, drone, self.clock) if drone is not None else None
        if link is None or link.send(PORT_LOG, 1, bytes([5])) is None:     # reset every log block, as cflib does
            self.clock.sleep(connect_timeout)
            raise Transient(f"no answer within {connect_timeout:g} s while connecting")
        self.links[uri] = link
        return link

    def broadcaster(self, uri: str, repeats: int, delay_ms: float) -> TwinBroadcast:
        drones = [d for u, d in self.by_uri.items() if radio_of(u) == radio_of(uri)]
        return TwinBroadcast(drones, repeats, delay_ms, self.clock)
