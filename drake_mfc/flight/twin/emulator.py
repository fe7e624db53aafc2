"""Emulated Crazyflies on loopback UDP: the firmware's twin, for dry runs and tests.

Each :class:`EmulatedCrazyflie` answers cflib's ``udp://`` driver (one CRTP
packet a datagram: header byte ``port << 4 | 0x0C | channel``, up to 30 payload
bytes) the way the Crazyflie firmware (protocol version 12) does, for every
subsystem a lab flight touches:

- link service and platform: echo, source string, protocol version 12 (int32),
  firmware version and device type name;
- parameters (port 2, TOC v2): a table of contents of realistic size (the
  firmware's groups this tool reads and writes with their real types, plus
  filler groups, about 420 entries), typed reads, writes echoed as the firmware
  does, read-only entries never written, side effects where the firmware has
  them (``kalman.resetEstimation`` resets the estimator and clears itself);
- logging (port 5, TOC v2, about 700 variables): create/append/start/stop/
  delete/reset blocks, the firmware's errors (E2BIG past 26 bytes, ENOENT,
  EEXIST, ENOMEM past 16 blocks), data packets at the block's period with a
  millisecond timestamp;
- memory (port 4): one trajectory memory (type 0x12, 4096 bytes), 24-byte
  chunked reads and writes, EIO past the end;
- localization (port 6): ``extpos`` and ``extpose`` measurements;
- supervisor (port 9): the state bitfield, arming (this emulates a lab build
  that requires arming; the firmware disarms 30 s after arming without a
  take-off), crash recovery, emergency stop;
- high-level commander (port 8): take-off, land, stop, define and start
  trajectory (both protocol forms; a command newer than the drone's protocol version, GO_TO_2 before 8 or START_TRAJECTORY_2 before 10, is ENOEXEC, as the firmware of that version knows no such number), group masks from ``hlCommander.groupmask``,
  refused with EBUSY while the supervisor blocks flight (not armed), and every
  command answered with the firmware's 4-byte reply ``[command, data[1],
  data[2], errno]``;
- flight: the drone flies its high-level setpoints in real time (take-off,
  the uploaded Poly4D pieces from memory, land), so its logged estimate
  follows the plan; the Kalman estimator's position and variance converge
  after a reset from on-board positioning (Lighthouse/Loco) or, for a drone
  positioned by motion capture, only from ``extpos`` packets; the battery
  voltage sags in flight.

A shared "radio" (:class:`Radio`) serves a whole fleet's packets at a bounded
rate, as one Crazyradio does, so a fresh connect of a fleet takes the time a
real one does and connect timeouts are tested rather than assumed.

Everything received is recorded (:attr:`EmulatedCrazyflie.events`). Faults
(:class:`Faults`): packet loss, reply delay, silence after n packets, a
smaller trajectory memory, a corrupted read-back, a drone standing on the wrong
spot, a low battery, refusing to arm, tumbled, no positioning, a link lost or a
drift off the plan some seconds into the trajectory. Sockets bind to 127.0.0.1
only.
"""
from __future__ import annotations

import ipaddress
import math
import random
import socket
import struct
import sys
import threading
import time
import zlib
from collections import deque
from dataclasses import dataclass, field, replace
from urllib.parse import urlparse

import numpy as np

from ...core.errors import ConfigError
from ..lab.radio import Clock
from ..lab.radio import emulated_broadcast_port
from ..lab.radio import radio_id as radio_id_of
from ..planning.compressed import CompressedError, decode
from ..planner import evaluate, go_to_piece
from ..planning.poly import PIECE_BYTES, PiecewisePoly, rest_to_rest

PROTOCOL_VERSION = 12
FIRMWARE_VERSION = "2025.02"
DEVICE_TYPE = "CF21"
LOOPBACK = "127.0.0.1"

PORT_CONSOLE, PORT_PARAM, PORT_COMMANDER, PORT_MEM, PORT_LOG, PORT_LOC = 0, 2, 3, 4, 5, 6
PORT_HL, PORT_SUPERVISOR, PORT_PLATFORM, PORT_LINK = 8, 9, 13, 15
MEM_TYPE_TRAJ = 0x12
EIO, ENOENT, E2BIG, ENOMEM, ENOEXEC, EEXIST, EBUSY, EINVAL = 5, 2, 7, 12, 8, 17, 16, 22
NUM_TRAJECTORY_DEFINITIONS = 10
#: stabilizer_types.h ControllerType_COUNT: auto-select, PID, Mellinger, INDI, Brescianini, Lee
CONTROLLER_TYPE_COUNT = 6
LOG_MAX_BLOCKS = 16
LOG_MAX_PAYLOAD = 26
EXTPOS_FRESH_S = 0.2                # an extpos older than this no longer positions the estimator
#: crtp_localization_service.c's extPosePackedItem and extPositionPackedItem: id, x y z (int16 mm)[, quat]
_POSE_PACKED_ITEM, _POSITION_PACKED_ITEM = struct.Struct("<BhhhI"), struct.Struct("<Bhhh")

# -- parameter and log types (the firmware's type bytes) ------------------------
PARAM_RONLY = 0x40
P_U8, P_U16, P_U32, P_I8, P_I16, P_I32, P_F = 0x08, 0x09, 0x0A, 0x00, 0x01, 0x02, 0x06
PARAM_FMT = {0x08: "<B", 0x09: "<H", 0x0A: "<I", 0x00: "<b", 0x01: "<h", 0x02: "<i", 0x03: "<q", 0x06: "<f",
             0x07: "<d", 0x05: "<e"}
L_U8, L_U16, L_U32, L_I8, L_I16, L_I32, L_F, L_FP16 = 1, 2, 3, 4, 5, 6, 7, 8
LOG_FMT = {1: "<B", 2: "<H", 3: "<I", 4: "<b", 5: "<h", 6: "<i", 7: "<f", 8: "<e"}

#: (group, name, type byte, default) of the firmware parameters a lab flight touches
CORE_PARAMS = (
    ("stabilizer", "estimator", P_U8, 1), ("stabilizer", "controller", P_U8, 1), ("stabilizer", "stop", P_U8, 0),
    ("commander", "enHighLevel", P_U8, 1),
    ("kalman", "resetEstimation", P_U8, 0), ("kalman", "initialX", P_F, 0.0), ("kalman", "initialY", P_F, 0.0),
    ("kalman", "initialZ", P_F, 0.0), ("kalman", "initialYaw", P_F, 0.0), ("kalman", "mNBaro", P_F, 2.0),
    ("kalman", "quadIsFlying", P_U8 | PARAM_RONLY, 0), ("kalman", "robustTdoa", P_U8, 0),
    ("locSrv", "extPosStdDev", P_F, 0.01), ("locSrv", "extQuatStdDev", P_F, 4.5e-3),
    ("hlCommander", "vtoff", P_F, 0.5), ("hlCommander", "vland", P_F, 0.2), ("hlCommander", "groupmask", P_U8, 0),
    ("supervisor", "stop", P_U8, 0), ("supervisor", "infdmp", P_U8, 0), ("supervisor", "prefltTimeout", P_U16, 30000),
    ("supervisor", "landedTimeout", P_U16, 3000),
    ("motorPowerSet", "enable", P_U8, 0), ("motorPowerSet", "m1", P_U16, 0), ("motorPowerSet", "m2", P_U16, 0),
    ("motorPowerSet", "m3", P_U16, 0), ("motorPowerSet", "m4", P_U16, 0), ("powerDist", "idleThrust", P_U32, 0),
    ("pm", "lowVoltage", P_F, 3.2), ("pm", "criticalLowVoltage", P_F, 3.0),
    # controller_mellinger.c's parameters with their defaults (CF_MASS: platform_defaults_cf2.h)
    ("ctrlMel", "kp_xy", P_F, 0.4), ("ctrlMel", "kd_xy", P_F, 0.2), ("ctrlMel", "ki_xy", P_F, 0.05),
    ("ctrlMel", "i_range_xy", P_F, 2.0), ("ctrlMel", "kp_z", P_F, 1.25), ("ctrlMel", "kd_z", P_F, 0.4),
    ("ctrlMel", "ki_z", P_F, 0.05), ("ctrlMel", "i_range_z", P_F, 0.4), ("ctrlMel", "mass", P_F, 0.027),
    ("ctrlMel", "massThrust", P_F, 132000.0), ("ctrlMel", "kR_xy", P_F, 70000.0), ("ctrlMel", "kR_z", P_F, 60000.0),
    ("ctrlMel", "kw_xy", P_F, 20000.0), ("ctrlMel", "kw_z", P_F, 12000.0), ("ctrlMel", "ki_m_xy", P_F, 0.0),
    ("ctrlMel", "ki_m_z", P_F, 500.0), ("ctrlMel", "kd_omega_rp", P_F, 200.0), ("ctrlMel", "i_range_m_xy", P_F, 1.0),
    ("ctrlMel", "i_range_m_z", P_F, 1500.0), ("posCtlPid", "xKp", P_F, 2.0), ("posCtlPid", "yKp", P_F, 2.0),
    ("posCtlPid", "zKp", P_F, 2.0), ("posCtlPid", "thrustBase", P_U16, 36000),
    ("motion", "disable", P_U8, 0), ("lighthouse", "method", P_U8, 1), ("lighthouse", "systemType", P_U8, 2),
    ("deck", "bcLighthouse4", P_U8 | PARAM_RONLY, 1), ("deck", "bcFlow2", P_U8 | PARAM_RONLY, 0),
    ("firmware", "revision0", P_U32 | PARAM_RONLY, 0x2A18FC29), ("firmware", "revision1", P_U16 | PARAM_RONLY, 0),
    ("firmware", "modified", P_U8 | PARAM_RONLY, 0), ("cpu", "flash", P_U16 | PARAM_RONLY, 1024),
    ("cpu", "id0", P_U32 | PARAM_RONLY, 0x00390027),
)
#: (group, name, type) of the firmware log variables a lab flight reads (values are live)
CORE_LOGS = (
    ("stateEstimate", "x", L_F), ("stateEstimate", "y", L_F), ("stateEstimate", "z", L_F),
    ("stateEstimate", "vx", L_F), ("stateEstimate", "vy", L_F), ("stateEstimate", "vz", L_F),
    ("stateEstimate", "roll", L_F), ("stateEstimate", "pitch", L_F), ("stateEstimate", "yaw", L_F),
    ("kalman", "varPX", L_F), ("kalman", "varPY", L_F), ("kalman", "varPZ", L_F),
    ("kalman", "stateX", L_F), ("kalman", "stateY", L_F), ("kalman", "stateZ", L_F),
    ("pm", "vbat", L_F), ("pm", "vbatMV", L_U16), ("pm", "state", L_I8), ("pm", "batteryLevel", L_U8),
    ("supervisor", "info", L_U16), ("sys", "canfly", L_U8), ("sys", "isFlying", L_U8), ("sys", "isTumbled", L_U8),
    ("ctrltarget", "x", L_F), ("ctrltarget", "y", L_F), ("ctrltarget", "z", L_F),
    ("radio", "rssi", L_U8), ("radio", "isConnected", L_U8),
)
#: the real TOCs' sizes (firmware 2025: about 420 parameters and 700 log variables)
PARAM_TOC_SIZE, LOG_TOC_SIZE = 420, 700

