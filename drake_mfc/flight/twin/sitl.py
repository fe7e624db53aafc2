"""The Crazyflie firmware itself in the loop: N instances of the firmware built for software in
the loop (CrazySim's fork, ``sitl_make`` target ``cf2``: ``scripts/build_sitl_firmware.sh``), each
flying a rigid-body quadrotor of this module's own in place of Gazebo, each reached by cflib at
its fleet file's ``udp://`` URI, as a Crazyflie over a radio.

The socket protocol is CrazySim's (its Gazebo plugin, crazysim_plugin.cpp; the firmware's
socketlink.c, sensors_sitl.c, power_distribution_sitl.c):

- an instance started as ``cf2 PORT 127.0.0.1`` sends a one-byte ``0xF3`` to ``PORT`` until it
  gets ``0xF3`` back; from then on every CRTP packet goes both ways on that socket, as
  ``[header] + data`` datagrams;
- port 9 (``CRTP_PORT_SETPOINT_SIM``) channel 0 carries the simulation: to the firmware the IMU
  (``[0, ax, ay, az, gx, gy, gz]``, int16: ``SENSORS_G_PER_LSB_CFG`` g and
  ``SENSORS_DEG_PER_LSB_CFG`` deg/s a unit) at 1 kHz, each of which steps its stabilizer; from
  it the four motors' PWM (uint16 each, every 1 ms);
- the pose goes in as a motion-capture system's would: the localization port's generic channel,
  ``EXT_POSE`` (x y z, qx qy qz qw floats), at :data:`POSE_RATE`;
- every other packet is the lab's: what cflib sends to the drone's URI is handed to its
  instance, what the instance answers goes back to cflib's address.

The airframe is the one the firmware's controllers assume (:data:`MASS` 27 g; a motor's thrust
``PWM / (4 x 132,000)`` N, so that the Mellinger controller's ``massThrust`` 132,000 units a
newton hovers near 35,000; the firmware's ``thrustToTorque``; CrazySim's inertia); a model that
needs more PWM to hover sags by the integral's lag. The motors follow their command with
:data:`MOTOR_TAU_S`; the ground holds the drone up.

The instances run on this machine's scheduler: starved of CPU their FreeRTOS clock runs slow
(the tool's telemetry fits each drone's clock rate and names one more than 1 % off). Where the
OS allows and a core is left for the lab's own process (more cores than instances + 1),
:class:`SitlFleet` runs them and its physics at real-time priority (``chrt``; on two cores,
three instances at real-time priority starved the flying tool's telemetry into lost links), and
measures its physics' pace (:meth:`SitlFleet.physics_rate`).
"""
from __future__ import annotations

import math
import os
import select
import shutil
import socket
import struct
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ...core.errors import ConfigError, DrakeMfcError

#: the airframe the firmware's controllers assume: kg, N a PWM unit a motor, m (thrustToTorque)
MASS = 0.027
THRUST_PER_PWM = 1.0 / (4 * 132000.0)
THRUST_TO_TORQUE = 0.005964552
#: CrazySim's inertia (kg m^2) and the rotor positions (m, body frame; x forward, y left):
#: M1 front right, M2 back right, M3 back left, M4 front left; M1 and M3 turn clockwise seen from above
INERTIA = np.array([1.6572e-5, 1.6656e-5, 2.9262e-5])
ARM = 0.046 / math.sqrt(2.0)
ROTOR_XY = np.array([[ARM, -ARM], [-ARM, -ARM], [-ARM, ARM], [ARM, ARM]])
#: the reaction torque's sign about z per motor (body torque = sign x thrustToTorque x thrust)
YAW_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])
GRAVITY = 9.81
MOTOR_TAU_S = 0.02
#: the physics' step and the IMU's rate (the firmware's stabilizer runs on each IMU packet)
STEP_S = 0.001
#: Hz of the pose sent in as motion capture
POSE_RATE = 100.0
#: the sensor packets' scales (sensors_sitl.c)
G_PER_LSB = 2 * 16 / 65536.0
DEG_PER_LSB = 2 * 2000.0 / 65536.0
PORT_SIM, PORT_LOC, LOC_GENERIC, EXT_POSE = 0x09, 0x06, 0x01, 0x08
HANDSHAKE = b"\xf3"


