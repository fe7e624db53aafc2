"""Emulated radios in processes of their own: ``upload --emulate`` of a fleet on
several loopback hosts (emulated radios) runs one ``drake-mfc emulate --radio
HOST`` process a radio, so the emulated drones' threads do not take the lab
process's interpreter lock from its cflib links (measured at 30 drones on 3
radios in one process: the start broadcast's copies spread over 219 ms, the
drones' starts over 122 ms). Each process serves its radio's drones (and its
broadcast address) exactly as :class:`.emulator.EmulatedFleet` does in process,
and writes its record when told to stop; :attr:`drones` reads them then."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

from ...core.errors import DrakeMfcError

#: seconds a radio process may take to serve (its imports included), and to write its record when stopped
READY_S, STOP_S = 60.0, 60.0
#: how often a radio process sends where its drones are (Hz): the emulated lab's motion capture
POSES_HZ = 100.0


def stream_poses(true_poses, addr: tuple[str, int], stop: threading.Event, hz: float = POSES_HZ) -> None:
    """Send ``true_poses()`` (``{name: (position, quaternion)}``) as one JSON datagram
    to ``addr`` ``hz`` times a second until ``stop``: what a radio process's drones
    would show a motion-capture system (:class:`PoseReceiver` reads it)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        while not stop.wait(1.0 / hz):
            try:
                sock.sendto(json.dumps({"bodies": true_poses()}).encode(), addr)
            except OSError:
                pass                                   # the lab is not listening (yet, or any more)
    finally:
        sock.close()


class PoseReceiver:
    """The lab's end of :func:`stream_poses`: a loopback UDP port; :meth:`true_poses`
    is the latest pose of every drone any radio process has sent."""

    def __init__(self):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.settimeout(0.5)
        self.addr = self._sock.getsockname()
        self._poses: dict = {}
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._read, name="emulated-poses", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._closed.is_set():
            try:
                data, _ = self._sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            try:
                bodies = json.loads(data)["bodies"]
            except (ValueError, KeyError, TypeError):
                continue
            self._poses = {**self._poses, **bodies}        # replaced whole: readers need no lock

    def true_poses(self) -> dict:
        return dict(self._poses)

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=1.0)
        self._sock.close()


def _drain(stream, tail: list[str], keep: int = 200) -> None:
    for line in stream:
        tail.append(line)
        if len(tail) > keep:
            del tail[:-keep]


class RecordedDrone:
    """One emulated drone as its radio's process recorded it."""

    def __init__(self, record: dict, host: str):
        self.record, self.host = record, host
        self.t0 = float(record.get("t0", 0.0))
        self.events = record.get("log", [])

    def summary(self) -> dict:
        return {k: v for k, v in self.record.items() if k not in ("log", "t0")}


class RadioProcesses:
    """A context manager: one emulator process for each loopback host of the
    fleet file's URIs."""

    def __init__(self, fleet, fleet_file: str, rate: float | None):
        self.fleet, self.fleet_file, self.rate = fleet, str(fleet_file), rate
        self.hosts: dict[str, list[str]] = {}
        for r in fleet.robots:
            self.hosts.setdefault(urlparse(r.uri).hostname, []).append(r.name)
        self.radios = {h: None for h in self.hosts}
        self._dir = Path(tempfile.mkdtemp(prefix="drake-mfc-radios-"))
        self._procs: dict[str, subprocess.Popen] = {}
        self._drones: dict[str, RecordedDrone] | None = None
        self.errors: list[str] = []
        self._tails: dict[str, list[str]] = {}
        self._lock = threading.Lock()
        self._poses: PoseReceiver | None = None

    def true_poses(self) -> dict:
        """Where every drone of every radio is (its process's latest word): the emulated lab's motion capture."""
        return self._poses.true_poses() if self._poses is not None else {}

    def __enter__(self) -> "RadioProcesses":
        try:
            # where the drones are, only for a fleet that motion capture positions (700 datagrams a second
            # from seven radios would otherwise take the lab's interpreter from its links for nothing)
            if any(self.fleet.uses_mocap(n) for n in self.fleet.names):
                self._poses = PoseReceiver()
            for host in self.hosts:
                cmd = [sys.executable, "-m", "drake_mfc", "emulate", "--fleet", self.fleet_file, "--radio", host,
                       "--rate", str(self.rate or 0), "--record", str(self._dir / f"{host}.json")]
                if self._poses is not None:
                    cmd += ["--poses-to", f"{self._poses.addr[0]}:{self._poses.addr[1]}"]
                self._procs[host] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                                     text=True)
            t_end = time.monotonic() + READY_S
            for host, p in self._procs.items():
                out = []
                while True:
                    if time.monotonic() > t_end:
                        raise DrakeMfcError(f"the emulated radio {host} did not start within {READY_S:g} s")
                    line = p.stdout.readline()
                    if not line:
                        raise DrakeMfcError(f"the emulated radio {host} stopped: {''.join(out)[-500:]}")
                    out.append(line)
                    if line.startswith("Ctrl-C to stop"):
                        break
                # keep reading what it prints (warnings, its report at the end): a full pipe would block it
                self._tails[host] = tail = []
                threading.Thread(target=_drain, args=(p.stdout, tail), name=f"radio-{host}-out", daemon=True).start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop every radio (its record written) and read the records."""
        with self._lock:
            if self._drones is not None:
                return
            for p in self._procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            drones = {}
            t_end = time.monotonic() + STOP_S               # one bound for all of them, not one each
            for host, p in self._procs.items():
                try:
                    p.wait(timeout=max(0.1, t_end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
                out = "".join(self._tails.get(host, [])[-20:])
                rec = self._dir / f"{host}.json"
                if rec.exists():
                    for name, r in json.loads(rec.read_text()).items():
                        drones[name] = RecordedDrone(r, host)
                else:
                    self.errors.append(f"the emulated radio {host} wrote no record (exit {p.returncode}): "
                                       f"{(out or '')[-400:]}")
            self._drones = drones
            if self._poses is not None:
                self._poses.close()

    @property
    def drones(self) -> dict[str, RecordedDrone]:
        """Every drone's record (the radios are stopped first: read it at the end)."""
        self.close()
        return self._drones


__all__ = ["RadioProcesses", "RecordedDrone", "PoseReceiver", "stream_poses", "POSES_HZ"]
