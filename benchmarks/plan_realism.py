"""Plan realism: what the closed-loop check costs and finds, for the default and the
paper's 100-epoch plan, the departure before and after the ramp, and the formats.

    python benchmarks/plan_realism.py

In one run, on this machine:

- the default plan (diagrams/moving_gaussian_flight.yaml, 60 epochs) and the
  paper's 100-epoch moving Gaussian (diagrams/moving_gaussian.yaml) with
  flight/arena.yaml and flight/crazyflies.yaml: the plan's own time (simulate,
  fit, check) beside the closed-loop check's, tracking error, thrust, motors,
  tilt, flown separation, the separation budget;
- the default plan without the ramp (ramp_duration 0, jerk limit lifted) against
  the shipped ramp: the largest tracking error in the first 2 s of the trajectory
  and the peak jerk of the pieces there;
- the closed loop windowed in time against straight through (time, largest
  difference);
- the trajectory formats: bytes per drone for each plan, and how many 2-epoch
  pieces each holds in 4096 bytes.

Writes benchmarks/results/plan_realism.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def figures(plan) -> dict:
    cl, m, b = plan.closed, plan.margins, plan.budget
    tl = cl.timeline
    w = cl.worst("max_error")
    tg = np.linspace(0, 2.0, 2001)
    jerk = max(float(np.linalg.norm(p.evaluate(tg, 3)[:, :3], axis=1).max()) for p in plan.polys)
    return {
        "epochs": plan.epochs, "duration": plan.duration, "format": plan.trajectory_format,
        "bytes": max(len(i) for i in plan.images), "pieces": plan.polys[0].n_pieces,
        "plan_s": sum(v for k, v in plan.timings.items() if k != "closed-loop check"),
        "check_s": plan.timings.get("closed-loop check", float("nan")),
        "max_err": w["max_error"], "max_err_where": f"{w['name']} at {w['max_error_t'] - tl['start']:.2f} s",
        "rms": max(d["rms_error"] for d in cl.per_drone),
        "thrust": cl.worst("peak_thrust")["peak_thrust"], "thrust_max": cl.limits["thrust_max"],
        "hover": cl.limits["hover_thrust"],
        "motor": cl.worst("peak_motor")["peak_motor"] / cl.limits["rotor_speed_max"],
        "tilt": cl.worst("peak_tilt")["peak_tilt"],
        "planned_sep": m["separation"]["value"], "flown_sep": m["flown_separation"]["value"],
        "budget": b, "departure_err": cl.error_in(tl["start"], tl["start"] + 2.0), "departure_jerk": jerk,
        "windows": cl.windows,
    }


def main() -> None:
    from drake_mfc.flight.planning.closedloop import fly
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.scenario import Scenario

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/plan_realism.md"))
    a = ap.parse_args()
    arena, fleet = Arena.load(ROOT / "flight/arena.yaml"), Fleet.load(ROOT / "flight/crazyflies.yaml")
    rows = {}
    for label, path in (("default (60 epochs)", "diagrams/moving_gaussian_flight.yaml"),
                        ("paper (100 epochs)", "diagrams/moving_gaussian.yaml")):
        rows[label] = figures(make_plan(Scenario.load(ROOT / path), arena, fleet))
        print(label, {k: v for k, v in rows[label].items() if k != "budget"}, flush=True)
    no_ramp = dataclasses.replace(arena, ramp_duration=0.0, j_max=1000.0)
    flat = make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), no_ramp, fleet)
    rows["default, no ramp"] = figures(flat)
    print("no ramp", {k: v for k, v in rows["default, no ramp"].items() if k != "budget"}, flush=True)
    # windowed against straight through, on the default plan's pieces
    default = make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), arena, fleet)
    t0 = time.perf_counter()
    straight = fly(default.polys, default.names, fleet.initial_positions, arena, window=None)
    t_straight = time.perf_counter() - t0
    diff = float(np.abs(straight.position - default.closed.position).max())

    lines = ["| | default (60 epochs) | paper (100 epochs) | default without the ramp |", "|---|---|---|---|"]
    keys = ("default (60 epochs)", "paper (100 epochs)", "default, no ramp")

    def row(name, fmt):
        lines.append(f"| {name} | " + " | ".join(fmt(rows[k]) for k in keys) + " |")

    row("flight (s), format, bytes per drone", lambda r: f"{r['duration']:.0f}, {r['format']} {r['pieces']} "
                                                         f"pieces, {r['bytes']}")
    row("plan: simulate + fit + check (s)", lambda r: f"{r['plan_s']:.2f}")
    row("closed-loop check (s)", lambda r: f"{r['check_s']:.2f}")
    row("largest tracking error (m)", lambda r: f"{r['max_err']:.4f} ({r['max_err_where']})")
    row("worst drone's RMS error (m)", lambda r: f"{r['rms']:.4f}")
    row("peak thrust (N; hover, limit)", lambda r: f"{r['thrust']:.3f} ({r['hover']:.3f}, {r['thrust_max']:.3f})")
    row("peak commanded motor speed (of top)", lambda r: f"{r['motor']:.2f}")
    row("peak tilt (deg)", lambda r: f"{r['tilt']:.1f}")
    row("closest pair planned / flown (m, ellipsoid)", lambda r: f"{r['planned_sep']:.3f} / {r['flown_sep']:.3f}")
    row("budget: planned - tracking - start = left (m)",
        lambda r: f"{r['budget'].planned:.3f} - {r['budget'].tracking:.3f} - {r['budget'].start:.3f} = "
                  f"{r['budget'].remaining:.3f} (>= {r['budget'].required:g})")
    row("departure: largest error in the first 2 s (m)", lambda r: f"{r['departure_err']:.4f}")
    row("departure: peak jerk in the first 2 s (m/s^3)", lambda r: f"{r['departure_jerk']:.2f}")
    cap_poly = 4096 // 132
    cap_comp = (4096 - 8 - 3) // 31
    text = "\n".join([
        "# Plan realism", "", "`python benchmarks/plan_realism.py` (2 cores, no GPU; one run).", "",
        *lines, "",
        f"Closed loop on the default plan's pieces: windowed {default.timings['closed-loop check']:.2f} s "
        f"({default.closed.windows}) against straight through {t_straight:.2f} s "
        f"({t_straight / default.timings['closed-loop check']:.1f}x); largest position difference "
        f"{diff * 1000:.3f} mm.", "",
        f"Formats: a Poly4D piece is 132 bytes ({cap_poly} fit); a compressed segment with 7th-order x, y and "
        f"constant z, yaw is 31 bytes ({cap_comp} fit after the 8-byte start and the 3-byte terminator), "
        f"{cap_comp / cap_poly:.1f}x as many; its millimetre control points move the path by at most 0.5 mm "
        f"(fit tolerance {arena.fit_tolerance:g} m). The 100-epoch plan needs "
        f"{rows['paper (100 epochs)']['pieces']} pieces: {rows['paper (100 epochs)']['bytes']} bytes compressed, "
        f"{rows['paper (100 epochs)']['pieces'] * 132} as Poly4D (does not fit).", ""])
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