def _header(port: int, channel: int) -> int:
    return (port << 4) | 0x0C | (channel & 0x03)


def imu_packet(acc_g, gyro_deg) -> bytes:
    """``[header, 0, ax ay az, gx gy gz]``: int16, truncated as CrazySim's ``static_cast<int16_t>``
    does (saturated at the sensor's range)."""
    a = [int(max(-32768.0, min(32767.0, v / G_PER_LSB))) for v in acc_g]
    g = [int(max(-32768.0, min(32767.0, v / DEG_PER_LSB))) for v in gyro_deg]
    return bytes([_header(PORT_SIM, 0), 0]) + struct.pack("<6h", *a, *g)


def pose_packet(position, quaternion_xyzw) -> bytes:
    return bytes([_header(PORT_LOC, LOC_GENERIC), EXT_POSE]) + struct.pack("<7f", *position, *quaternion_xyzw)


class Airframe:
    """One quadrotor's rigid body: position, velocity (world), attitude quaternion (w, x, y, z),
    body rates, the motors' thrust; stepped with the PWM the firmware last sent."""

    def __init__(self, standing):
        self.p = np.asarray(standing, dtype=float).copy()
        self.floor = float(self.p[2])
        self.v = np.zeros(3)
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.w = np.zeros(3)
        self.f = np.zeros(4)                     # N per motor (lagged)
        self.pwm = np.zeros(4)

    def rotation(self) -> np.ndarray:
        w, x, y, z = self.q
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])

    def step(self, dt: float) -> np.ndarray:
        """One step; returns the specific force in the body frame (m/s^2: what the accelerometer reads)."""
        self.f += (self.pwm * THRUST_PER_PWM - self.f) * (dt / MOTOR_TAU_S)
        thrust = float(self.f.sum())
        tx = float(ROTOR_XY[:, 1] @ self.f)                 # tau = r x F, F along body z
        ty = float(-ROTOR_XY[:, 0] @ self.f)
        tz = float(THRUST_TO_TORQUE * (YAW_SIGN @ self.f))
        R = self.rotation()
        acc = R[:, 2] * thrust / MASS - np.array([0.0, 0.0, GRAVITY])
        Iw = INERTIA * self.w
        self.w = self.w + dt * (np.array([tx, ty, tz]) - np.cross(self.w, Iw)) / INERTIA
        self.v = self.v + dt * acc
        self.p = self.p + dt * self.v
        on_ground = self.p[2] <= self.floor
        if on_ground:                                       # the floor holds it up and stops it
            self.p[2] = self.floor
            self.v[:] = 0.0
            if thrust < MASS * GRAVITY:
                self.w[:] = 0.0
                acc = np.zeros(3)
        w, x, y, z = self.q
        ox, oy, oz = self.w
        dq = 0.5 * np.array([-x * ox - y * oy - z * oz, w * ox + y * oz - z * oy,
                             w * oy - x * oz + z * ox, w * oz + x * oy - y * ox])
        self.q = self.q + dt * dq
        self.q /= np.linalg.norm(self.q)
        return R.T @ (acc + np.array([0.0, 0.0, GRAVITY]))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _realtime(pid: int | None = None) -> bool:
    """Real-time scheduling (SCHED_FIFO) for a process where the OS allows it."""
    try:
        os.sched_setscheduler(pid or 0, os.SCHED_FIFO, os.sched_param(10))
        return True
    except (AttributeError, OSError):
        return False


