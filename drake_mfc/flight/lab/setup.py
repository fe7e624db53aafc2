"""Set each drone up from the fleet file: firmware parameters, positioning, battery.

- Parameters: Crazyswarm2's order (``all.firmware_params``, then the robot's
  ``robot_types`` entry, then the robot), each confirmed by the drone. A
  parameter the drone's table of contents lacks is an error naming the drone
  and the parameter, except deprecated ones that firmware may drop
  (:data:`DEPRECATED`), which are set only where the drone has them.
- Positioning: where the robot's type enables ``motion_capture``, the lab's
  motion-capture system (the ``motioncapture`` package: Vicon, OptiTrack,
  Qualisys, VRPN, ...) is read in a thread and every drone's rigid body
  (named as the robot) is sent to it as ``extpose`` for the whole flight.
  Then the Kalman estimator is reset (``kalman.resetEstimation``) and the
  drone's position variances are watched until they are small and steady
  (cflib's own criterion: ten samples within ``settle_variance``), bounded.
- Battery: ``pm.vbat`` against the robot type's ``battery.voltage_critical``
  (refused) and ``voltage_warning`` (warned).
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np

from ...core.errors import DrakeMfcError
from ..config import Fleet, MocapSystem
from .radio import (LOC_GENERIC, LOC_POSITION_PACKED, PORT_LOCALIZATION, DroneLink, Final, Transient, pack_poses,
                    pack_positions)

#: parameters current firmware may no longer declare (set only where the TOC has them)
DEPRECATED = ("commander.enHighLevel",)
#: what the pre-flight and the flight read, in one log block (18 of 26 bytes)
POSE_LOG = ["stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "pm.vbat", "supervisor.info"]
VARIANCE_LOG = ["kalman.varPX", "kalman.varPY", "kalman.varPZ"]
INTEGER_TYPES = ("uint8_t", "uint16_t", "uint32_t", "int8_t", "int16_t", "int32_t", "int64_t")
#: the supervisor bitfield (firmware supervisor.c, cflib Supervisor)
SV_CAN_BE_ARMED, SV_IS_ARMED, SV_CAN_FLY, SV_IS_FLYING, SV_TUMBLED, SV_LOCKED, SV_CRASHED = 0, 1, 3, 4, 5, 6, 7
#: the group this tool puts its drones in (hlCommander.groupmask) for broadcasts
FLIGHT_GROUP = 0x80


def check_params(link: DroneLink, fleet: Fleet, name: str) -> tuple[list[tuple[str, float]], list[str]]:
    """The fleet file's parameters for one drone checked against its table of
    contents, before anything is written: ``(writes in order, notes)``. Raises
    :class:`Final` naming every parameter the drone lacks, holds read-only, or
    cannot hold (a fraction for an integer)."""
    writes, notes, bad = [], [], []
    for pname, value, where in fleet.params_for(name):
        if not link.has_param(pname):
            if pname in DEPRECATED:
                notes.append(f"{pname} (from {where}) skipped: deprecated and not in this firmware")
            else:
                bad.append(f"{where}.firmware_params {pname}: the drone has no such parameter")
            continue
        ctype = link.param_type(pname)
        if ctype in INTEGER_TYPES and value != int(value):
            bad.append(f"{where}.firmware_params {pname} = {value:g}: the drone's parameter is {ctype}, "
                       "give an integer")
        elif link.param_read_only(pname):
            bad.append(f"{where}.firmware_params {pname}: read-only on the drone")
        else:
            writes.append((pname, value))
    if bad:
        raise Final("; ".join(bad))
    return writes, notes


#: the parameter that picks the on-board controller (stabilizer.c; read back, it names the one running)
CONTROLLER_PARAM = "stabilizer.controller"


def _controller_name(value) -> str:
    from ..planning.firmware import controller_name

    return controller_name(value)


def check_controller(link: DroneLink, fleet: Fleet, name: str, want: dict) -> tuple[list[tuple[str, float]],
                                                                                       list[str]]:
    """The fleet file's controller settings for one drone against the controller the plan
    was checked for (``want``: :func:`..planning.firmware.controller_record`), before
    anything is written: ``(writes, notes)``. Where the fleet file is silent the plan's
    controller is written (as Crazyswarm2's default fleet file sets ``controller: 2``);
    a fleet file that picks another controller or other gains is :class:`Final`, naming both."""
    ctrl = int(want["stabilizer.controller"])
    if not link.has_param(CONTROLLER_PARAM):
        raise Final(f"the firmware has no {CONTROLLER_PARAM}: it cannot be told to run the controller the plan "
                    f"was checked for ({_controller_name(ctrl)})")
    given = {p: (v, where) for p, v, where in fleet.params_for(name)}          # the last entry wins
    bad, writes, notes = [], [], []
    if CONTROLLER_PARAM in given:
        v, where = given[CONTROLLER_PARAM]
        if int(v) != ctrl:
            bad.append(f"{where}.firmware_params {CONTROLLER_PARAM} = {_controller_name(v)}, but the plan was "
                       f"checked for {_controller_name(ctrl)}: set {CONTROLLER_PARAM}: {ctrl} (or remove it: "
                       f"set-up then sets the plan's)")
    else:
        writes.append((CONTROLLER_PARAM, float(ctrl)))
        notes.append(f"{CONTROLLER_PARAM} set to the plan's {_controller_name(ctrl)}")
    for p, g in want.get("gains", {}).items():
        if p in given and not math.isclose(given[p][0], g, rel_tol=1e-5, abs_tol=1e-9):
            bad.append(f"{given[p][1]}.firmware_params {p} = {given[p][0]:g}, but the plan's check flew "
                       f"{want['name']} with {p} = {g:g}: remove it from the fleet file")
    if bad:
        raise Final("; ".join(bad))
    return writes, notes


def verify_controller(link: DroneLink, want: dict, timeout: float) -> None:
    """After the parameters are written: the drone runs the plan's controller with the gains
    its check flew (each read back from the drone: a value the firmware keeps in its
    persistent storage counts too). :class:`Final` naming what differs and the fix."""
    ctrl = int(want["stabilizer.controller"])
    got = int(link.get_param(CONTROLLER_PARAM, timeout))
    if got != ctrl:
        raise Final(f"runs controller {_controller_name(got)} ({CONTROLLER_PARAM} reads {got} after set-up), but "
                    f"the plan was checked for {_controller_name(ctrl)}: set {CONTROLLER_PARAM}: {ctrl} in the "
                    "fleet file's firmware_params, or check that this firmware build has that controller")
    off = []
    for p, g in want.get("gains", {}).items():
        if link.has_param(p):
            v = float(link.get_param(p, timeout))
            if not math.isclose(v, g, rel_tol=1e-5, abs_tol=1e-9):
                off.append(f"{p} = {v:g} (the plan's check flew {g:g})")
    if off:
        raise Final(f"its {want['name']} gains are not those the plan was checked with: {', '.join(off)}; set them "
                    "back to the firmware's defaults (they persist on board) or in the fleet file's firmware_params")


def write_params(link: DroneLink, writes: list[tuple[str, float]], timeout: float) -> None:
    """Write checked parameters in order, each confirmed by the drone."""
    for pname, value in writes:
        got = link.set_param(pname, value, timeout)
        if not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-9):
            raise Final(f"{pname}: set to {value:g} but the drone confirms {got:g}")


def settle_estimator(link: DroneLink, timeout: float, threshold: float, rate_hz: float = 10.0) -> dict:
    """Reset the Kalman estimator and wait until its position variances settle
    (ten samples each below ``threshold`` and spread less than it); returns the
    last variances. Raises :class:`Final` if they do not settle within ``timeout``."""
    if not link.has_param("kalman.resetEstimation"):
        raise Final("the firmware has no kalman.resetEstimation (the Kalman estimator is needed: "
                    "set stabilizer.estimator: 2 in firmware_params)")
    tel = link.telemetry.get("variance") or link.start_log("variance", VARIANCE_LOG, rate_hz, 5.0)
    link.set_param("kalman.resetEstimation", 1, 5.0)
    link.clock.sleep(0.05)
    with tel.lock:
        tel.window.clear()
    t_end = link.clock.monotonic() + timeout
    while link.clock.monotonic() < t_end:
        if link.lost.is_set():
            raise Transient(f"link lost while the estimator settled ({link.lost_why})")
        with tel.lock:
            w = list(tel.window)
        if len(w) == tel.window.maxlen:
            ok = all(max(s[v] for s in w) < threshold and max(s[v] for s in w) - min(s[v] for s in w) < threshold
                     for v in VARIANCE_LOG)
            if ok:
                return w[-1]
        link.clock.sleep(0.05)
    last = tel.get()
    shown = ", ".join(f"{v.split('.')[1]} {last.get(v, float('nan')):.3g}" for v in VARIANCE_LOG)
    raise Final(f"the position estimate did not settle within {timeout:g} s of the estimator reset "
                f"(variances {shown} m^2, need < {threshold:g} and steady): is the positioning system "
                "(Lighthouse, Loco, motion capture) seeing it?")


#: the battery's log variable (the firmware's power management, pm.c)
VBAT = "pm.vbat"


def pose_log_for(link: DroneLink, fleet: Fleet, name: str) -> tuple[list[str], str | None]:
    """The flight's log block for one drone, from what its firmware has: :data:`POSE_LOG`,
    or without the battery where the firmware has no power management (software in the
    loop) and the fleet file says its robot type has no battery to watch. Returns the
    variables and a note when the battery goes unwatched; :class:`Final` naming the fix
    when the firmware lacks it and the fleet file does not say so."""
    if link.has_log(VBAT):
        return list(POSE_LOG), None
    rt = fleet.robot_type(name)
    if not rt.battery_monitored:
        return [v for v in POSE_LOG if v != VBAT], (f"battery not watched: the firmware has no {VBAT} (no power "
                                                    f"management) and robot_types.{rt.name}.battery.monitored "
                                                    "is false")
    raise Final(f"the firmware has no log variable {VBAT} (no power management: software in the loop?), so its "
                f"battery cannot be checked or watched; if this robot has none, say so in the fleet file: "
                f"robot_types.{rt.name}.battery.monitored: false")


def battery_verdict(vbat: float, fleet: Fleet, name: str) -> tuple[str | None, str | None]:
    """``(error, warning)`` for a battery voltage against the robot type's thresholds."""
    rt = fleet.robot_type(name)
    if rt.voltage_critical is not None and vbat < rt.voltage_critical:
        return (f"battery {vbat:.2f} V is below robot_types.{rt.name}.battery.voltage_critical "
                f"{rt.voltage_critical:g} V", None)
    if rt.voltage_warning is not None and vbat < rt.voltage_warning:
        return None, f"battery {vbat:.2f} V is below voltage_warning {rt.voltage_warning:g} V"
    return None, None


#: the motion-capture reader, run as its own Python process (``python -c``, no package
#: import): libmotioncapture's backends block without releasing the GIL while they reach
#: for an absent host. It prints one JSON line a frame: the drones' rigid bodies.
_MOCAP_READER = r"""
import json, sys, time
cfg = json.loads(sys.argv[1])
try:
    import motioncapture
    mc = motioncapture.connect(cfg["type"], cfg["settings"])
except Exception as e:
    print(json.dumps({"error": f"{type(e).__name__}: {e}"}), flush=True)
    sys.exit(0)
print(json.dumps({"connected": True}), flush=True)
period, due = 1.0 / cfg["rate"], 0.0
while True:
    mc.waitForNextFrame()
    now = time.monotonic()
    if now < due:
        continue
    due = max(due + period, now - period)      # on the rate's own schedule: a frame a little early is not skipped
    bodies = {k: [list(map(float, v.position)), [float(v.rotation.x), float(v.rotation.y), float(v.rotation.z),
                                                  float(v.rotation.w)]] for k, v in mc.rigidBodies.items()}
    print(json.dumps({"seen": sorted(bodies), "bodies": {k: v for k, v in bodies.items() if k in cfg["names"]}}),
          flush=True)
"""


def _has_orientation(q) -> bool:
    """Whether a tracked body's quaternion is one (trackers give NaN for a position alone)."""
    return q is not None and len(q) == 4 and all(math.isfinite(float(v)) for v in q)


class MocapForwarder:
    """Reads the lab's motion-capture system (``motioncapture``, in a child
    process) and sends each tracked drone its rigid body's pose (``extpose``,
    rigid bodies named as the robots) at up to ``rate_hz``, for the whole flight.

    Connecting is bounded by ``timeout``; :meth:`check` then waits for a frame
    holding every drone's rigid body and names the ones it lacks.

    ``source``: frames from this process instead (a callable returning ``{name:
    (position, quaternion x y z w)}``, read at ``rate_hz``): the emulated lab's
    motion capture, which sees the emulated drones where they are."""

    def __init__(self, system: MocapSystem, names: list[str], rate_hz: float = 25.0, timeout: float = 5.0,
                 source=None):
        import json
        import subprocess
        import sys

        self.system, self.names, self.rate = system, list(names), float(rate_hz)
        self.links: dict[str, DroneLink] = {}
        self.poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.seen: list[str] = []
        self.frames = 0
        self.sent = 0                 # poses delivered (one a drone a frame)
        self.packets = 0              # packets that carried them
        self.radios: dict = {}        # radio -> (Broadcast, {name: id}): packed poses (use_broadcasts)
        self.error = ""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._lines: list = []
        self._proc = None
        if source is not None:
            self._thread = threading.Thread(target=self._run, name="mocap", daemon=True)
            threading.Thread(target=self._poll, args=(source,), name="mocap-source", daemon=True).start()
            self._thread.start()
            return
        try:
            import motioncapture  # noqa: F401  (fail here, clearly, rather than in the child)
        except ImportError:
            raise DrakeMfcError("motion capture needs the 'motioncapture' package (pip install motioncapture)") \
                from None
        cfg = json.dumps({"type": system.type, "settings": dict(system.settings), "names": self.names,
                          "rate": self.rate})
        self._proc = subprocess.Popen([sys.executable, "-c", _MOCAP_READER, cfg], stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL, text=True)
        first = threading.Event()

        def read():
            for line in self._proc.stdout:
                try:
                    self._lines.append(json.loads(line))
                except ValueError:
                    continue
                first.set()
            first.set()

        threading.Thread(target=read, name="mocap-read", daemon=True).start()
        first.wait(timeout)
        msg = self._lines[0] if self._lines else None
        if msg is None or "connected" not in msg:
            self._proc.kill()
            why = msg["error"] if msg and "error" in msg else f"no answer within {timeout:g} s"
            raise DrakeMfcError(f"motion capture {system.describe()} cannot be reached ({why})")
        self._lines.pop(0)
        self._thread = threading.Thread(target=self._run, name="mocap", daemon=True)
        self._thread.start()

    def _poll(self, source) -> None:
        """Frames from ``source`` at the forwarder's rate, as the reader's child would print them."""
        period = 1.0 / self.rate
        while not self._stop.wait(period):
            try:
                bodies = source()
            except Exception as e:                       # the source is gone: say so, as a reader's exit would
                self._lines.append({"error": f"the motion-capture source failed ({type(e).__name__}: {e})"})
                return
            self._lines.append({"seen": sorted(bodies), "bodies": {k: v for k, v in bodies.items() if k in self.names}})

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._lines:
                if self._proc is not None and self._proc.poll() is not None:
                    self.error = self.error or f"the motion-capture reader stopped (exit {self._proc.returncode})"
                    return
                time.sleep(0.005)
                continue
            msg = self._lines.pop(0)
            if "error" in msg:
                self.error = msg["error"]
                return
            data = msg["bodies"]
            with self._lock:
                self.frames += 1
                self.seen = msg["seen"]
                self.poses.update({k: (np.array(p), np.array(q)) for k, (p, q) in data.items()})
            self.send_frame(data)

    def send_frame(self, data: dict) -> None:
        """One motion-capture frame ``{name: (position, quaternion x y z w)}`` to the
        attached drones: packed on each radio given to :meth:`use_broadcasts`
        (``EXT_POSE_PACKED``, two drones a packet), else one ``extpose`` per link.
        A body without an orientation (a non-finite quaternion, as the trackers
        report a single marker) goes as a position alone, as Crazyswarm2 does:
        ``EXT_POSITION_PACKED`` (four a packet) or one ``extpos``."""
        with self._lock:
            links, radios = dict(self.links), dict(self.radios)
        packed = set()
        for bc, ids in radios.values():
            items = [(ids[n], *data[n]) for n in ids if n in data and n in links and not links[n].lost.is_set()]
            packed |= set(ids)
            poses, positions = [], []
            for i, p, q in items:
                if _has_orientation(q):
                    poses.append((i, p, q))
                else:
                    positions.append((i, p))
            for payload, channel in [(x, LOC_GENERIC) for x in pack_poses(poses)] + \
                                    [(x, LOC_POSITION_PACKED) for x in pack_positions(positions)]:
                try:
                    bc.send_copy(payload, PORT_LOCALIZATION, channel)
                    self.packets += 1
                except Exception:
                    pass
            self.sent += len(items)
        for n, link in links.items():
            if n in data and n not in packed and not link.lost.is_set():
                p, q = data[n]
                try:
                    if _has_orientation(q):
                        link.send_extpose(p, q)
                    else:
                        link.send_extpos(p)
                    self.sent += 1
                    self.packets += 1
                except Exception:
                    pass

    def use_broadcasts(self, radios: dict) -> None:
        """``{radio: (Broadcast, {name: id})}``: send those drones their poses packed
        on their radio's broadcast (the firmware reads the item with its id);
        closed with the forwarder."""
        with self._lock:
            self.radios.update(radios)

    def check(self, timeout: float = 3.0) -> None:
        """Wait for frames with every drone's rigid body; raise naming the missing ones."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                if self.frames and all(n in self.poses for n in self.names):
                    return
            time.sleep(0.02)
        with self._lock:
            frames, seen = self.frames, list(self.seen)
        if not frames:
            raise DrakeMfcError(f"motion capture {self.system.describe()}: no frame within {timeout:g} s"
                                + (f" ({self.error})" if self.error else ""))
        missing = [n for n in self.names if n not in self.poses]
        raise DrakeMfcError(f"motion capture {self.system.describe()}: no rigid body named "
                            f"{', '.join(missing)} (it tracks: {', '.join(seen) or 'nothing'})")

    def attach(self, name: str, link: DroneLink) -> None:
        with self._lock:
            self.links[name] = link

    def detach(self, name: str) -> None:
        with self._lock:
            self.links.pop(name, None)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        for bc, _ in self.radios.values():
            try:
                bc.close()
            except Exception:
                pass
        if self._proc is None:
            return
        self._proc.kill()
        try:
            self._proc.wait(timeout=2.0)
        except Exception:
            pass