# high-level commander commands
HL_SET_GROUP_MASK, HL_TAKEOFF, HL_LAND, HL_STOP, HL_GO_TO, HL_START_TRAJECTORY, HL_DEFINE_TRAJECTORY = 0, 1, 2, 3, 4, 5, 6
HL_TAKEOFF_2, HL_LAND_2, HL_GO_TO_2, HL_START_TRAJECTORY_2 = 7, 8, 12, 13
HL_SPIRAL = 11
#: the protocol version whose firmware first knows a command (crtp.h's CRTP_PROTOCOL_VERSION when it came:
#: spiral and go_to2 with 8, start_trajectory2 with 10); a firmware of an older version has no such case in
#: crtp_commander_high_level.c's handleCommand, so the command is ENOEXEC. The emulator's own table, from the
#: firmware's history, not the tool's (lab/radio.py HL_SINCE), so the two are checked against each other
COMMAND_SINCE = {HL_SPIRAL: 8, HL_GO_TO_2: 8, HL_START_TRAJECTORY_2: 10}
TRAJ_POLY4D, TRAJ_POLY4D_COMPRESSED = 0, 1

# supervisor bitfield (firmware supervisor.c / cflib Supervisor)
SV_CAN_BE_ARMED, SV_IS_ARMED, SV_AUTO_ARMED, SV_CAN_FLY, SV_IS_FLYING, SV_TUMBLED, SV_LOCKED, SV_CRASHED = range(8)
SV_HL_ACTIVE, SV_HL_FINISHED, SV_HL_DISABLED = 8, 9, 10


def _filler(kind: str, n: int, core: tuple) -> tuple:
    """Entries in groups no lab flight reads, so the TOC has the firmware's size."""
    groups = ("imu_sensors", "health", "sound", "ring", "usd", "lps", "activeMarker", "colAv", "flightmode",
              "pid_rate", "pid_attitude", "ctrlINDI", "ctrlBrescianini", "tdoaEngine", "ext_pos", "gyro", "acc",
              "baro", "mag", "motor", "pwm", "stabilizer_ext", "range", "outlierf", "lhFlasher", "crtp")
    out = []
    for i in range(n - len(core)):
        g = groups[i % len(groups)]
        if kind == "param":
            out.append((g, f"p{i // len(groups):02d}", (P_F, P_U8, P_U16, P_I16)[i % 4], 0))
        else:
            out.append((g, f"v{i // len(groups):02d}", (L_F, L_U8, L_U16, L_I16, L_FP16)[i % 5]))
    return tuple(out)


@dataclass
class Faults:
    """Fault injection (all off by default).

    Link: ``loss`` drops each received packet with that probability; ``delay``
    seconds before every reply; ``silent_after`` n packets the drone stops
    answering; ``memory_size`` bytes of trajectory memory; ``corrupt_readback``
    flips a bit in every memory read reply that covers byte ``corrupt_address``.
    Drone: ``standing_offset`` metres from its fleet file's ``initial_position``
    (the wrong spot); ``battery`` volts; ``refuse_arming``; ``tumbled``;
    ``no_positioning`` (the estimator never converges); in flight,
    ``link_lost_after`` / ``drift_after`` seconds after its trajectory starts
    the drone goes silent / drifts off at ``drift_speed`` m/s; ``supervisor_after``
    seconds after it its supervisor reports ``supervisor_fault``: ``tumbled``
    (the tumble detector: it stops following setpoints and drops), ``crashed``
    (tumbled in flight: motors off, as the firmware's crashed state) or
    ``locked`` (as after an emergency stop)."""

    loss: float = 0.0
    delay: float = 0.0
    silent_after: int | None = None
    memory_size: int = 4096
    corrupt_readback: bool = False
    corrupt_address: int = 100
    seed: int = 0
    standing_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    battery: float = 4.15
    refuse_arming: bool = False
    tumbled: bool = False
    no_positioning: bool = False
    link_lost_after: float | None = None
    drift_after: float | None = None
    drift_speed: float = 0.5
    supervisor_after: float | None = None
    supervisor_fault: str = "tumbled"
    #: a gust: ``push_after`` seconds after the drone's first high-level command in the air (its
    #: trajectory's start, or the closed loop's first go_to) its body is pushed ``push`` metres off its
    #: setpoint; the on-board controller flies it back (time constant :data:`PUSH_RECOVERY_S`)
    push_after: float | None = None
    push: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: a firmware build that runs this controller whatever ``stabilizer.controller`` is told (None: it obeys)
    controller_fixed: int | None = None
    #: a failing battery: ``battery_after`` seconds after the drone's first high-level command in the
    #: air (as ``push_after``) its cell reads ``battery_low`` volts under the motors' load (sagging
    #: from then on as a cell near its end does; at rest it reads the sag higher)
    battery_after: float | None = None
    battery_low: float = 3.5
    #: a lagging drone (a weak motor): ``weak_after`` seconds after its first high-level command in the
    #: air its body moves at only ``weak`` of its setpoint's velocity, closing on the setpoint with time
    #: constant :data:`WEAK_CATCHUP_S` (so it trails a moving setpoint and holds a still one)
    weak_after: float | None = None
    weak: float = 0.5
    #: a drifting estimate (a flow deck's, or a positioning system's bias): ``estimate_drift_after``
    #: seconds after the first command in the air the positions its estimator fuses walk away from the
    #: truth at ``estimate_drift_speed`` m/s along x; the controller flies the estimate onto the
    #: setpoint, so the body goes the other way while the estimate looks on track
    estimate_drift_after: float | None = None
    estimate_drift_speed: float = 0.05
    #: its clock's rate against wall time: the log packets' millisecond stamps advance this many ms a
    #: real ms (a software-in-the-loop firmware starved of CPU ran at 0.88-0.93)
    clock_rate: float = 1.0

    def __post_init__(self):
        if not 0 <= self.loss < 1:
            raise ConfigError("loss", self.loss, "a probability in [0, 1)")
        if not 0 <= self.delay <= 5:
            raise ConfigError("delay", self.delay, "seconds in [0, 5]")
        if self.silent_after is not None and self.silent_after < 0:
            raise ConfigError("silent_after", self.silent_after, "null or an integer >= 0")
        if not 0 < self.memory_size <= 1 << 20:
            raise ConfigError("memory_size", self.memory_size, "bytes in (0, 1048576]")
        if not 2.5 <= self.battery <= 4.3:
            raise ConfigError("battery", self.battery, "volts in [2.5, 4.3] (a 1S LiPo)")
        if self.controller_fixed is not None and not 1 <= int(self.controller_fixed) < CONTROLLER_TYPE_COUNT:
            raise ConfigError("controller_fixed", self.controller_fixed,
                              f"null or a controller type in [1, {CONTROLLER_TYPE_COUNT - 1}] (1 PID, 2 Mellinger)")
        if not 0.5 <= self.clock_rate <= 2.0:
            raise ConfigError("clock_rate", self.clock_rate, "a clock rate in [0.5, 2] (drone seconds per wall second)")
        if self.supervisor_fault not in ("tumbled", "crashed", "locked"):
            raise ConfigError("supervisor_fault", self.supervisor_fault, "tumbled, crashed or locked")
        if not 0 < self.weak <= 1:
            raise ConfigError("weak", self.weak, "a fraction in (0, 1] of the setpoint's velocity")
        if not 0 <= self.estimate_drift_speed <= 1:
            raise ConfigError("estimate_drift_speed", self.estimate_drift_speed, "m/s in [0, 1]")
        if not 2.5 <= self.battery_low <= 4.3:
            raise ConfigError("battery_low", self.battery_low, "volts in [2.5, 4.3] (a 1S LiPo under load)")
        for k in ("link_lost_after", "drift_after", "supervisor_after", "battery_after", "weak_after",
                  "estimate_drift_after"):
            v = getattr(self, k)
            if v is not None and not v >= 0:
                raise ConfigError(k, v, "null or seconds >= 0 after the trajectory starts")
        self.standing_offset = tuple(float(v) for v in self.standing_offset)


