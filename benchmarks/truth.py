"""What flies is what was checked, and what the reports say happened (issue 43).

    python benchmarks/truth.py [--sizes 10 30 50 100] [--no-flight]

1. **Plans at the defaults.** For each size, the fleet ``drake-mfc fleet N
   --radios R --emulated`` lays out (with its scaled arena where the grid
   outgrows the swarm's box), planned as ``drake-mfc plan`` plans it with no
   option but the files (the scenario's repulsion, raised by
   :func:`plan_closing_separation` where that does not close the separation
   budget), beside the baseline measured in the same run: ``--c-rep auto``'s
   search of full plans (:func:`plan_smallest_repulsion`). Wall time of each,
   the repulsion each flies, its plans, the budget's margin.
2. **Tracking per controller.** The default plan (10 drones) through each
   model of the on-board controller that set-up may meet: the firmware's
   Mellinger chain (the plan's controller: set on board at set-up), the SE(3)
   check, against what the separation budget allows; the same plan flown on 10
   emulated drones over cflib (``upload --emulate --start --json``: the flown
   log's worst tracking, every sample at its drone's own time stamp); and the
   firmware's default PID, which no check models: set-up refuses it (the
   refusal is printed).

Writes benchmarks/results/truth.md. One run each on this machine (2 cores).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLIGHT = ROOT / "diagrams/moving_gaussian_flight.yaml"
RADIOS = {10: 1, 30: 2, 50: 4, 100: 7}


def _fleet(n: int, folder: Path) -> tuple[Path, Path]:
    """The fleet file and arena ``drake-mfc fleet`` writes for ``n`` emulated drones."""
    from drake_mfc.cli import main

    fleet, arena = folder / f"fleet{n}.yaml", folder / f"arena{n}.yaml"
    argv = ["fleet", str(n), "--radios", str(RADIOS.get(n, -(-n // 15))), "--emulated", "--out", str(fleet),
            "--arena-out", str(arena)]
    if main(argv) != 0:
        raise SystemExit(f"drake-mfc {' '.join(argv)} failed")
    return fleet, arena


def plans_at_defaults(n: int, folder: Path) -> dict:
    from drake_mfc.core.errors import PlanError
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import plan_closing_separation, plan_smallest_repulsion
    from drake_mfc.scenario import Scenario

    if n == 10:
        fleet, arena = Fleet.load(ROOT / "flight/crazyflies.yaml"), Arena.load(ROOT / "flight/arena.yaml")
    else:
        ff, af = _fleet(n, folder)
        fleet, arena = Fleet.load(ff), Arena.load(af)
    s = Scenario.load(FLIGHT)
    row = {"n": n}
    for key, search in (("default", plan_closing_separation), ("auto", plan_smallest_repulsion)):
        t0 = time.perf_counter()
        try:
            plan, tried = search(s, arena, fleet)
        except PlanError as e:
            row[key] = {"wall": time.perf_counter() - t0, "refused": str(e).splitlines()[0]}
            continue
        row[key] = {"wall": time.perf_counter() - t0, "c_rep": plan.scenario.avoidance.c_rep,
                    "full": sum(1 for _, w in tried if "pieces only" not in w),
                    "pieces": sum(1 for _, w in tried if "pieces only" in w),
                    "margin": plan.budget.remaining - plan.budget.required, "return": plan.episode_return}
        print(n, key, row[key], flush=True)
    return row


def tracking_per_controller(folder: Path, fly: bool) -> dict:
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.scenario import Scenario

    arena, fleet = Arena.load(ROOT / "flight/arena.yaml"), Fleet.load(ROOT / "flight/crazyflies.yaml")
    plan = make_plan(Scenario.load(FLIGHT), arena, fleet)
    cl = plan.closed
    out = {"se3": cl.worst("max_error")["max_error"], "firmware": cl.firmware.worst("max_error")["max_error"],
           "budget_tracking": plan.budget.tracking, "budget": plan.budget.describe()}
    if not fly:
        return out
    # the same plan on 10 emulated drones over stock cflib: the flown log's worst (drone-stamped samples)
    plan_file = folder / "default.mcap"
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "drake_mfc", "plan", "--out", str(plan_file), "--quiet"], check=True,
                   env=env, cwd=ROOT, capture_output=True)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "drake_mfc", "upload", str(plan_file), "--emulate", "--start",
                        "--json", "--quiet", "--toc-cache", str(folder / "toc")], env=env, cwd=ROOT,
                       capture_output=True, text=True)
    doc = json.loads(r.stdout)
    fl = doc.get("flight", {})
    out["emulated"] = {"ok": doc.get("ok"), "wall": time.perf_counter() - t0,
                       "worst": max((v for v in fl.get("tracking_error_max_m", {}).values() if v is not None),
                                    default=None),
                       "landed": fl.get("landed"), "stalls": len(fl.get("host_stalls", []))}
    # the firmware's default controller: a fleet file asking for PID is refused before anything is written
    import yaml

    d = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    d["all"]["firmware_params"]["stabilizer"]["controller"] = 1
    pid_fleet = folder / "pid.yaml"
    pid_fleet.write_text(yaml.safe_dump(d, sort_keys=False))
    r = subprocess.run([sys.executable, "-m", "drake_mfc", "upload", str(plan_file), "--fleet", str(pid_fleet),
                        "--emulate", "--json", "--quiet", "--toc-cache", str(folder / "toc")], env=env, cwd=ROOT,
                       capture_output=True, text=True)
    pdoc = json.loads(r.stdout)
    out["pid"] = {"rc": r.returncode, "stage": pdoc.get("stage"),
                  "why": next(iter(pdoc.get("failures", {}).values()), "")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 50, 100])
    ap.add_argument("--no-flight", action="store_true", help="skip the emulated flights")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/truth.md"))
    a = ap.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="drake-mfc-truth-"))
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.scenario import Scenario

    make_plan(Scenario.load(FLIGHT), Arena.load(ROOT / "flight/arena.yaml"), Fleet.load(ROOT / "flight/crazyflies.yaml"),
              epochs=4)                                          # compile the kernels outside the figures
    rows = [plans_at_defaults(n, folder) for n in a.sizes]
    tr = tracking_per_controller(folder, not a.no_flight)

    def cell(r: dict) -> str:
        if "refused" in r:
            return f"refused ({r['refused']}), {r['wall']:.1f} s"
        return (f"c_rep {r['c_rep']:.4g}, {r['full']} full + {r['pieces']} pieces-only plans, {r['wall']:.1f} s, "
                f"margin {r['margin']:.3f} m")

    lines = ["## Plans at the defaults (`fleet N --emulated`, then `plan`)", "",
             "| drones | plan at the defaults | `--c-rep auto` (baseline, same run) | time ratio |",
             "|---|---|---|---|"]
    for r in rows:
        ratio = r["default"]["wall"] / r["auto"]["wall"] if r["auto"].get("wall") else float("nan")
        lines.append(f"| {r['n']} | {cell(r['default'])} | {cell(r['auto'])} | {ratio:.2f} |")
    lines += ["", "## Tracking per controller (the default plan, 10 drones)", "",
              "| controller | model or flight | worst tracking | against |", "|---|---|---|---|",
              f"| Mellinger (stabilizer.controller 2, the plan's, set at set-up) | the firmware's chain "
              f"(planning/firmware.py) | {tr['firmware']:.4f} m | the budget allows {tr['budget_tracking'] / 2:.4f} m "
              "a drone |",
              f"| (SE(3) check) | RotorPy's SE(3) controller | {tr['se3']:.4f} m | closed_loop.max_tracking_error "
              "0.05 m |"]
    if "emulated" in tr:
        e = tr["emulated"]
        lines.append(f"| Mellinger | 10 emulated drones over cflib (the emulator follows its setpoints: this measures "
                     f"the lab path's timing, not the controller) | "
                     f"{e['worst']:.4f} m | ok {e['ok']}, landed {e['landed']}, host stalls {e['stalls']}, "
                     f"{e['wall']:.0f} s |" if e["worst"] is not None else f"| Mellinger | emulated | - | {e} |")
        p = tr["pid"]
        lines.append(f"| PID (stabilizer.controller 1, the firmware's default) | not modelled: refused at "
                     f"'{p['stage']}', exit {p['rc']} | - | {p['why'][:160]} |")
    lines += ["", f"Budget: {tr['budget']}", "",
              f"Machine: {os.uname().machine}, {os.cpu_count()} cores; `python benchmarks/truth.py`."]
    text = "# Truth: plans at the defaults, tracking per controller\n\n" + "\n".join(lines) + "\n"
    print(text)
    from drake_mfc.common.io import atomic_open

    with atomic_open(a.out, "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
