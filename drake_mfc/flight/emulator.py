"""Emulated Crazyflies on loopback UDP, speaking enough CRTP for stock cflib.

Each :class:`EmulatedCrazyflie` answers cflib's ``udp://`` driver (one CRTP
packet a datagram: header byte ``port << 4 | 0x0C | channel``, up to 30 payload
bytes) the way the firmware does for what the flight tools use:

- link service and platform: echo, the ``Bitcraze Crazyflie`` source string
  and the protocol version (10);
- log (port 5): reset and an empty table of contents (TOC v2);
- parameters (port 2): a TOC v2 of a few flight parameters
  (``commander.enHighLevel``, ``stabilizer.estimator``, ``stabilizer.controller``,
  ``kalman.resetEstimation``), reads and writes;
- memory (port 4): one trajectory memory (type 0x12, 4096 bytes by default);
  info, 24-byte chunked reads and writes, a write past the end fails with EIO;
- high-level commander (port 8): set group mask, take-off, land, stop, define
  trajectory, start trajectory (both protocol forms), checked like the
  firmware would (a trajectory must be defined and fit the memory).

Everything received is recorded (:attr:`EmulatedCrazyflie.events`). Faults for
tests: packet loss, a reply delay, going silent after n packets, a smaller
trajectory memory and a corrupted read-back. Sockets bind to 127.0.0.1 only.
"""
from __future__ import annotations

import random
import socket
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from urllib.parse import urlparse

from ..errors import ConfigError

PROTOCOL_VERSION = 10
LOOPBACK = "127.0.0.1"

PORT_PARAM, PORT_COMMANDER, PORT_MEM, PORT_LOG, PORT_HL, PORT_PLATFORM, PORT_LINK = 2, 3, 4, 5, 8, 13, 15
MEM_TYPE_TRAJ = 0x12
EIO = 5

#: (group, name, type byte, struct format, default) of the emulated parameters
PARAMS = (("commander", "enHighLevel", 0x08, "<B", 0), ("stabilizer", "estimator", 0x08, "<B", 2),
          ("stabilizer", "controller", 0x08, "<B", 1), ("kalman", "resetEstimation", 0x08, "<B", 0))

HL_SET_GROUP_MASK, HL_STOP, HL_START_TRAJECTORY, HL_DEFINE_TRAJECTORY = 0, 3, 5, 6
HL_TAKEOFF_2, HL_LAND_2, HL_START_TRAJECTORY_2 = 7, 8, 13


@dataclass
class Faults:
    """Fault injection: ``loss`` drops each received packet with that probability;
    ``delay`` seconds before every reply; ``silent_after`` n packets the drone stops
    answering; ``memory_size`` bytes of trajectory memory; ``corrupt_readback``
    flips a bit in every memory read reply that covers byte ``corrupt_address``."""

    loss: float = 0.0
    delay: float = 0.0
    silent_after: int | None = None
    memory_size: int = 4096
    corrupt_readback: bool = False
    corrupt_address: int = 100
    seed: int = 0

    def __post_init__(self):
        if not 0 <= self.loss < 1:
            raise ConfigError("loss", self.loss, "a probability in [0, 1)")
        if not 0 <= self.delay <= 5:
            raise ConfigError("delay", self.delay, "seconds in [0, 5]")
        if self.silent_after is not None and self.silent_after < 0:
            raise ConfigError("silent_after", self.silent_after, "null or an integer >= 0")
        if not 0 < self.memory_size <= 1 << 20:
            raise ConfigError("memory_size", self.memory_size, "bytes in (0, 1048576]")


@dataclass
class Event:
    t: float
    kind: str
    data: dict = field(default_factory=dict)


def parse_udp_uri(uri: str) -> tuple[str, int]:
    u = urlparse(uri)
    if u.scheme != "udp" or u.port is None:
        raise ConfigError("uri", uri, "udp://127.0.0.1:PORT (the emulator serves loopback UDP only)")
    if u.hostname not in ("127.0.0.1", "localhost"):
        raise ConfigError("uri", uri, "a loopback address (127.0.0.1): the emulator never listens beyond it")
    return LOOPBACK, int(u.port)


