"""The tool's flights on the Crazyflie firmware itself (issue 47, section 4).

    bash scripts/build_sitl_firmware.sh          # prints PATH/cf2 (CrazySim's firmware, built here)
    python benchmarks/firmware_in_the_loop.py --firmware PATH/cf2 [--drones 3] [--flights 2] [--epochs 12]

Per flight, ``drake-mfc emulate --firmware PATH/cf2`` in a process of its own runs one firmware
instance a drone (software in the loop, flight/twin/sitl.py: the firmware's own estimator,
Mellinger controller, high-level commander and CRTP services; this project's airframe in place
of Gazebo), fresh for every flight so each starts on its spot; the tool flies it over stock
cflib's UDP driver in real time, as a lab over radios: the shipped policies of formation, the
moving Gaussian and task allocation, closed loop (``fly_closed_loop``) and open loop (plan,
upload, ``fly_plan``; task allocation has no open loop), the first ``--drones`` robots of the
default fleet (battery not monitored: the firmware has no power management), seeds 0, 1, ...

Per task and loop: the flown return (the task's reward of the estimates at each epoch) against
the diagram's prediction for the same spots, the largest tracking error (the estimate against
the setpoint, or the plan), the closed loop's decision latency and rounds late, the drones'
clock rates as the tool fits them, and the physics' pace against real time. Writes
benchmarks/results/firmware_in_the_loop.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
TASKS = ("formation", "moving_gaussian", "task_allocation")


def _fleet(folder: Path, n: int):
    from drake_mfc.flight.config import Fleet

    d = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    d["robots"] = dict(list(d["robots"].items())[:n])
    for t in d["robot_types"].values():
        t["battery"] = {"monitored": False}
    f = folder / f"fleet{n}.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    return f, Fleet.load(f)


class Instances:
    """``drake-mfc emulate --firmware`` for one flight: started, waited for, stopped (its summary kept)."""

    def __init__(self, firmware: str, fleet_file: Path, realtime: str):
        self.cmd = [sys.executable, "-m", "drake_mfc", "emulate", "--firmware", firmware, "--fleet", str(fleet_file),
                    "--realtime", realtime]
        self.out = ""

    def __enter__(self):
        self.p = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        t_end = time.monotonic() + 60
        for line in self.p.stdout:
            self.out += line
            if "Ctrl-C to stop" in line:
                return self
            if time.monotonic() > t_end:
                break
        raise RuntimeError(f"the firmware instances did not start:\n{self.out}")

    def __exit__(self, *exc):
        self.p.send_signal(signal.SIGINT)
        try:
            rest, _ = self.p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.p.kill()
            rest, _ = self.p.communicate()
        self.out += rest or ""
        m = re.search(r"physics: ([0-9.]+) of real time", self.out)
        self.physics = float(m.group(1)) if m else math.nan


def _cell(v) -> str:
    v = np.asarray([x for x in v if x == x], dtype=float)
    if not len(v):
        return "-"
    h = 1.96 * v.std(ddof=1) / math.sqrt(len(v)) if len(v) > 1 else float("nan")
    return f"{v.mean():.2f} ± {h:.2f}" if h == h else f"{v.mean():.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--firmware", required=True, help="PATH/cf2 (bash scripts/build_sitl_firmware.sh)")
    ap.add_argument("--drones", type=int, default=3)
    ap.add_argument("--flights", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--realtime", choices=("auto", "on", "off"), default="on",
                    help="emulate --firmware's --realtime (default on: at real-time priority even without a spare core)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/firmware_in_the_loop.md"))
    a = ap.parse_args()

    from closed_loop import closed_flight, open_flight

    from drake_mfc.core.errors import UploadError
    from drake_mfc.flight.config import Arena
    from drake_mfc.flight.lab.link import CflibBackend
    from drake_mfc.flight.planning.plan import plan_scenario
    from drake_mfc.scenario import Scenario

    arena = Arena.load(ROOT / "flight/arena.yaml")
    # the open loop's plans of 3 drones over 12 epochs pass their tracking check with smoother pieces (the
    # plan's own advice: fit_smoothing 0.003; at the default 0.001 formation's misses it by 1.4 mm)
    smooth = arena.merged({"fit_smoothing": 0.003})
    folder = Path(tempfile.mkdtemp(prefix="fitl-"))
    fleet_file, fleet = _fleet(folder, a.drones)
    os.environ.setdefault("DRAKE_MFC_TOC_CACHE", str(folder / "toc"))
    rows = []
    t_all = time.perf_counter()
    for task in TASKS:
        base = Scenario.load(ROOT / "diagrams" / f"{task}.yaml")
        s = plan_scenario(base, arena, fleet, a.epochs, control=None)
        for loop in ("closed", "open"):
            if loop == "open" and task == "task_allocation":
                continue
            runs = []
            for seed in range(a.flights):
                t0 = time.perf_counter()
                with Instances(a.firmware, fleet_file, a.realtime) as inst:
                    b = lambda fleet, faults: CflibBackend()          # noqa: E731 -- stock cflib, the URIs' UDP
                    try:
                        r = (closed_flight(s, arena, fleet, seed, backend=b) if loop == "closed"
                             else open_flight(base.replace(control="open_loop", steps=a.epochs), smooth, fleet, seed,
                                              folder, backend=b))
                    except (UploadError, AssertionError) as e:        # an aborted flight is a result, kept
                        r = {"ok": False, "faults": str(e).splitlines()[1:] or [str(e)], "flown": math.nan,
                             "predicted": math.nan, "tracking": math.nan, "clock_rates": {"-": math.nan}}
                r["physics"] = inst.physics
                r["realtime"] = "at real-time priority" in inst.out
                r["wall"] = time.perf_counter() - t0
                runs.append(r)
                print(f"{task} {loop} seed {seed}: flown {r['flown']:.3f} predicted {r['predicted']:.3f} ok {r['ok']} "
                      f"tracking {r['tracking']:.3f} m, clocks {min(r['clock_rates'].values()):.4f}-"
                      f"{max(r['clock_rates'].values()):.4f}, physics {r['physics']:.3f}, {r['wall']:.0f} s"
                      + (f", faults {r['faults']}" if r["faults"] else ""), flush=True)
            rows.append((task, loop, runs))
            raw = [{k: v for k, v in r.items() if k != "rewards"} for r in runs]
            with open(folder / "runs.jsonl", "a") as f:                    # the raw runs, kept as they come
                f.write(json.dumps({"task": task, "loop": loop, "runs": raw}, default=float) + "\n")
    lines = ["# The tool's flights on the Crazyflie firmware itself (software in the loop)", "",
             f"`python benchmarks/firmware_in_the_loop.py --firmware PATH/cf2 --drones {a.drones} --flights {a.flights} "
             f"--epochs {a.epochs} --realtime {a.realtime}`; CrazySim's firmware (llanesc/crazyflie-firmware sitl-release 6a4d2d00, CRTP "
             f"protocol 7, built by scripts/build_sitl_firmware.sh), {a.drones} instances "
             f"({'at' if rows and rows[0][2][0].get('realtime') else 'not at'} real-time priority), this project's airframe "
             f"(flight/twin/sitl.py), stock cflib over UDP in real time; the open loop's plans with fit_smoothing 0.003; "
             f"{os.cpu_count()} cores; "
             f"{time.strftime('%Y-%m-%d')}; {time.perf_counter() - t_all:.0f} s in all.", "",
             "| task | loop | flights landed | flown return | predicted (diagram, same spots) | flown / predicted | "
             "largest tracking error (m) | decision latency median / worst (ms) | rounds late | drones' clock rate "
             "(fitted) | physics pace |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    lines_faults: list[str] = []
    for task, loop, runs in rows:
        lat = [r["latency"] for r in runs if "latency" in r]
        ratio = [r["flown"] / r["predicted"] for r in runs if r["predicted"] and r["ok"]]
        clocks = [v for r in runs for v in r["clock_rates"].values() if v == v] or [math.nan]
        lines.append(
            f"| {task} | {loop} | {sum(r['ok'] for r in runs)}/{len(runs)} | {_cell([r['flown'] for r in runs])} | "
            f"{_cell([r['predicted'] for r in runs])} | {_cell(ratio)} | "
            f"{max((r['tracking'] for r in runs if r['ok']), default=math.nan):.3f} | "
            + (f"{np.median([x['median_ms'] for x in lat]):.1f} / {max(x['worst_ms'] for x in lat):.1f} | "
               f"{sum(r.get('late', 0) for r in runs)} |" if lat else "- | - |")
            + f" {min(clocks):.4f}-{max(clocks):.4f} | {min(r['physics'] for r in runs):.3f} |")
        for r in runs:
            if not r["ok"]:
                lines_faults.append(f"- {task}, {loop}: {'; '.join(map(str, r['faults']))[:300]}")
    if lines_faults:
        lines += ["", "Flights that did not end well:"] + lines_faults
    lines += ["", "Tracking is the firmware's own estimate (its Kalman filter fed the airframe's pose as motion "
              "capture) against what it was commanded; the clock rate is the tool's fit of each drone's log stamps "
              "against the host's clock (1 % off is named in a flight's report)."]
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
