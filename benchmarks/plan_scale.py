"""How a plan's cost grows with the swarm: 10, 30 and 100 drones.

    python benchmarks/plan_scale.py [--sizes 10 30 100]

Each fleet is what ``drake-mfc fleet N --radios R --emulated`` lays out (the
separation budget's 0.5-m grid, the arena scaled where the grid outgrows the
swarm's box: 1.25x at 100), planned from the shipped moving-Gaussian policy
with the closed-loop check (RotorPy's SE(3) flight and the firmware
controller's flight). Prints per size: each stage's wall time (simulation,
fit, checks, the two closed-loop flights), the process's CPU time, its peak
memory, the verdict at the scenario's repulsion and, where that is refused on
separation, what ``--c-rep auto`` finds and its cost. One run each on this
machine (2 cores); writes benchmarks/results/plan_scale.md.
"""
from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RADIOS = {10: 1, 30: 3, 100: 7}


def one(n: int, scenario, arena) -> dict:
    from drake_mfc.core.errors import PlanError
    from drake_mfc.flight.config import Fleet
    from drake_mfc.flight.planning.layout import fleet_document, layout
    from drake_mfc.flight.planning.plan import make_plan, plan_smallest_repulsion

    lay = layout(n, arena, radios=RADIOS.get(n, max(1, -(-n // 15))), emulated=True)
    fleet = Fleet.from_dict(fleet_document(lay), f"{n} drones")
    c0, w0 = time.process_time(), time.perf_counter()
    try:
        plan, verdict = make_plan(scenario, lay.arena, fleet), "passes"
    except PlanError as e:
        plan = e.plan
        verdict = "refused: " + ", ".join(c.name for c in plan.checks if not c.ok)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    r = {"n": n, "radios": RADIOS.get(n), "factor": lay.factor, "verdict": verdict, "wall": wall, "cpu": cpu,
         "timings": dict(plan.timings), "se3": plan.closed.seconds if plan.closed else 0.0,
         "firmware": plan.closed.firmware.seconds if plan.closed and plan.closed.firmware else 0.0,
         "pieces": plan.polys[0].n_pieces, "duration": plan.duration}
    if verdict != "passes" and set(verdict.split(": ")[1].split(", ")) <= {"separation", "separation_budget",
                                                                          "flown_separation"}:
        w1 = time.perf_counter()
        best, tries = plan_smallest_repulsion(scenario, lay.arena, fleet)
        r["auto"] = {"c_rep": best.scenario.avoidance.c_rep, "tries": len(tries), "wall": time.perf_counter() - w1}
    r["rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return r


def main() -> None:
    from drake_mfc.flight.config import Arena
    from drake_mfc.scenario import Scenario

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 100])
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/plan_scale.md"))
    a = ap.parse_args()
    arena = Arena.load(ROOT / "flight/arena.yaml")
    scenario = Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml")
    one(10, scenario, arena)                                   # compile the kernels outside the figures
    rows = []
    for n in a.sizes:
        rows.append(one(n, scenario, arena))
        print(rows[-1], flush=True)
    lines = ["| drones (radios, arena scale) | simulation | fit | checks | closed loop: SE(3) + firmware | "
             "plan wall (CPU) | verdict at c_rep 0.03 | --c-rep auto |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r["timings"]
        auto = (f"c_rep {r['auto']['c_rep']:.4g} after {r['auto']['tries']} plans, {r['auto']['wall']:.1f} s"
                if "auto" in r else "-")
        lines.append(f"| {r['n']} ({r['radios']}, {r['factor']:g}x) | {t.get('simulation', 0):.2f} s | "
                     f"{t.get('fit', 0):.2f} s | {t.get('checks', 0):.2f} s | {r['se3']:.2f} + {r['firmware']:.2f} s | "
                     f"{r['wall']:.1f} s ({r['cpu']:.1f} s) | {r['verdict']} | {auto} |")
    peak = max(r["rss_gb"] for r in rows)
    durations = ", ".join(f"{r['duration']:.0f}" for r in rows)
    text = "\n".join([
        "# Plan cost against the swarm's size", "",
        "`python benchmarks/plan_scale.py` (2 cores, no GPU; one run, kernels compiled before the figures; the "
        "process's peak memory over all sizes " f"{peak:.2f} GB).", "",
        *lines, "",
        f"Every plan: {rows[0]['pieces']} pieces per drone; flights of {durations} s "
        "(the scaled arena's seconds per unit stretch the 100-drone flight with its metres). The simulation "
        "(the Drake diagram with the potential field, O(N^2) per substep), the pair checks (one compiled pass "
        "per sample over N(N-1)/2 pairs) and both closed-loop flights (one compiled loop per drone, "
        "O(N)) make the growth.", ""])
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