class EmulatedCrazyflie:
    """One emulated Crazyflie serving ``udp://127.0.0.1:port`` in a background thread."""

    def __init__(self, name: str, port: int, faults: Faults | None = None):
        self.name, self.port = name, int(port)
        self.faults = faults or Faults()
        self.memory = bytearray(self.faults.memory_size)
        self.params = {f"{g}.{n}": d for g, n, _, _, d in PARAMS}
        self.events: list[Event] = []
        self.trajectories: dict[int, dict] = {}
        self.state = "landed"
        self.errors: list[str] = []
        self.received = 0
        self._rng = random.Random(self.faults.seed * 1_000_003 + self.port)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((LOOPBACK, self.port))
        except OSError as e:
            self._sock.close()
            raise ConfigError("port", self.port, f"a free UDP port on 127.0.0.1 ({e})") from None
        self._sock.settimeout(0.1)
        self._thread = threading.Thread(target=self._serve, name=f"emulated-{name}", daemon=True)

    @property
    def uri(self) -> str:
        return f"udp://{LOOPBACK}:{self.port}"

    def start(self) -> "EmulatedCrazyflie":
        if not self._thread.is_alive() and not self._stop.is_set():
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        self._sock.close()

    def record(self, kind: str, **data) -> None:
        with self._lock:
            self.events.append(Event(round(time.monotonic() - self._t0, 4), kind, data))

    def kinds(self) -> list[str]:
        with self._lock:
            return [e.kind for e in self.events]

    def summary(self) -> dict:
        """What this drone received, for reports and tests."""
        with self._lock:
            ev = list(self.events)
        counts: dict[str, int] = {}
        for e in ev:
            counts[e.kind] = counts.get(e.kind, 0) + 1
        return {"name": self.name, "uri": self.uri, "packets": self.received, "state": self.state,
                "events": counts, "trajectories": dict(self.trajectories), "params": dict(self.params),
                "errors": list(self.errors)}

    # -- serving --------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(64)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                continue
            self.received += 1
            f = self.faults
            if f.silent_after is not None and self.received > f.silent_after:
                continue
            if f.loss and self._rng.random() < f.loss:
                continue
            try:
                replies = self._handle(data[0], bytes(data[1:]))
            except (struct.error, IndexError) as e:
                self.errors.append(f"malformed packet {data.hex()}: {e}")
                continue
            for r in replies:
                if f.delay:
                    time.sleep(f.delay)
                try:
                    self._sock.sendto(r, addr)
                except OSError:
                    pass

    @staticmethod
    def _pk(port: int, channel: int, payload: bytes) -> bytes:
        return bytes([(port & 0x0F) << 4 | 0x0C | (channel & 0x03)]) + payload

    def _handle(self, header: int, d: bytes) -> list[bytes]:
        if header == 0xFF:                                   # null packet (cflib's scan probe)
            return [b"\xff"]
        port, ch = (header >> 4) & 0x0F, header & 0x03
        if port == PORT_LINK and ch == 0:                    # echo (cflib's latency pings)
            return [self._pk(PORT_LINK, 0, d)]
        if port == PORT_LINK and ch == 1:
            return [self._pk(PORT_LINK, 1, b"Bitcraze Crazyflie")]
        if port == PORT_LINK:
            return []
        if port == PORT_PLATFORM and ch == 1 and d[:1] == b"\x00":
            return [self._pk(PORT_PLATFORM, 1, bytes([0, PROTOCOL_VERSION]))]
        if port == PORT_LOG:
            return self._log(ch, d)
        if port == PORT_PARAM:
            return self._param(ch, d)
        if port == PORT_MEM:
            return self._mem(ch, d)
        if port == PORT_HL:
            self._hl(d)
            return []
        return []

    def _log(self, ch: int, d: bytes) -> list[bytes]:
        if ch == 1 and d[0] == 5:                            # reset logging
            return [self._pk(PORT_LOG, 1, bytes([5, 0, 0]))]
        if ch == 0 and d[0] == 3:                            # TOC info v2: no log variables
            return [self._pk(PORT_LOG, 0, bytes([3]) + struct.pack("<HI", 0, 0x1D2E3F40) + bytes([16, 16]))]
        return []

    def _param_toc_crc(self) -> int:
        return zlib.crc32(repr([(g, n, t) for g, n, t, _, _ in PARAMS]).encode())

    def _param(self, ch: int, d: bytes) -> list[bytes]:
        if ch == 0:
            if d[0] == 3:
                return [self._pk(PORT_PARAM, 0, bytes([3]) + struct.pack("<HI", len(PARAMS), self._param_toc_crc()))]
            if d[0] == 2:
                i = struct.unpack("<H", d[1:3])[0]
                if i >= len(PARAMS):
                    return []
                g, n, t, _, _ = PARAMS[i]
                return [self._pk(PORT_PARAM, 0, bytes([2]) + d[1:3] + bytes([t]) + g.encode() + b"\0"
                                 + n.encode() + b"\0")]
            return []
        i = struct.unpack("<H", d[0:2])[0]
        if i >= len(PARAMS):
            return []
        g, n, _, fmt, _ = PARAMS[i]
        key = f"{g}.{n}"
        if ch == 1:                                          # read: id, status, value
            return [self._pk(PORT_PARAM, 1, d[0:2] + b"\0" + struct.pack(fmt, self.params[key]))]
        if ch == 2:                                          # write: echo id + value
            (v,) = struct.unpack(fmt, d[2:2 + struct.calcsize(fmt)])
            self.params[key] = v
            self.record("param_set", name=key, value=v)
            return [self._pk(PORT_PARAM, 2, d[0:2] + struct.pack(fmt, v))]
        return []

    def _mem(self, ch: int, d: bytes) -> list[bytes]:
        if ch == 0:
            if d[0] == 1:                                    # number of memories
                return [self._pk(PORT_MEM, 0, bytes([1, 1]))]
            if d[0] == 2 and d[1] == 0:                      # details of memory 0
                return [self._pk(PORT_MEM, 0, bytes([2, 0, MEM_TYPE_TRAJ]) + struct.pack("<I", len(self.memory))
                                 + bytes(8))]
            return []
        mem_id, addr = d[0], struct.unpack("<I", d[1:5])[0]
        if mem_id != 0:
            return [self._pk(PORT_MEM, ch, bytes([mem_id]) + struct.pack("<IB", addr, EIO))]
        if ch == 1:                                          # read
            n = d[5]
            if addr + n > len(self.memory):
                return [self._pk(PORT_MEM, 1, bytes([0]) + struct.pack("<IB", addr, EIO))]
            chunk = bytearray(self.memory[addr:addr + n])
            ca = self.faults.corrupt_address
            if self.faults.corrupt_readback and addr <= ca < addr + n:
                chunk[ca - addr] ^= 0x01
            self.record("mem_read", addr=addr, length=n)
            return [self._pk(PORT_MEM, 1, bytes([0]) + struct.pack("<IB", addr, 0) + bytes(chunk))]
        if ch == 2:                                          # write
            data = d[5:]
            if addr + len(data) > len(self.memory):
                self.record("mem_write_failed", addr=addr, length=len(data))
                return [self._pk(PORT_MEM, 2, bytes([0]) + struct.pack("<IB", addr, EIO))]
            self.memory[addr:addr + len(data)] = data
            self.record("mem_write", addr=addr, length=len(data))
            return [self._pk(PORT_MEM, 2, bytes([0]) + struct.pack("<IB", addr, 0))]
        return []

    def _hl(self, d: bytes) -> None:
        cmd = d[0]
        if cmd == HL_SET_GROUP_MASK:
            self.record("set_group_mask", mask=d[1])
        elif cmd in (HL_TAKEOFF_2, HL_LAND_2):
            _, mask, height, yaw, use_yaw, duration = struct.unpack("<BBff?f", d[:15])
            kind = "takeoff" if cmd == HL_TAKEOFF_2 else "land"
            if kind == "takeoff" and not self.params["commander.enHighLevel"]:
                self.errors.append("takeoff with commander.enHighLevel = 0")
            self.state = "flying" if kind == "takeoff" else "landed"
            self.record(kind, height=round(height, 4), duration=round(duration, 4), group_mask=mask)
        elif cmd == HL_STOP:
            self.state = "stopped"
            self.record("stop", group_mask=d[1])
        elif cmd == HL_DEFINE_TRAJECTORY:
            _, tid, location, typ, offset, n = struct.unpack("<BBBBIB", d[:9])
            if offset + 132 * n > len(self.memory):
                self.errors.append(f"define_trajectory {tid}: {n} pieces at {offset} exceed the memory")
            self.trajectories[tid] = {"offset": offset, "n_pieces": n, "type": typ, "location": location}
            self.record("define_trajectory", id=tid, offset=offset, n_pieces=n, type=typ)
        elif cmd in (HL_START_TRAJECTORY, HL_START_TRAJECTORY_2):
            if cmd == HL_START_TRAJECTORY:
                _, mask, rel, rev, tid, scale = struct.unpack("<BBBBBf", d[:9])
            else:
                _, mask, rel, _ryaw, rev, tid, scale = struct.unpack("<BBBBBBf", d[:10])
            if tid not in self.trajectories:
                self.errors.append(f"start_trajectory {tid}: not defined")
            if self.state != "flying":
                self.errors.append(f"start_trajectory {tid} while {self.state}")
            self.record("start_trajectory", id=tid, relative=bool(rel), reversed=bool(rev),
                        time_scale=round(scale, 4), group_mask=mask)
        else:
            self.record("hl_unknown", command=cmd)