#: volts a cell reads lower under the motors' load (hover)
SAG_V = 0.35
#: s: a weak drone's body closes on its setpoint with this time constant (beside its share of the velocity)
WEAK_CATCHUP_S = 2.0


@dataclass
class Event:
    t: float
    kind: str
    data: dict = field(default_factory=dict)


def parse_udp_uri(uri: str) -> tuple[str, int]:
    u = urlparse(uri)
    if u.scheme != "udp" or u.port is None:
        raise ConfigError("uri", uri, "udp://127.0.0.1:PORT (the emulator serves loopback UDP only)")
    host = LOOPBACK if u.hostname == "localhost" else u.hostname
    try:
        loop = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loop = False
    if not loop:
        raise ConfigError("uri", uri, "a loopback address (127.0.0.1, or 127.0.0.R for emulated radio R): the "
                                      "emulator never listens beyond it")
    return host, int(u.port)


class Radio:
    """One Crazyradio's worth of round trips, shared by the drones that use it:
    each request waits for its slot at ``rate`` packets per second (None: no limit)."""

    def __init__(self, rate: float | None = None):
        if rate is not None and not rate > 0:
            raise ConfigError("rate", rate, "packets per second > 0, or null for no limit")
        self.rate = rate
        self._lock = threading.Lock()
        self._next = 0.0

    def slot(self, arrived: float | None = None) -> float:
        """Wait for this packet's slot; returns when it is on air (monotonic s).
        ``arrived``: when the packet reached the radio, if known (the kernel's
        timestamp), else now."""
        now = time.monotonic()
        start = now if arrived is None else min(arrived, now)
        if self.rate is None:
            return start
        with self._lock:
            self._next = max(self._next, start) + 1.0 / self.rate
            on_air = self._next
        if on_air > now:
            time.sleep(on_air - now)
        return on_air


#: seconds of the on-board controller's recovery from a push (its position loop: about 1 s to 95 %)
PUSH_RECOVERY_S = 0.3


