"""Flown against the diagram, and closed against open loop under faults (issue 46).

    python benchmarks/flown_faults.py [--flights 8] [--epochs 60] [--fault-flights 4] [--tasks ...]

On the default fleet (10 drones, flight/crazyflies.yaml) and arena, on the in-process twin (the
project's emulated firmware on a simulated clock; benchmarks/closed_loop.py says how it flies):

1. **Flown against the diagram.** Every task's shipped policy flown closed loop ``--flights``
   times (seeds 0, 1, ...), with the command path as shipped (the linear go_to leading with the
   field's velocity, ``feed_forward``) and with the smooth go_to alone (before it); beside each
   flight the diagram's prediction (the same scenario with its swarm plant, from the same spots).
   Mean and 95 % interval over the flights; the flown minus the diagram in % of the diagram's;
   "matches": within 3 % or inside the diagram's 95 % interval.
2. **Faults** (``--fault-flights`` seeds a task, tasks with an open loop): the same seed calm and
   with each fault at mid-flight, closed loop and open loop (the plan's trajectories): a drone that
   must leave (cf05's battery reads 3.5 V, below its type's voltage_critical), three drones
   (cf01, cf05, cf09) pushed 0.5 m, a lagging drone (cf05's motors give half the setpoint's
   velocity) and a drifting estimate (cf05's fused positions walk 0.05 m/s away from the truth).
   The return lost against the calm flight (the flown return from the drones' estimates) and the
   epochs until the per-epoch reward is back within 5 % of the calm one's; "aborted" where the
   watch landed everyone. The open loop's gust runs with flight.tracking_tolerance 0.8 m (at the
   default 0.3 its watch lands everyone on the push, which is what it does).

Writes benchmarks/results/flown_faults.md. One thread: NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

TASKS = ("formation", "moving_gaussian", "aggregation", "task_allocation")
FAULT_TASKS = ("formation", "moving_gaussian", "aggregation")
GUSTED = ("cf01", "cf05", "cf09")
ONE = "cf05"


def _ci(v) -> tuple[float, float]:
    v = np.asarray([x for x in v if x is not None and np.isfinite(x)], dtype=float)
    if not len(v):
        return math.nan, math.nan
    return float(v.mean()), float(1.96 * v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan


def _cell(v, digits=2) -> str:
    m, h = _ci(v)
    return "-" if math.isnan(m) else f"{m:.{digits}f} ± {h:.{digits}f}"


def faults_at(kind: str, t_mid: float):
    """The emulator's faults for one condition, ``t_mid`` s after the first command in the air."""
    from drake_mfc.flight.twin.emulator import Faults

    if kind == "calm":
        return {}
    if kind == "leave":
        return {ONE: Faults(battery_after=t_mid, battery_low=3.5)}
    if kind == "gust":
        return {n: Faults(push_after=t_mid, push=(0.5, 0.0, 0.0)) for n in GUSTED}
    if kind == "lag":
        return {ONE: Faults(weak_after=t_mid, weak=0.5)}
    if kind == "drift":
        return {ONE: Faults(estimate_drift_after=t_mid, estimate_drift_speed=0.05)}
    raise ValueError(kind)


FAULTS = ("leave", "gust", "lag", "drift")


def _guarded(fn, *a, **k) -> dict:
    """A flight's result, or ``{"aborted": why}`` where the watch landed everyone."""
    from drake_mfc.core.errors import UploadError

    try:
        return fn(*a, **k)
    except UploadError as e:
        return {"aborted": "; ".join(f"{n}: {w}" for n, w in list(e.failures.items())[:2])
                if hasattr(e, "failures") else str(e)}