class SitlDrone:
    """One firmware instance: its process, its socket pair, its airframe."""

    def __init__(self, name: str, uri: str, standing, firmware: Path, workdir: Path, realtime: bool):
        from .emulator import parse_udp_uri

        self.name, self.uri = name, uri
        host, port = parse_udp_uri(uri)
        self.body = Airframe(standing)
        self.lab = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)         # cflib's side: the drone's URI
        try:
            self.lab.bind((host, port))
        except OSError as e:
            raise ConfigError("uri", uri, f"a free UDP port for the firmware in the loop ({e.strerror})") from None
        self.fw_port = _free_udp_port()
        self.fw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)          # the firmware's side
        self.fw.bind(("127.0.0.1", self.fw_port))
        self.fw_addr = None
        self.lab_addr = None
        self.imu_sent = 0
        self.motor_packets = 0
        self.relayed = [0, 0]                 # lab -> firmware, firmware -> lab
        self.log = open(workdir / f"{name}.log", "wb")
        cmd = [str(firmware), str(self.fw_port), "127.0.0.1"]
        if realtime and shutil.which("chrt"):
            cmd = ["chrt", "-f", "10"] + cmd
        self.proc = subprocess.Popen(cmd, cwd=workdir, stdout=self.log, stderr=subprocess.STDOUT)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=2.0)
        for s in (self.lab, self.fw):
            s.close()
        self.log.close()