class EmulatedCrazyflie:
    """One emulated Crazyflie serving ``udp://127.0.0.1:port`` in background threads.

    ``standing`` is where it stands (metres; a fleet's ``initial_position`` plus
    ``faults.standing_offset``); ``positioning`` is ``"onboard"`` (Lighthouse or
    Loco: the estimator converges by itself) or ``"extpos"`` (motion capture: it
    converges only from extpos packets)."""

    SIM_RATE = 100.0

    def __init__(self, name: str, port: int | None, faults: Faults | None = None, *,
                 standing=(0.0, 0.0, 0.0), positioning: str = "onboard", radio: Radio | None = None,
                 param_toc_size: int = PARAM_TOC_SIZE, log_toc_size: int = LOG_TOC_SIZE,
                 without_params: tuple[str, ...] = (), clock: Clock | None = None, radio_id: int | None = None,
                 host: str = LOOPBACK, without_logs: tuple[str, ...] = (), protocol_version: int = PROTOCOL_VERSION):
        if positioning not in ("onboard", "extpos"):
            raise ConfigError("positioning", positioning, "onboard or extpos")
        self.name, self.port, self.host = name, None if port is None else int(port), host
        #: the id it takes from packed localization packets (its radio address's last byte; None: none)
        self.radio_id = radio_id
        #: its time: real, or a simulated clock that steps it (:meth:`tick`; ``port`` None: no socket, no threads)
        self.clock = clock or Clock()
        self.faults = replace(faults) if faults else Faults()      # its own copy: in-flight faults change it
        self.positioning = positioning
        self.radio = radio or Radio(None)
        self.memory = bytearray(self.faults.memory_size)
        core = tuple(e for e in CORE_PARAMS if f"{e[0]}.{e[1]}" not in without_params)   # e.g. a newer firmware
        self.param_toc = core + _filler("param", param_toc_size, core)
        # a group ("pm") or variables ("pm.vbat") this firmware lacks: software in the loop has no power management
        logs = tuple(e for e in CORE_LOGS if e[0] not in without_logs and f"{e[0]}.{e[1]}" not in without_logs)
        self.log_toc = logs + _filler("log", log_toc_size, logs)
        if not 1 <= int(protocol_version) <= 20:
            raise ConfigError("protocol_version", protocol_version, "a CRTP protocol version in [1, 20]")
        #: CRTP protocol version it reports; below 12 it has no supervisor port (arming on the platform port)
        self.protocol_version = int(protocol_version)
        self.params = {f"{g}.{n}": d for g, n, _, d in self.param_toc}
        #: the controller running (stabilizer_types.h: 1 PID, the firmware's default, 2 Mellinger, ...)
        self._controller = 1 if self.faults.controller_fixed is None else int(self.faults.controller_fixed)
        if "stabilizer.controller" in self.params:
            self.params["stabilizer.controller"] = self._controller
        self.events: list[Event] = []
        self.trajectories: dict[int, dict] = {}
        self.errors: list[str] = []
        self.received = 0
        self.param_reads = 0                      # parameter value requests (channel 1)
        self.toc_items = 0                        # table-of-contents entries served (TOC item requests)
        self.toc_served: set[tuple[int, int]] = set()   # distinct (port, index) served: a resent request counts once
        self.echoes = 0                           # link echo requests (cflib's latency pings)
        self.dropped = 0
        self.hl_replies: list[tuple[int, int]] = []
        self._rng = random.Random(self.faults.seed * 1_000_003 + (self.port or zlib.crc32(name.encode())))
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._last_sim = 0.0
        self._t0 = self.clock.monotonic()
        self._addr = None
        # physical state
        self.true_pos = np.asarray(standing, dtype=np.float64) + np.asarray(self.faults.standing_offset)
        self.true_vel = np.zeros(3)
        self.estimate = np.zeros(3)
        self.variance = np.array([1e4, 1e4, 1.0])
        self._extpos: tuple[float, np.ndarray] | None = None
        self.extpos_received = 0
        self.vbat = float(self.faults.battery)
        self.flying = False
        self._t_flying: float | None = None        # when the motors last ran above idle (supervisor.c)
        self.has_flown = False                # it left the ground at least once (a "landed" drone did)
        self.armed = False
        self.crashed = False
        self.locked = False
        self._t_armed = 0.0
        self._flown_since_arming = False
        self._plan: dict | None = None            # current high-level setpoint generator
        self._traj_started: float | None = None
        self._battery_failed = False          # Faults.battery_after has come: it reads battery_low from then on
        self._weak_pos: np.ndarray | None = None   # where a weak drone's body aims (None: at its setpoint)
        self._estimate_bias = np.zeros(3)     # the fused positions' walk away from the truth
        self._traj_finished = False
        self._silent = False
        self._drift = np.zeros(3)
        self._push = np.zeros(3)                  # a gust's displacement, decaying as the controller recovers
        self.go_tos = 0                           # go_to commands taken (not recorded one by one: 5 a second)
        self._logs: dict[int, dict] = {}
        self._reset_estimator()
        self._sock = self._thread = self._sim = None
        #: where this drone's radio's broadcast copies come from (:class:`EmulatedBroadcast`): no reply, no slot
        self.broadcast_from = None
        #: when each broadcast copy forwarded to this drone went on air at its radio (clock seconds), in order
        self.air_times: deque = deque()
        #: the longest this emulator took to handle a broadcast copy after it went on air (s): its own lag
        self.broadcast_lag = 0.0
        self._packet_time = threading.local()
        if self.port is None:
            return
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((self.host, self.port))
        except OSError as e:
            self._sock.close()
            raise ConfigError("port", self.port, f"a free UDP port on {self.host} ({e}; another emulator may hold it: "
                                                 f"a 'drake-mfc emulate' or 'upload --emulate' still running, or a "
                                                 f"software-in-the-loop firmware; 'ss -ulpn | grep :{self.port}' "
                                                 "names the process)") from None
        self._sock.settimeout(0.5)                  # close() wakes it sooner (a datagram to itself)
        self._thread = threading.Thread(target=self._serve, name=f"emulated-{name}", daemon=True)
        self._sim = threading.Thread(target=self._simulate, name=f"emulated-{name}-sim", daemon=True)

    @property
    def uri(self) -> str:
        return f"udp://{self.host}:{self.port}" if self.port is not None else f"twin://{self.name}"

    def now(self) -> float:
        """Seconds since this drone started; while it handles a broadcast copy, the
        moment that copy went on air: every drone of a radio hears a copy at once, and
        the firmware acts on it within its CRTP task's millisecond, so the emulator's
        own scheduling lag on a loaded host (how long its thread for this drone took
        to get to the copy: :attr:`broadcast_lag`) is not the drone's."""
        t = getattr(self._packet_time, "t", None)
        return t if t is not None else self.clock.monotonic() - self._t0

    def start(self, simulate: bool = True) -> "EmulatedCrazyflie":
        """Serve its socket; with ``simulate`` step its firmware in a thread of its own,
        else whoever started it calls :meth:`sim_step` (:class:`EmulatedFleet`: one
        thread for all its drones)."""
        if self._thread is not None and not self._thread.is_alive() and not self._stop.is_set():
            self._last_sim = self.now()
            self._thread.start()
            if simulate:
                self._sim.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread.is_alive():
            try:
                self._sock.sendto(b"", (self.host, self.port))       # wakes the serve loop's wait
            except OSError:
                pass
        for th in (self._thread, self._sim):
            if th is not None and th.is_alive():
                th.join(timeout=2)
        if self._sock is not None:
            self._sock.close()

    def record(self, kind: str, **data) -> None:
        with self._lock:
            self.events.append(Event(round(self.now(), 4), kind, data))

    def kinds(self) -> list[str]:
        with self._lock:
            return [e.kind for e in self.events]

    def supervisor_bits(self) -> int:
        with self._lock:
            ok = not (self.faults.tumbled or self.locked or self.crashed)
            bits = 0
            bits |= (ok and not self.armed) << SV_CAN_BE_ARMED
            bits |= self.armed << SV_IS_ARMED
            bits |= (ok and self.armed) << SV_CAN_FLY
            bits |= self.reports_flying() << SV_IS_FLYING
            bits |= bool(self.faults.tumbled) << SV_TUMBLED
            bits |= self.locked << SV_LOCKED
            bits |= self.crashed << SV_CRASHED
            bits |= (self._plan is not None) << SV_HL_ACTIVE
            bits |= self._traj_finished << SV_HL_FINISHED
            bits |= (self._plan is None) << SV_HL_DISABLED
            return bits

    def reports_flying(self) -> bool:
        """supervisor.c's isFlyingCheck: flying while the motors run above idle and for
        ``supervisor.landedTimeout`` ms after they last did."""
        if self.flying:
            return True
        t = self._t_flying
        return t is not None and self.now() - t < self.params["supervisor.landedTimeout"] / 1000.0

    def summary(self) -> dict:
        """What this drone received and did, for reports and tests."""
        with self._lock:
            ev = list(self.events)
            state = ("crashed" if self.crashed else "flying" if self.flying else "landed" if self.has_flown
                     else "on the ground (never took off)")
            counts: dict[str, int] = {}
            for e in ev:
                counts[e.kind] = counts.get(e.kind, 0) + 1
            if self.go_tos:
                counts["go_to"] = self.go_tos                # counted, not recorded one by one
            return {"name": self.name, "uri": self.uri, "packets": self.received, "dropped": self.dropped,
                    "toc_items": self.toc_items, "broadcast_lag_ms": round(1000 * self.broadcast_lag, 2),
                    "extpos_received": self.extpos_received,
                    "state": state, "armed": self.armed, "events": counts, "trajectories": dict(self.trajectories),
                    "position": [round(float(v), 4) for v in self.true_pos], "vbat": round(self.vbat, 3),
                    "errors": list(self.errors)}

    # -- the estimator, the flight and the battery --------------------------
    def _reset_estimator(self) -> None:
        p = self.params
        self.estimate = np.array([p["kalman.initialX"], p["kalman.initialY"], p["kalman.initialZ"]], dtype=float)
        self.variance = np.array([1e4, 1e4, 1.0])     # firmware stdDevInitialPosition_xy 100, _z 1

    def _measurement(self, now: float):
        if self.faults.no_positioning:
            return None
        if self.positioning == "onboard":
            return self.true_pos
        if self._extpos is not None and now - self._extpos[0] < EXTPOS_FRESH_S:
            return self._extpos[1]
        return None

    def _setpoint(self, now: float):
        """Position and velocity the high-level commander asks for, or None (idle)."""
        sp = self._goal(now)
        return None if sp is None else sp[:2]

    def _goal(self, now: float):
        """The planner's current goal (planner.c ``plan_current_goal``): position, velocity and
        acceleration of what it flies now (after a piece's end: its end point at rest), or None (idle)."""
        plan = self._plan
        if plan is None:
            return None
        kind, t = plan["kind"], now - plan["t0"]
        zero = np.zeros(3)
        if kind in ("takeoff", "land", "hover"):
            if kind == "hover":
                return plan["to"], zero, zero
            d, span = plan["duration"], plan["to"] - plan["from"]
            if t >= d:
                self._plan = {"kind": "hover", "t0": now, "to": plan["to"]}
                return plan["to"], zero, zero
            u = t / d
            return (plan["from"] + float(rest_to_rest(u)) * span, float(rest_to_rest(u, 1)) / d * span,
                    float(rest_to_rest(u, 2)) / d ** 2 * span)
        if kind == "goto":
            # one 7th-order piece from the goal at the command (planner.c plan_go_to_from)
            if t >= plan["duration"]:
                self._plan = {"kind": "hover", "t0": now, "to": plan["to"]}
                self._traj_finished = True
                return plan["to"], zero, zero
            p, v, a = evaluate(plan["coeffs"], plan["duration"], t)
            return p[0], v[0], a[0]
        # trajectory: Poly4D pieces from memory, time scaled
        ts = plan["timescale"]
        tt = t / ts
        poly, shift = plan["poly"], plan["shift"]
        if tt >= poly.duration:
            end = poly.at(poly.duration)[:3] + shift
            self._plan = {"kind": "hover", "t0": now, "to": end}
            self._traj_finished = True
            return end, zero, zero
        return poly.at(tt)[:3] + shift, poly.at(tt, 1)[:3] / ts, poly.at(tt, 2)[:3] / ts ** 2

    def _step(self, now: float, dt: float) -> None:
        with self._lock:
            if self.flying:
                self._flown_since_arming = True
            timeout = self.params["supervisor.prefltTimeout"] / 1000.0      # the firmware's parameter (ms)
            if self.armed and not self._flown_since_arming and now - self._t_armed > timeout:
                self.armed = False
                self._plan = None                  # crtpCommanderBlock(!canFly): the planner is stopped
                self.record("disarmed", why=f"preflight timeout (armed {timeout:g} s without take-off)")
            held = self._motor_override()
            after = self.faults.supervisor_after
            if after is not None and self._traj_started is not None and now - self._traj_started > after:
                self.faults.supervisor_after = None                          # once
                self.record("supervisor", state=self.faults.supervisor_fault)
                if self.faults.supervisor_fault == "locked":
                    self._emergency_stop()
                else:
                    self.faults.tumbled = True
                    self.crashed = self.faults.supervisor_fault == "crashed"
            sp = self._setpoint(now)
            body_before = self.true_pos
            if held is not None:
                # motorPowerSet overrides the controller's outputs (motors.c motorsSetRatio): the model flies
                # no fixed-output lift, so the body stays where it is and drops while the outputs are zero; the
                # supervisor counts it as flying only while an output exceeds the idle thrust (isFlyingCheck)
                if max(held) == 0:
                    self.true_pos = np.array([self.true_pos[0], self.true_pos[1], 0.0])
                self.true_vel = np.zeros(3)
                self.flying = max(held) > self.params["powerDist.idleThrust"]
                self.has_flown |= self.true_pos[2] > 0.02
            elif sp is not None and self.armed and not self.faults.tumbled and not self.crashed:
                pos, vel = sp
                if self._traj_started is not None and self.faults.drift_after is not None \
                        and now - self._traj_started > self.faults.drift_after:
                    self._drift += np.array([1.0, 0.0, 0.0]) * self.faults.drift_speed * dt
                self._maybe_pushed(now, dt)
                target = self._weakened(pos + self._drift, vel, now, dt) + self._push
                # the on-board controller flies the estimate onto the setpoint: the body follows it
                err = self.estimate - self.true_pos
                self.true_vel = vel
                body = target - err
                self.true_pos = np.array([body[0], body[1], max(0.0, body[2])])     # not through the floor
                self.flying = self.true_pos[2] > 0.02 or self.flying and self._plan is not None
                self.has_flown |= self.flying
            elif self.flying:
                # motors off in the air: the drone drops
                self.true_pos = np.array([self.true_pos[0], self.true_pos[1], 0.0])
                self.true_vel = np.zeros(3)
                if sp is None and self._plan is None and self.true_pos[2] <= 0.0:
                    self.flying = False
            if self.flying:
                self._t_flying = now
            # the Kalman filter's prediction: the IMU sees the body move, so the estimate moves with it
            # (without it, the estimate of a moving drone only chased its position measurements, and with a
            # motion-capture stream's latency the controller's answer to that lag ran away)
            self.estimate = self.estimate + (self.true_pos - body_before)
            meas = self._measurement(now)
            if self._fault_due(self.faults.estimate_drift_after, now):
                self._estimate_bias = self._estimate_bias + np.array([self.faults.estimate_drift_speed, 0, 0]) * dt
            if meas is not None:
                meas = np.asarray(meas) + self._estimate_bias
            a = 1.0 - math.exp(-dt / 0.15)
            if meas is not None:
                self.variance = 1e-6 + (self.variance - 1e-6) * math.exp(-dt / 0.08)
                self.estimate = self.estimate + a * (np.asarray(meas) - self.estimate)
            else:
                self.variance = self.variance + 0.02 * dt
            self.vbat = self._battery(now)

    def _weakened(self, target: np.ndarray, vel: np.ndarray, now: float, dt: float) -> np.ndarray:
        """Where the body flies: ``target``, or (a weak motor, :attr:`Faults.weak_after`) a point moving at
        ``weak`` of the setpoint's velocity ``vel`` and closing on ``target`` with :data:`WEAK_CATCHUP_S`."""
        if self._weak_pos is None and not self._fault_due(self.faults.weak_after, now):
            return target
        if self._weak_pos is None:
            self._weak_pos = np.asarray(target, dtype=float).copy()
            self.record("weak motor", fraction=self.faults.weak)
        self._weak_pos = self._weak_pos + (self.faults.weak * np.asarray(vel) + (target - self._weak_pos)
                                           / WEAK_CATCHUP_S) * dt
        return self._weak_pos

    def _battery(self, now: float) -> float:
        """``pm.vbat``: the cell's voltage, 0.35 V lower under the motors' load; after
        :attr:`Faults.battery_after` it reads ``battery_low`` in the air."""
        sag = SAG_V if self.flying else 0.0
        if not self._battery_failed and self._fault_due(self.faults.battery_after, now):
            self._battery_failed = True
            self.record("battery failing", volts=self.faults.battery_low)
        if self._battery_failed:
            return float(self.faults.battery_low + SAG_V - sag)
        return float(self.faults.battery - sag)

    def _fault_due(self, after: float | None, now: float) -> bool:
        """Whether a fault set ``after`` seconds past the first high-level command in the air is due."""
        return after is not None and self._traj_started is not None and now - self._traj_started >= after

    def _maybe_pushed(self, now: float, dt: float) -> None:
        """A gust (:attr:`Faults.push_after`): the body pushed off its setpoint at once, then flown back."""
        after = self.faults.push_after
        if after is not None and self._traj_started is not None and now - self._traj_started >= after:
            self.faults.push_after = None                                    # once
            self._push = np.asarray(self.faults.push, dtype=float).copy()
            self.record("pushed", by=[round(float(v), 3) for v in self._push])
        elif self._push.any():
            self._push = self._push * math.exp(-dt / PUSH_RECOVERY_S)
            if float(np.abs(self._push).max()) < 1e-4:
                self._push = np.zeros(3)

    def _motor_override(self) -> tuple[int, int, int, int] | None:
        """The motors' outputs while ``motorPowerSet.enable`` overrides the controller (1: m1..m4;
        2 and 3: m1 to all four), else None."""
        p = self.params
        mode = int(p["motorPowerSet.enable"])
        if mode == 0:
            return None
        m = tuple(int(p[f"motorPowerSet.m{i}"]) for i in range(1, 5))
        return m if mode == 1 else (m[0],) * 4

    def _log_values(self, now: float) -> dict[str, float]:
        """The live log variables at ``now`` (any other variable logs 0)."""
        e, v, sp, bits = self.estimate, self.variance, self._setpoint(now), self.supervisor_bits()
        table = {
            "stateEstimate.x": e[0], "stateEstimate.y": e[1], "stateEstimate.z": e[2],
            "stateEstimate.vx": self.true_vel[0], "stateEstimate.vy": self.true_vel[1],
            "stateEstimate.vz": self.true_vel[2],
            "kalman.varPX": v[0], "kalman.varPY": v[1], "kalman.varPZ": v[2],
            "kalman.stateX": e[0], "kalman.stateY": e[1], "kalman.stateZ": e[2],
            "pm.vbat": self.vbat, "pm.vbatMV": int(self.vbat * 1000),
            "pm.state": 3 if self.vbat < 3.1 else 0,
            "pm.batteryLevel": int(max(0, min(100, (self.vbat - 3.0) / 1.2 * 100))),
            "supervisor.info": bits, "sys.canfly": (bits >> SV_CAN_FLY) & 1,
            "sys.isFlying": int(self.reports_flying()), "sys.isTumbled": int(self.faults.tumbled),
            "radio.rssi": 40, "radio.isConnected": 1,
        }
        if sp is not None:
            table.update({"ctrltarget.x": sp[0][0], "ctrltarget.y": sp[0][1], "ctrltarget.z": sp[0][2]})
        return table

    def tick(self, now: float, dt: float) -> list[bytes]:
        """One step of the firmware at ``now``: the flight, the link-lost fault, and
        the log data packets due (none while silent or before anyone connected)."""
        self._step(now, dt)
        lost = self.faults.link_lost_after
        if lost is not None and self._traj_started is not None and now - self._traj_started > lost:
            if not self._silent:
                self.record("link_lost")
            self._silent = True
        if self._silent or self._addr is None:
            return []
        with self._lock:
            due = [(bid, b) for bid, b in self._logs.items() if b["running"] and now >= b["next"]]
            packets = []
            values = self._log_values(now) if due else {}
            for bid, b in due:
                b["next"] = max(b["next"] + b["period"], now)
                ts = int(now * 1000 * self.faults.clock_rate) & 0xFFFFFF      # the firmware's own clock
                body = bytes([bid]) + struct.pack("<I", ts)[:3]
                for vid, fetch in b["vars"]:
                    g, n, _ = self.log_toc[vid]
                    val = values.get(f"{g}.{n}", 0)
                    fmt = LOG_FMT[fetch]
                    body += struct.pack(fmt, float(val) if fmt in ("<f", "<e") else int(val))
                packets.append(self._pk(PORT_LOG, 2, body))
        return packets

    def _simulate(self) -> None:
        dt = 1.0 / self.SIM_RATE
        while not self._stop.wait(dt):
            self.sim_step()

    def sim_step(self) -> None:
        """One step of the firmware since the last, and the log packets it sends."""
        now = self.now()
        packets = self.tick(now, now - self._last_sim)
        self._last_sim = now
        for p in packets:
            try:
                self._sock.sendto(p, self._addr)
            except OSError:
                pass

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
            air = None
            if addr == self.broadcast_from:
                try:
                    air = self.air_times.popleft()
                except IndexError:
                    pass
            self.received += 1
            f = self.faults
            if self._silent or (f.silent_after is not None and self.received > f.silent_after):
                continue
            if f.loss and self._rng.random() < f.loss:
                self.dropped += 1
                continue
            if addr != self.broadcast_from:                 # a broadcast copy took its one slot at the radio
                self.radio.slot()
                self._addr = addr
            if air is not None:
                self.broadcast_lag = max(self.broadcast_lag, self.clock.monotonic() - air)
                self._packet_time.t = air - self._t0
            try:
                replies = self._handle(data[0], bytes(data[1:]))
            except (struct.error, IndexError, ValueError) as e:
                self.errors.append(f"malformed packet {data.hex()}: {e}")
                continue
            finally:
                self._packet_time.t = None
            if addr == self.broadcast_from:                 # no acknowledgement for the broadcast address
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
        """The replies to one CRTP packet, by port (:data:`SUBSYSTEMS`)."""
        if header == 0xFF:                                   # null packet (cflib's scan probe)
            return [b"\xff"]
        port, ch = (header >> 4) & 0x0F, header & 0x03
        if port == PORT_LINK:
            return self._link(ch, d)
        if port == PORT_PLATFORM:
            return self._platform(ch, d)
        handler = self.SUBSYSTEMS.get(port)
        if handler is None:
            return []
        with self._lock:                                     # the state the simulation thread also steps
            return handler(self, ch, d) or []

    def _link(self, ch: int, d: bytes) -> list[bytes]:
        if ch == 0:                                          # echo (cflib's latency pings)
            self.echoes += 1
            return [self._pk(PORT_LINK, 0, d)]
        if ch == 1:
            return [self._pk(PORT_LINK, 1, b"Bitcraze Crazyflie")]
        return []

    def _platform(self, ch: int, d: bytes) -> list[bytes]:
        if ch == 0 and len(d) >= 2 and d[0] == 1 and self.protocol_version < 12:
            # platformservice.c before protocol 12: PLATFORM_REQUEST_ARMING on the command channel, no reply
            self._arming_request(bool(d[1]))
            return []
        if ch != 1 or not d:
            return []
        if d[0] == 0:
            return [self._pk(PORT_PLATFORM, 1, bytes([0]) + struct.pack("<i", self.protocol_version))]
        if d[0] == 1:
            return [self._pk(PORT_PLATFORM, 1, bytes([1]) + FIRMWARE_VERSION.encode()[:29])]
        if d[0] == 2:
            return [self._pk(PORT_PLATFORM, 1, bytes([2]) + DEVICE_TYPE.encode()[:29])]
        return []

    # -- tables of contents ---------------------------------------------------
    @staticmethod
    def _toc_crc(entries) -> int:
        return zlib.crc32(repr([e[:3] for e in entries]).encode())

    def _toc(self, port: int, entries, d: bytes) -> list[bytes]:
        if d[0] == 3:                                        # TOC info v2: count, crc, (log: max packets, ops)
            extra = bytes([LOG_MAX_BLOCKS, 128]) if port == PORT_LOG else b""
            return [self._pk(port, 0, bytes([3]) + struct.pack("<HI", len(entries), self._toc_crc(entries)) + extra)]
        if d[0] == 2:                                        # TOC item v2
            i = struct.unpack("<H", d[1:3])[0]
            if i >= len(entries):
                return []
            g, n, t = entries[i][:3]
            self.toc_items += 1
            self.toc_served.add((port, i))
            return [self._pk(port, 0, bytes([2]) + d[1:3] + bytes([t]) + g.encode() + b"\0" + n.encode() + b"\0")]
        return []

    # -- parameters -----------------------------------------------------------
    def _param(self, ch: int, d: bytes) -> list[bytes]:
        if ch == 0:
            return self._toc(PORT_PARAM, self.param_toc, d)
        if ch not in (1, 2):
            return []
        i = struct.unpack("<H", d[0:2])[0]
        if i >= len(self.param_toc):
            return [self._pk(PORT_PARAM, ch, d[0:2] + bytes([ENOENT]))]
        g, n, t, _ = self.param_toc[i]
        key, fmt = f"{g}.{n}", PARAM_FMT[t & 0x0F]
        if ch == 1:                                          # read: id, status, value
            self.param_reads += 1
            return [self._pk(PORT_PARAM, 1, d[0:2] + b"\0" + struct.pack(fmt, self.params[key]))]
        if t & PARAM_RONLY:                                  # the firmware ignores writes to read-only entries
            self.record("param_write_ignored", name=key)
            return []
        (v,) = struct.unpack(fmt, d[2:2 + struct.calcsize(fmt)])
        self.params[key] = v
        self.record("param_set", name=key, value=v)
        reply = [self._pk(PORT_PARAM, 2, d[:2 + struct.calcsize(fmt)])]  # the firmware echoes the packet
        if key == "stabilizer.controller":
            self._select_controller(int(v))
        if key == "kalman.resetEstimation" and v:
            self._reset_estimator()
            self.params[key] = 0                             # the estimator clears the flag after resetting
            self.record("estimator_reset")
        return reply

    def _select_controller(self, wanted: int) -> None:
        """stabilizer.c: the stabilizer loop sees the parameter change, ``controllerInit``s
        the type asked for (0, auto-select: the build's default, PID; a type out of range:
        the one running stays) and writes the running type back into the parameter. The
        write's echo already went out with the value written, as the firmware's does."""
        running = self._controller
        if self.faults.controller_fixed is not None:
            running = int(self.faults.controller_fixed)
        elif wanted == 0:
            running = 1
        elif 0 < wanted < CONTROLLER_TYPE_COUNT:
            running = wanted
        self._controller = running
        self.params["stabilizer.controller"] = running
        if running != wanted:
            self.record("controller_kept", wanted=wanted, running=running)

    # -- logging --------------------------------------------------------------
    def _log(self, ch: int, d: bytes) -> list[bytes]:
        if ch == 0:
            return self._toc(PORT_LOG, self.log_toc, d)
        if ch != 1 or not d:
            return []
        cmd = d[0]
        reply = lambda bid, err: [self._pk(PORT_LOG, 1, bytes([cmd, bid, err]))]
        if cmd == 5:                                         # reset: delete every block
            self._logs.clear()
            return [self._pk(PORT_LOG, 1, bytes([5, 0, 0]))]
        bid = d[1]
        if cmd in (6, 7):                                    # create / append block v2
            if cmd == 6 and bid in self._logs:
                return reply(bid, EEXIST)
            if cmd == 7 and bid not in self._logs:
                return reply(bid, ENOENT)
            if cmd == 6 and len(self._logs) >= LOG_MAX_BLOCKS:
                return reply(bid, ENOMEM)
            items = []
            for k in range(2, len(d) - 2, 3):
                fetch = d[k] & 0x0F
                vid = struct.unpack("<H", d[k + 1:k + 3])[0]
                if vid >= len(self.log_toc) or fetch not in LOG_FMT:
                    return reply(bid, ENOENT)
                items.append((vid, fetch))
            old = self._logs[bid]["vars"] if cmd == 7 else []
            size = sum(struct.calcsize(LOG_FMT[f]) for _, f in old + items)
            if size > LOG_MAX_PAYLOAD:
                return reply(bid, E2BIG)
            if cmd == 6:
                self._logs[bid] = {"vars": items, "running": False, "period": 0.1, "next": 0.0}
            else:
                self._logs[bid]["vars"] = old + items
            self.record("log_block", id=bid, variables=[".".join(self.log_toc[v][:2]) for v, _ in items])
            return reply(bid, 0)
        if bid not in self._logs:
            return reply(bid, ENOENT)
        if cmd == 3:                                         # start: period in 10 ms
            period = max(d[2], 1) * 0.01
            self._logs[bid].update(running=True, period=period, next=self.now())
            return reply(bid, 0)
        if cmd == 4:
            self._logs[bid]["running"] = False
            return reply(bid, 0)
        if cmd == 2:
            del self._logs[bid]
            return reply(bid, 0)
        return []

    # -- memory ---------------------------------------------------------------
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

    # -- localization (external position) --------------------------------------
    def _localization(self, ch: int, d: bytes) -> None:
        if ch == 0 and len(d) >= 12:                         # extpos: x, y, z
            self._external_position("extpos", d[:12])
        elif ch == 1 and d and d[0] == 8 and len(d) >= 29:   # generic: EXT_POSE x, y, z, qx, qy, qz, qw
            self._external_position("extpose", d[1:13])
        elif ch == 1 and d and d[0] == 9:                    # generic: EXT_POSE_PACKED, 2 items a packet
            self._packed_items("extpose_packed", d, 1, _POSE_PACKED_ITEM)
        elif ch == 1 and d and d[0] == 3:                    # generic: emergency stop (legacy)
            self._emergency_stop()
        elif ch == 2:                                        # EXT_POSITION_PACKED: 4 items a packet, no type byte
            self._packed_items("extpos_packed", d, 0, _POSITION_PACKED_ITEM)

    def _packed_items(self, kind: str, d: bytes, start: int, item: struct.Struct) -> None:
        """The firmware's packed handlers: every whole item from ``start``, this drone's
        own (its id, the address's last byte) taken as its external position."""
        for k in range(start, len(d) - item.size + 1, item.size):
            i, x, y, z = item.unpack_from(d, k)[:4]
            if self.radio_id is not None and i == self.radio_id:
                self._external_position(kind, struct.pack("<fff", x / 1000, y / 1000, z / 1000))

    def _external_position(self, kind: str, xyz: bytes) -> None:
        self._extpos = (self.now(), np.array(struct.unpack("<fff", xyz), dtype=float))
        self.extpos_received += 1
        if self.extpos_received == 1:                        # the stream's first packet is an event
            self.record(kind)

    def _emergency_stop(self) -> None:
        self._plan = None
        self.armed = False
        self.locked = True
        self.record("emergency_stop")

    # -- supervisor -----------------------------------------------------------
    def _arming_request(self, do_arm: bool) -> bool:
        if do_arm:
            ok = not (self.faults.refuse_arming or self.faults.tumbled or self.locked or self.crashed)
            if ok:
                self.armed, self._t_armed, self._flown_since_arming = True, self.now(), False
        else:
            ok = not self.flying
            if ok:
                self.armed = False
        self.record("arming_request", arm=do_arm, success=ok)
        return ok

    def _supervisor(self, ch: int, d: bytes) -> list[bytes]:
        if not d or self.protocol_version < 12:          # no supervisor port before protocol 12
            return []
        cmd = d[0]
        if ch == 0:
            bits = self.supervisor_bits()
            if cmd == 0x0C:
                return [self._pk(PORT_SUPERVISOR, 0, bytes([0x80 | cmd]) + struct.pack("<H", bits))]
            if 1 <= cmd <= 11:
                return [self._pk(PORT_SUPERVISOR, 0, bytes([0x80 | cmd, (bits >> (cmd - 1)) & 1]))]
            return []
        if ch != 1:
            return []
        if cmd == 0x01:                                      # arm / disarm
            ok = self._arming_request(bool(d[1]) if len(d) > 1 else False)
            return [self._pk(PORT_SUPERVISOR, 1, bytes([0x80 | cmd, int(ok), int(self.armed)]))]
        if cmd == 0x02:                                      # crash recovery
            ok = self.crashed and not self.faults.tumbled
            if ok:
                self.crashed = False
            return [self._pk(PORT_SUPERVISOR, 1, bytes([0x80 | cmd, int(ok), int(not self.crashed)]))]
        if cmd == 0x03:
            self._emergency_stop()
        return []

    # -- high-level commander ----------------------------------------------------
    def _in_group(self, mask: int) -> bool:
        return mask == 0 or bool(mask & int(self.params["hlCommander.groupmask"]))

    def _hl(self, d: bytes) -> list[bytes]:
        cmd = d[0]
        ret = self._hl_command(cmd, d)
        self.hl_replies.append((cmd, ret))
        padded = (d + bytes(3))[:3]
        return [self._pk(PORT_HL, 0, bytes([cmd, padded[1], padded[2], ret]))]

    def _blocked(self) -> bool:
        """The supervisor blocks the high-level commander unless the drone can fly (armed, upright)."""
        return not (self.supervisor_bits() >> SV_CAN_FLY) & 1

    def _hl_command(self, cmd: int, d: bytes) -> int:
        """crtp_commander_high_level.c's ``handleCommand``: the command's handler by number
        (:data:`HL_HANDLERS`), or ENOEXEC for a number the firmware does not know."""
        handler = self.HL_HANDLERS.get(cmd)
        if handler is None or COMMAND_SINCE.get(cmd, 0) > self.protocol_version:
            # a number this firmware's version does not know: ENOEXEC (on a broadcast nothing answers)
            self.record("hl_unknown", command=cmd, protocol_version=self.protocol_version)
            return ENOEXEC
        return handler(self, cmd, d, self.now())

    def _refused(self, what: str) -> int:
        """EBUSY where the high-level commander is blocked (not armed, or busy), recorded."""
        self.record(f"{what}_refused", why="busy (not armed)" if not self.armed else "busy")
        return EBUSY

    def _hl_set_group_mask(self, cmd: int, d: bytes, now: float) -> int:
        self.params["hlCommander.groupmask"] = d[1]
        self.record("set_group_mask", mask=d[1])
        return 0

    def _hl_takeoff_land(self, cmd: int, d: bytes, now: float) -> int:
        _, mask, height, _yaw, _use_yaw, duration = struct.unpack("<BBff?f", d[:15])
        kind = "takeoff" if cmd == HL_TAKEOFF_2 else "land"
        if self._blocked():
            return self._refused(kind)
        if not self._in_group(mask):
            return 0
        sp = self._setpoint(now)
        start = sp[0] if sp is not None else self.true_pos.copy()
        to = np.array([start[0], start[1], height])
        self._plan = {"kind": kind, "t0": now, "duration": max(duration, 1e-3), "from": np.array(start), "to": to}
        self._traj_finished = False
        self.record(kind, height=round(height, 4), duration=round(duration, 4), group_mask=mask)
        return 0

    def _hl_stop(self, cmd: int, d: bytes, now: float) -> int:
        mask = d[1] if len(d) > 1 else 0
        if not self._in_group(mask):
            return 0
        self._plan = None
        self._traj_started = None
        if self.true_pos[2] < 0.05:
            self.flying = False                          # motors off on the ground: landed
        self.record("stop", group_mask=mask)
        return 0

    def _hl_go_to(self, cmd: int, d: bytes, now: float) -> int:
        """go_to / go_to2: the planner's piece from its current goal, or from the state
        estimate (zero acceleration) where it is stopped."""
        if cmd == HL_GO_TO:
            _, mask, rel, x, y, z, _yaw, duration = struct.unpack("<BBBfffff", d[:23])
            linear = 0
        else:
            _, mask, rel, linear, x, y, z, _yaw, duration = struct.unpack("<BBBBfffff", d[:24])
        if self._blocked():
            return self._refused("go_to")
        if not self._in_group(mask):
            return 0
        goal = self._goal(now)
        if goal is None:
            goal = (self.estimate.copy(), self.true_vel.copy(), np.zeros(3))
        coeffs, to = go_to_piece(*goal, np.array([x, y, z]), duration, bool(rel), bool(linear))
        self._plan = {"kind": "goto", "t0": now, "coeffs": coeffs, "duration": float(duration), "to": to}
        if self._traj_started is None:
            self._traj_started = now                   # the first command in the air: the faults' clock
        self._traj_finished = False
        self.go_tos += 1
        return 0

    def _hl_define_trajectory(self, cmd: int, d: bytes, now: float) -> int:
        _, tid, location, typ, offset, n = struct.unpack("<BBBBIB", d[:9])
        if tid >= NUM_TRAJECTORY_DEFINITIONS:
            return ENOEXEC
        self.trajectories[tid] = {"offset": offset, "n_pieces": n, "type": typ, "location": location}
        self.record("define_trajectory", id=tid, offset=offset, n_pieces=n, type=typ)
        return 0

    def _defined_trajectory(self, tid: int, desc: dict) -> PiecewisePoly | None:
        """The pieces a definition points at in the trajectory memory (pptraj.c / pptraj_compressed.c),
        or None (recorded as an error) where they cannot be read."""
        if desc["type"] == TRAJ_POLY4D_COMPRESSED:
            # pptraj_compressed.c: read from the offset up to the zero-duration segment (n_pieces unused)
            try:
                return decode(bytes(self.memory[desc["offset"]:]))
            except CompressedError as e:
                self.errors.append(f"compressed trajectory {tid}: {e}")
                return None
        if desc["type"] == TRAJ_POLY4D:
            raw = bytes(self.memory[desc["offset"]:desc["offset"] + PIECE_BYTES * desc["n_pieces"]])
            return PiecewisePoly.unpack(raw) if len(raw) >= PIECE_BYTES * desc["n_pieces"] else None
        self.errors.append(f"trajectory type {desc['type']} is not emulated")
        return None

    def _hl_start_trajectory(self, cmd: int, d: bytes, now: float) -> int:
        if cmd == HL_START_TRAJECTORY:
            _, mask, rel, rev, tid, scale = struct.unpack("<BBBBBf", d[:9])
        else:
            _, mask, rel, _ryaw, rev, tid, scale = struct.unpack("<BBBBBBf", d[:10])
        if self._blocked():
            return self._refused("start_trajectory")
        if not self._in_group(mask):
            return 0
        desc = self.trajectories.get(tid)
        if desc is None or tid >= NUM_TRAJECTORY_DEFINITIONS:
            return 0                                     # the firmware silently ignores an undefined id
        if desc["type"] == TRAJ_POLY4D_COMPRESSED and (scale != 1 or rev):
            return ENOEXEC
        poly = self._defined_trajectory(tid, desc)
        if poly is None:
            return 0
        if rev:
            self.errors.append("reversed trajectories are not emulated")
        shift = np.zeros(3)
        if rel:
            sp = self._setpoint(now)
            here = sp[0] if sp is not None else self.true_pos
            shift = np.asarray(here) - poly.evaluate(np.array([0.0]))[0, :3]
        if not self.flying and self._motor_override() is None:       # (held motors: a rehearsal)
            self.errors.append(f"start_trajectory {tid} while landed")
        self._plan = {"kind": "trajectory", "t0": now, "poly": poly, "timescale": scale or 1.0, "shift": shift}
        self._traj_started = now
        self._traj_finished = False
        self.record("start_trajectory", id=tid, relative=bool(rel), reversed=bool(rev),
                    time_scale=round(scale, 4), group_mask=mask)
        return 0

    #: the high-level commander's commands by number (crtp_commander_high_level.c)
    HL_HANDLERS = {HL_SET_GROUP_MASK: _hl_set_group_mask, HL_TAKEOFF_2: _hl_takeoff_land, HL_LAND_2: _hl_takeoff_land,
                   HL_STOP: _hl_stop, HL_GO_TO: _hl_go_to, HL_GO_TO_2: _hl_go_to,
                   HL_DEFINE_TRAJECTORY: _hl_define_trajectory, HL_START_TRAJECTORY: _hl_start_trajectory,
                   HL_START_TRAJECTORY_2: _hl_start_trajectory}

    #: the firmware subsystems behind the state lock, by CRTP port: ``handler(self, channel, payload)``
    SUBSYSTEMS = {PORT_LOG: lambda self, ch, d: self._log(ch, d),
                  PORT_PARAM: lambda self, ch, d: self._param(ch, d),
                  PORT_MEM: lambda self, ch, d: self._mem(ch, d),
                  PORT_LOC: lambda self, ch, d: self._localization(ch, d),
                  PORT_SUPERVISOR: lambda self, ch, d: self._supervisor(ch, d),
                  PORT_HL: lambda self, ch, d: self._hl(d)}


