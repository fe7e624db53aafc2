"""Motion capture at the swarm's size: 10, 30 and 100 tracked emulated drones on 1, 3 and 7 radios.

    python benchmarks/mocap_scale.py [--sizes 10 30 100] [--seconds 10] [--rate 25]

Per size: ``drake-mfc fleet N --radios R --emulated`` with motion capture enabled
for the robot type, the emulated radios as ``upload --emulate`` runs them (in
this process for one radio, a process a radio for several), the
``motioncapture`` package's mock system holding every drone's rigid body
(100 Hz; every fourth body without an orientation, a NaN quaternion as a
single-marker tracker reports it), and the lab's forwarder
(:class:`drake_mfc.flight.lab.setup.MocapForwarder`) at ``--rate`` with its
radios wired as the upload wires them (:func:`drake_mfc.flight.lab.upload.pack_mocap`:
packed poses and packed positions on each radio's broadcast). No cflib link is
opened: the forwarder only needs to know a drone is attached and not lost.

Measured over ``--seconds``: the frames the forwarder sent; the packets each
radio carried a second (counted at the sender, and the largest radio's share
of its 1,000 round trips); the pose rate every drone took (the emulated
drone's own count of external positions it accepted: the lowest and the
median over the drones, against the forwarder's frame rate), and which
packet kinds the drones read; CPU seconds of this process (the forwarder and
the mock reader's pipe; for one radio the emulator too) against wall seconds.
Beside it, for comparison only (arithmetic, not a run): the packets a radio
would carry with one pose packet a link. One run each, 2 cores; writes
benchmarks/results/mocap_scale.md.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

import yaml


ROOT = Path(__file__).resolve().parents[1]
RADIOS = {10: 1, 30: 3, 100: 7}
MOCAP_TYPE = {"motion_capture": {"enabled": True, "marker": "default", "dynamics": "default"},
              "big_quad": False, "battery": {"voltage_warning": 3.8, "voltage_critical": 3.7}}


class _Attached:
    """What the forwarder asks of an attached link here: whether it is lost."""

    def __init__(self):
        self.lost = threading.Event()


def run(n: int, work: Path, seconds: float, rate: float) -> dict:
    from drake_mfc.cli._flight import emulated_fleet
    from drake_mfc.flight.config import Arena, Fleet, MocapSystem
    from drake_mfc.flight.lab.link import CflibBackend
    from drake_mfc.flight.lab.radio import RADIO_ROUND_TRIPS, radio_of
    from drake_mfc.flight.lab.setup import MocapForwarder
    from drake_mfc.flight.lab.upload import pack_mocap
    from drake_mfc.flight.planning.layout import fleet_document, layout

    arena = Arena.load(ROOT / "flight/arena.yaml")
    radios = RADIOS.get(n, max(1, -(-n // 15)))
    lay = layout(n, arena, radios=radios, emulated=True, base_port=26000)
    doc = fleet_document(lay)
    doc["robot_types"] = {"cf21": MOCAP_TYPE}
    fleet = Fleet.from_dict(doc, f"{n} tracked emulated drones")
    fleet_file = work / f"fleet{n}.yaml"
    fleet_file.write_text(yaml.safe_dump(doc, sort_keys=False))
    no_orientation = set(fleet.names[3::4])
    bodies = ";".join(f"{r.name}({r.initial_position[0]},{r.initial_position[1]},0,"
                      f"{'nan,nan,nan,nan' if r.name in no_orientation else '1,0,0,0'})" for r in fleet.robots)
    system = MocapSystem("mock", (("rigid_bodies", bodies), ("frequency", "100")))
    out = {"n": n, "radios": radios, "emulator": "a process a radio" if radios > 1 else "in process"}
    with emulated_fleet(fleet, fleet_file) as emu:
        fwd = MocapForwarder(system, fleet.names, rate_hz=rate)
        try:
            fwd.check()
            warnings = pack_mocap(fwd, fleet, fleet.names, CflibBackend(udp_broadcasts=True))
            out["warnings"] = len(warnings)
            per_radio: dict[tuple, int] = {}
            for key, (bc, _ids) in fwd.radios.items():         # count at the sender, per radio
                send = bc.send_copy

                def counted(payload, port=8, channel=0, _send=send, _key=key):
                    per_radio[_key] = per_radio.get(_key, 0) + 1
                    _send(payload, port, channel)
                bc.send_copy = counted
            c0, w0, f0 = time.process_time(), time.perf_counter(), fwd.frames
            for name in fleet.names:
                fwd.attach(name, _Attached())
            time.sleep(seconds)
            for name in fleet.names:
                fwd.detach(name)
            wall, cpu, frames = time.perf_counter() - w0, time.process_time() - c0, fwd.frames - f0
        finally:
            fwd.close()
        time.sleep(0.3)
        summaries = {n: d.summary() for n, d in emu.drones.items()}   # several radios: their records (stops them)
    got = [summaries[nm].get("extpos_received", 0) / wall for nm in fleet.names]
    kinds = sorted({k for s in summaries.values() for k in s.get("events", {}) if k.startswith("extpos")})
    per_radio_s = {"/".join(str(k) for k in key[1:]): c / wall for key, c in per_radio.items()}
    busiest = max(per_radio_s.values()) if per_radio_s else 0.0
    biggest = max(sum(1 for r in fleet.robots if radio_of(r.uri) == key) for key in {radio_of(r.uri)
                                                                                       for r in fleet.robots})
    out.update(frame_hz=frames / wall, packets_per_radio_s=busiest, radio_share=busiest / RADIO_ROUND_TRIPS,
               one_a_link_per_radio_s=biggest * frames / wall, lowest_pose_hz=min(got),
               median_pose_hz=statistics.median(got), kinds=kinds, cpu_s=cpu, wall_s=wall,
               no_orientation=len(no_orientation))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 100])
    ap.add_argument("--seconds", type=float, default=10.0, help="how long each size is measured (default 10)")
    ap.add_argument("--rate", type=float, default=25.0, help="the forwarder's rate, Hz (default 25, the lab's)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/mocap_scale.md"))
    a = ap.parse_args()
    if a.seconds <= 0 or a.rate <= 0:
        ap.error(f"--seconds and --rate must be positive (got {a.seconds:g}, {a.rate:g})")
    work = Path(tempfile.mkdtemp(prefix="mocap_scale_"))
    rows = []
    try:
        for n in a.sizes:
            rows.append(run(n, work, a.seconds, a.rate))
            print(rows[-1], flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    lines = ["| drones (radios, emulator; without orientation) | frames sent | packets the busiest radio carried a "
             "second (its share of 1,000) | one packet a link would be | pose rate each drone took: lowest / median "
             "| packet kinds read | CPU / wall |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['n']} ({r['radios']}, {r['emulator']}; {r['no_orientation']}) | {r['frame_hz']:.1f} Hz | "
                     f"{r['packets_per_radio_s']:.0f} ({100 * r['radio_share']:.0f}%) | "
                     f"{r['one_a_link_per_radio_s']:.0f} | {r['lowest_pose_hz']:.1f} / {r['median_pose_hz']:.1f} Hz | "
                     f"{', '.join(r['kinds'])} | {r['cpu_s']:.1f} / {r['wall_s']:.1f} s |")
    text = "\n".join(["# Motion capture against the swarm's size", "",
                      f"`python benchmarks/mocap_scale.py --seconds {a.seconds:g} --rate {a.rate:g}` (2 cores; one run "
                      "each; the emulated radios as `upload --emulate` runs them: in the lab's process for one "
                      "radio, a process a radio for several).", "", *lines, ""])
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