class SitlFleet:
    """The fleet's drones, each a firmware instance flying this module's airframe from its
    ``initial_position``; a context manager; :meth:`physics_rate` its physics' pace."""

    def __init__(self, fleet, firmware: str | Path, *, realtime: bool | str = "auto", connect_timeout: float = 20.0):
        firmware = Path(firmware)
        if not (firmware.is_file() and os.access(firmware, os.X_OK)):
            raise ConfigError("--firmware", str(firmware), "the path of a built cf2 (bash scripts/build_sitl_firmware.sh "
                                                           "prints it)")
        self.fleet, self.firmware = fleet, firmware
        self.workdir = Path(tempfile.mkdtemp(prefix="drake-mfc-sitl-"))
        # real-time priority only with a core to spare for the lab's own process: instances at real-time
        # priority on every core starve the tool that flies them (its telemetry threads: links seen lost)
        # (``realtime`` True forces it, False never: the choice between a slow firmware clock and a starved host)
        self.spare_core = (os.cpu_count() or 1) > len(fleet.robots) + 1
        want = self.spare_core if realtime == "auto" else bool(realtime)
        self.realtime = want and _realtime()
        self.drones: dict[str, SitlDrone] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.connect_timeout = connect_timeout
        self.t0 = time.monotonic()
        self.steps = 0
        self.late_steps = 0

    def __enter__(self) -> "SitlFleet":
        try:
            for r in self.fleet.robots:
                self.drones[r.name] = SitlDrone(r.name, r.uri, r.initial_position, self.firmware, self.workdir,
                                                self.realtime)
            self._handshake()
        except BaseException:
            self.close()
            raise
        self._threads = [threading.Thread(target=self._relay, name="sitl-relay", daemon=True),
                         threading.Thread(target=self._physics, name="sitl-physics", daemon=True)]
        for t in self._threads:
            t.start()
        self.t0 = time.monotonic()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _handshake(self) -> None:
        """Each instance's 0xF3, answered; an instance that exits or stays silent is named."""
        t_end = time.monotonic() + self.connect_timeout
        waiting = dict(self.drones)
        while waiting:
            for n, d in list(waiting.items()):
                if d.proc.poll() is not None:
                    raise DrakeMfcError(f"firmware instance {n} exited with {d.proc.returncode} before it connected "
                                        f"(its output: {self.workdir / (n + '.log')})")
            r, _, _ = select.select([d.fw for d in waiting.values()], [], [], 0.1)
            for s in r:
                d = next(x for x in waiting.values() if x.fw is s)
                data, addr = s.recvfrom(64)
                if data == HANDSHAKE:
                    d.fw_addr = addr
                    s.sendto(HANDSHAKE, addr)
                    waiting.pop(d.name)
            if time.monotonic() > t_end:
                raise DrakeMfcError(f"firmware instances {', '.join(sorted(waiting))} did not connect within "
                                    f"{self.connect_timeout:g} s")

    def _relay(self) -> None:
        """cflib's packets to the instance, the instance's to cflib; its motor packets to its airframe."""
        by_sock = {}
        for d in self.drones.values():
            by_sock[d.lab] = (d, True)
            by_sock[d.fw] = (d, False)
        socks = list(by_sock)
        while not self._stop.is_set():
            try:
                r, _, _ = select.select(socks, [], [], 0.05)
            except (OSError, ValueError):
                return
            for s in r:
                d, from_lab = by_sock[s]
                try:
                    data, addr = s.recvfrom(64)
                except OSError:
                    continue
                if from_lab:
                    d.lab_addr = addr
                    if d.fw_addr is not None:
                        d.fw.sendto(data, d.fw_addr)
                        d.relayed[0] += 1
                elif data == HANDSHAKE:                     # an instance that restarted asks again
                    d.fw_addr = addr
                    d.fw.sendto(HANDSHAKE, addr)
                elif data[0] >> 4 == PORT_SIM and data[0] & 0x03 == 0 and len(data) == 9:
                    # the motors (CRTP_HEADER(9, 0): 0x90, the link bits unset), uint16 PWM each
                    d.body.pwm = np.array(struct.unpack("<4H", data[1:9]), dtype=float)
                    d.motor_packets += 1
                elif data[0] >> 4 == PORT_SIM:
                    pass                                    # the gyro-bias notice: the simulator's, not the lab's
                elif d.lab_addr is not None:
                    d.lab.sendto(data, d.lab_addr)
                    d.relayed[1] += 1

    def _physics(self) -> None:
        """Every 1 ms of wall time: each airframe one step, its IMU to its instance; its pose at
        :data:`POSE_RATE`. A step that comes late is taken late, never skipped (the firmware's
        stabilizer runs on the IMU packets: fewer of them is a slower firmware clock)."""
        if self.realtime:
            _realtime()
        pose_every = max(1, int(round(1.0 / (POSE_RATE * STEP_S))))
        t_next = time.perf_counter()
        k = 0
        while not self._stop.is_set():
            for d in self.drones.values():
                f = d.body.step(STEP_S)
                acc_g = f / GRAVITY
                gyro = np.degrees(d.body.w)
                if d.fw_addr is not None:
                    try:
                        d.fw.sendto(imu_packet(acc_g, gyro), d.fw_addr)
                        d.imu_sent += 1
                        if k % pose_every == 0:
                            w, x, y, z = d.body.q
                            d.fw.sendto(pose_packet(d.body.p, (x, y, z, w)), d.fw_addr)
                    except OSError:
                        pass
            k += 1
            self.steps = k
            t_next += STEP_S
            wait = t_next - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            elif wait < -0.05:                          # far behind: resume from now (counted)
                self.late_steps += 1
                t_next = time.perf_counter()

    def physics_rate(self) -> float:
        """The physics' pace against wall time (its 1-ms steps taken a second / 1000): below 1 the
        IMU, and so the instances' stabilizers, ran slow. The instances' own clocks are measured
        by the tool from their log stamps (its flight reports' ``clock_rates``)."""
        wall = max(time.monotonic() - self.t0, 1e-9)
        return self.steps * STEP_S / wall

    def true_poses(self) -> dict:
        """Where the airframes are (the emulated lab's motion capture reads this)."""
        out = {}
        for n, d in self.drones.items():
            w, x, y, z = d.body.q
            out[n] = ([float(v) for v in d.body.p], [float(x), float(y), float(z), float(w)])
        return out

    def summary(self) -> dict:
        return {n: {"uri": d.uri, "position": [round(float(v), 3) for v in d.body.p],
                    "motor_packets": d.motor_packets, "imu_sent": d.imu_sent, "relayed": list(d.relayed),
                    "running": d.proc.poll() is None} for n, d in self.drones.items()}

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        for d in self.drones.values():
            d.close()
        shutil.rmtree(self.workdir, ignore_errors=True)