def matches(flown, predicted) -> tuple[float, bool]:
    """(flown minus the diagram in % of |diagram|, within 3 % or inside the diagram's 95 % interval)."""
    fm, _ = _ci(flown)
    pm, ph = _ci(predicted)
    pct = 100.0 * (fm - pm) / abs(pm)
    return pct, abs(pct) <= 3.0 or abs(fm - pm) <= ph


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, default=8)
    ap.add_argument("--fault-flights", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--no-faults", action="store_true", help="part 1 only")
    ap.add_argument("--no-calm", action="store_true", help="part 2 only")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/flown_faults.md"))
    a = ap.parse_args()

    from closed_loop import closed_flight, open_flight, recovery_epochs

    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import plan_scenario
    from drake_mfc.scenario import Scenario

    arena, fleet = Arena.load(ROOT / "flight/arena.yaml"), Fleet.load(ROOT / "flight/crazyflies.yaml")
    windy = arena.merged({"flight": {"tracking_tolerance": 0.8}})
    t_all = time.perf_counter()
    calm_rows = []
    for task in [] if a.no_calm else a.tasks:
        s = plan_scenario(Scenario.load(ROOT / "diagrams" / f"{task}.yaml"), arena, fleet, a.epochs, control=None)
        row = {"task": task}
        for ff in (True, False):
            fl, pr, lin, sent, bad = [], [], 0, 0, 0
            for seed in range(a.flights):
                t0 = time.perf_counter()
                r = closed_flight(s, arena, fleet, seed, feed_forward=ff)
                fl.append(r["flown"])
                pr.append(r["predicted"])
                lin, sent, bad = lin + r["linear"], sent + r["sent"], bad + (not r["ok"])
                print(task, "feed-forward" if ff else "smooth", seed, f"flown {r['flown']:.3f} diagram "
                      f"{r['predicted']:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
            row["ff" if ff else "smooth"] = {"flown": fl, "predicted": pr, "linear": lin, "sent": sent, "bad": bad}
        calm_rows.append(row)

    fault_rows = []
    if not a.no_faults:
        folder = Path(tempfile.mkdtemp(prefix="flown_faults_"))
        for task in [t for t in FAULT_TASKS if t in a.tasks]:
            base = Scenario.load(ROOT / "diagrams" / f"{task}.yaml")
            cl_s = plan_scenario(base, arena, fleet, a.epochs, control=None)
            ol_s = base.replace(control="open_loop", steps=a.epochs)
            mid = cl_s.horizon // 2
            t_mid_cl = mid * cl_s.avoidance.dt * arena.seconds_per_unit
            res = {k: {"cl": [], "ol": []} for k in ("calm",) + FAULTS}
            for seed in range(a.fault_flights):
                calm_cl = _guarded(closed_flight, cl_s, arena, fleet, seed)
                calm_ol = _guarded(open_flight, ol_s, arena, fleet, seed, folder)
                res["calm"]["cl"].append(calm_cl)
                res["calm"]["ol"].append(calm_ol)
                t_mid_ol = calm_ol.get("t_mid", t_mid_cl)
                for kind in FAULTS:
                    t0 = time.perf_counter()
                    cl = _guarded(closed_flight, cl_s, arena, fleet, seed, faults_at(kind, t_mid_cl))
                    ol = _guarded(open_flight, ol_s, windy if kind == "gust" else arena, fleet, seed, folder,
                                  faults_at(kind, t_mid_ol))
                    for key, got, calm in (("cl", cl, calm_cl), ("ol", ol, calm_ol)):
                        if "aborted" in got or "aborted" in calm:
                            got = {**got, "lost": None, "recovered": None}
                        else:
                            got = {**got, "lost": calm["flown"] - got["flown"],
                                   "recovered": recovery_epochs(got["rewards"], calm["rewards"], mid)}
                        res[kind][key].append(got)
                    print(task, kind, seed, "closed", "aborted" if "aborted" in cl else f"{cl['flown']:.3f}",
                          "open", "aborted" if "aborted" in ol else f"{ol['flown']:.3f}",
                          f"({time.perf_counter() - t0:.0f} s)", flush=True)
            fault_rows.append((task, mid, res))

    lines = ["# Flown against the diagram, and closed against open loop under faults", "",
             f"`python benchmarks/flown_faults.py {' '.join(sys.argv[1:-2] if '--out' in sys.argv else sys.argv[1:])}`; "
             "the default fleet (10 drones) and arena on the twin (simulated clock), the shipped "
             f"policies (the observer's N0 from their headers); {time.strftime('%Y-%m-%d')}, "
             f"{time.perf_counter() - t_all:.0f} s on 2 cores.", "",
             ]
    if calm_rows:
        lines += [f"## Flown against the diagram, closed loop, {a.flights} flights a task", "",
                  "| task | command path | flown | the diagram (same spots) | flown - diagram | matches (3 % or inside "
                  "the diagram's 95 %) | linear go_tos of all sent | flights not ok |", "|---|---|---|---|---|---|---|---|"]
    for row in calm_rows:
        for key, what in (("ff", "linear go_to, the field's velocity fed forward (shipped)"),
                          ("smooth", "smooth go_to only (before)")):
            r = row[key]
            pct, ok = matches(r["flown"], r["predicted"])
            lines.append(f"| {row['task']} | {what} | {_cell(r['flown'])} | {_cell(r['predicted'])} | {pct:+.1f} % | "
                         f"{'yes' if ok else '**no**'} | {r['linear']} of {r['sent']} | {r['bad']} |")
    if fault_rows:
        lines += ["", f"## Faults at mid-flight, {a.fault_flights} flights a task: the return lost against the same "
                      "seed's calm flight (positive: worse), epochs to recover", "",
                  "| task | fault | closed loop: lost | open loop: lost | closed: epochs to recover | open: epochs to "
                  "recover | closed: aborted | open: aborted |", "|---|---|---|---|---|---|---|---|"]
        for task, mid, res in fault_rows:
            for kind in FAULTS:
                cl, ol = res[kind]["cl"], res[kind]["ol"]
                rec = lambda rs: _cell([r["recovered"] for r in rs if r.get("recovered") is not None], 1)  # noqa
                ab = lambda rs: f"{sum('aborted' in r for r in rs)} of {len(rs)}"  # noqa
                lines.append(f"| {task} | {kind} | {_cell([r['lost'] for r in cl])} | {_cell([r['lost'] for r in ol])} | "
                             f"{rec(cl)} | {rec(ol)} | {ab(cl)} | {ab(ol)} |")
        why = {r["aborted"] for _, _, res in fault_rows for k in FAULTS for key in ("cl", "ol")
               for r in res[k][key] if "aborted" in r}
        if why:
            lines += ["", "Why the aborted flights landed (first two drones named): " + " / ".join(sorted(why)[:6])]
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