#: the kernel's receive timestamps (Linux: SO_TIMESTAMPNS = 35; None where unknown)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)


class EmulatedBroadcast:
    """One emulated Crazyradio channel's broadcast address: datagrams sent to
    ``udp://HOST:P-1``, P its drones' lowest port (:class:`..lab.link.UdpBroadcaster`)
    take one slot of that radio and reach every drone on it (each may lose its
    copy, as its ``loss`` says), which answers nothing, as the nRF firmware does
    on its broadcast address."""

    def __init__(self, host: str, drones: list[EmulatedCrazyflie], radio: Radio):
        self.host, self.drones, self.radio = host, drones, radio
        self.received = 0
        self.port = emulated_broadcast_port(min(d.port for d in drones))
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, self.port))
        except OSError as e:
            self._sock.close()
            raise ConfigError("port", self.port, f"free on {host}: the emulated radio's broadcast address, the port "
                                                 f"below its drones' lowest ({e}; another emulator may hold it: "
                                                 f"'ss -ulpn | grep :{self.port}' names the process)") from None
        self._sock.settimeout(0.05)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self._stamped = True
        except (OSError, TypeError):
            self._stamped = False
        for d in drones:
            d.broadcast_from = (host, self.port)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"emulated-broadcast-{host}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _receive(self) -> tuple[bytes, float | None]:
        """A datagram and when it reached this socket: the kernel's timestamp
        (SO_TIMESTAMPNS, on the monotonic clock), so a loaded host's lag in getting
        to it is not counted as radio time; None where the kernel gives none."""
        if not self._stamped:
            return self._sock.recvfrom(64)[0], None
        data, anc, _flags, _addr = self._sock.recvmsg(64, socket.CMSG_SPACE(16))
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(raw) >= 16:
                sec, nsec = struct.unpack("qq", raw[:16])
                return data, sec + nsec * 1e-9 - (time.time() - time.monotonic())
        return data, None

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, arrived = self._receive()
            except socket.timeout:
                continue
            except OSError:
                break
            self.received += 1
            air = self.radio.slot(arrived)                     # on air: every drone of the radio hears it then
            for d in self.drones:
                d.air_times.append(air)
                try:
                    self._sock.sendto(data, (d.host, d.port))
                except OSError:
                    d.air_times.pop()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self._sock.close()