class EmulatedFleet:
    """Emulated Crazyflies for a list of ``(name, uri)``; a context manager.
    ``faults`` maps a drone name to its :class:`Faults` (others: none)."""

    def __init__(self, robots: list[tuple[str, str]], faults: dict[str, Faults] | None = None):
        faults = faults or {}
        unknown = sorted(set(faults) - {n for n, _ in robots})
        if unknown:
            raise ConfigError("faults", unknown[0], "a drone of the fleet: " + ", ".join(n for n, _ in robots))
        self.drones: dict[str, EmulatedCrazyflie] = {}
        try:
            for name, uri in robots:
                _, port = parse_udp_uri(uri)
                self.drones[name] = EmulatedCrazyflie(name, port, faults.get(name))
        except BaseException:
            self.close()
            raise

    @classmethod
    def for_fleet(cls, fleet, faults: dict[str, Faults] | None = None) -> "EmulatedFleet":
        return cls([(r.name, r.uri) for r in fleet.robots], faults)

    def start(self) -> "EmulatedFleet":
        for d in self.drones.values():
            d.start()
        return self

    def close(self) -> None:
        for d in self.drones.values():
            d.close()

    def __enter__(self) -> "EmulatedFleet":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def __getitem__(self, name: str) -> EmulatedCrazyflie:
        return self.drones[name]