class EmulatedFleet:
    """Emulated Crazyflies for a list of ``(name, uri)`` (or :meth:`for_fleet`); a
    context manager. ``faults`` maps a drone name to its :class:`Faults` (others:
    none); ``rate`` packets per second are shared by the whole fleet, as one
    Crazyradio serves it (None: no limit). With a ``clock`` (a simulated one)
    the drones serve no socket: :class:`~drake_mfc.flight.twin.backend.TwinBackend`
    talks to them in process and the clock steps them."""

    def __init__(self, robots: list[tuple[str, str]], faults: dict[str, Faults] | None = None, *,
                 standing: dict | None = None, positioning: dict | None = None, rate: float | None = None,
                 param_toc_size: int = PARAM_TOC_SIZE, log_toc_size: int = LOG_TOC_SIZE,
                 without_params: tuple[str, ...] = (), clock: Clock | None = None,
                 without_logs: tuple[str, ...] = (), protocol_version: int | dict = PROTOCOL_VERSION):
        faults, standing, positioning = faults or {}, standing or {}, positioning or {}
        names = [n for n, _ in robots]
        #: each drone's CRTP protocol version: one for all, or by name (the others today's)
        versions = (dict(protocol_version) if isinstance(protocol_version, dict)
                    else {n: protocol_version for n in names})
        for what, d in (("faults", faults), ("standing", standing), ("positioning", positioning),
                        ("protocol_version", versions)):
            unknown = sorted(set(d) - set(names))
            if unknown:
                raise ConfigError(what, unknown[0], "a drone of the fleet: " + ", ".join(names))
        #: one emulated Crazyradio per loopback host (udp://127.0.0.R: radio R), its rate shared by its drones
        self.radios: dict[str, Radio] = {}
        self._stop, self._sim = threading.Event(), None
        self.broadcasts: list[EmulatedBroadcast] = []
        self.drones: dict[str, EmulatedCrazyflie] = {}
        try:
            for name, uri in robots:
                host, port = (LOOPBACK, None) if clock is not None else parse_udp_uri(uri)   # simulated: in process
                radio = self.radios.setdefault(host, Radio(rate))
                self.drones[name] = EmulatedCrazyflie(
                    name, port, faults.get(name), standing=standing.get(name, (0.0, 0.0, 0.0)),
                    positioning=positioning.get(name, "onboard"), radio=radio,
                    param_toc_size=param_toc_size, log_toc_size=log_toc_size, without_params=without_params,
                    clock=clock, radio_id=radio_id_of(uri), host=host, without_logs=without_logs,
                    protocol_version=versions.get(name, PROTOCOL_VERSION))
            if clock is None:
                for host, radio in self.radios.items():
                    self.broadcasts.append(EmulatedBroadcast(
                        host, [d for d in self.drones.values() if d.host == host], radio))
        except BaseException:
            self.close()
            raise
        self.radio = next(iter(self.radios.values()), Radio(rate))     # the first (one-radio fleets: the radio)

    @classmethod
    def for_fleet(cls, fleet, faults: dict[str, Faults] | None = None, **kw) -> "EmulatedFleet":
        """The fleet's drones standing on their ``initial_position``, positioned by
        motion capture (extpos) where their robot type enables it."""
        kw.setdefault("standing", {r.name: r.initial_position for r in fleet.robots})
        kw.setdefault("positioning", {r.name: "extpos" if fleet.uses_mocap(r.name) else "onboard"
                                      for r in fleet.robots})
        return cls([(r.name, r.uri) for r in fleet.robots], faults, **kw)

    def start(self) -> "EmulatedFleet":
        """Every drone serving its socket, their firmwares stepped by one thread at
        ``SIM_RATE`` (a thread a drone woke 1,500 times a second for 15 drones: 14% of
        a core idle, of which the steps themselves took 2%)."""
        for d in self.drones.values():
            d.start(simulate=False)
        for b in self.broadcasts:
            b.start()
        if self._sim is None and any(d._thread is not None for d in self.drones.values()):
            self._sim = threading.Thread(target=self._simulate, name="emulated-fleet-sim", daemon=True)
            self._sim.start()
        return self

    def _simulate(self) -> None:
        dt = 1.0 / EmulatedCrazyflie.SIM_RATE
        drones = [d for d in self.drones.values() if d._thread is not None]
        while not self._stop.wait(dt):
            for d in drones:
                if not d._stop.is_set():
                    d.sim_step()

    def close(self) -> None:
        self._stop.set()
        if self._sim is not None and self._sim.is_alive():
            self._sim.join(timeout=2)
        for b in getattr(self, "broadcasts", []):
            b.close()
        for d in self.drones.values():
            d.close()

    def __enter__(self) -> "EmulatedFleet":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def __getitem__(self, name: str) -> EmulatedCrazyflie:
        return self.drones[name]

    def true_poses(self) -> dict[str, tuple[list[float], list[float]]]:
        """Where every drone is (its body, not its estimate): ``{name: (position m,
        quaternion x y z w)}``, as a motion-capture system would see it (the
        emulated body has no attitude: level, yaw 0)."""
        # true_pos is replaced, never changed in place: reading the reference needs no lock
        return {n: ([float(v) for v in d.true_pos], [0.0, 0.0, 0.0, 1.0]) for n, d in self.drones.items()}
