"""The default plan flown through the firmware's own controller: motor commands at the joints.

    python benchmarks/firmware_controller.py

Fits the default plan (the shipped policy, flight/arena.yaml, flight/crazyflies.yaml)
three ways, jerk-continuous Poly4D pieces (what ships), acceleration-continuous
Poly4D pieces (C2 joints, as before issue 34) and jerk-continuous compressed
pieces, and flies each through :mod:`drake_mfc.flight.planning.firmware` (the
high-level commander's jerk-to-rate feed-forward, the Mellinger controller with
its ``kd_omega_rp`` derivative term, power distribution, battery compensation,
cap; RotorPy's Crazyflie). Prints, per fit: the largest jerk step at a joint,
the largest uncapped motor command at the joints (within 50 ms after a piece
starts) and between them, the time any motor spent past full scale, the
firmware flight's tracking error, the SE(3) check's tracking error, the
closed-loop check's verdict and the firmware flight's cost. Writes
benchmarks/results/firmware_controller.md.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def jerk_step(polys) -> float:
    out = 0.0
    for p in polys:
        for b in p.starts[1:]:
            a, c = p.evaluate([b - 1e-7], 3)[0, :3], p.evaluate([b + 1e-7], 3)[0, :3]
            out = max(out, float(np.linalg.norm(a - c)))
    return out


def main() -> None:
    from drake_mfc.core.errors import PlanError
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.firmware import UINT16_MAX
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.scenario import Scenario

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/firmware_controller.md"))
    a = ap.parse_args()
    arena, fleet = Arena.load(ROOT / "flight/arena.yaml"), Fleet.load(ROOT / "flight/crazyflies.yaml")
    scenario = Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml")
    fits = {"jerk-continuous Poly4D (shipped)": {"fit_continuity": "jerk"},
            "acceleration-continuous Poly4D (C2)": {"fit_continuity": "acceleration"},
            "jerk-continuous compressed": {"fit_continuity": "jerk", "trajectory_format": "compressed"}}
    rows = []
    for label, change in fits.items():
        t0 = time.perf_counter()
        try:
            plan, verdict = make_plan(scenario, arena.merged(change), fleet), "passes"
        except PlanError as e:
            plan = e.plan
            verdict = "refused: " + ", ".join(c.name for c in plan.checks if not c.ok)
        t_plan = time.perf_counter() - t0
        fw = plan.closed.firmware
        j, b = fw.worst("peak_motor_at_joints"), fw.worst("peak_motor_between_joints")
        t_start = fw.timeline["start"]
        rows.append({
            "label": label, "verdict": verdict, "jerk_step": jerk_step(plan.polys),
            "joints": j["peak_motor_at_joints"], "joints_where": f"{j['name']}, t = {j['peak_motor_at_joints_t'] - t_start:.2f} s",
            "between": b["peak_motor_between_joints"],
            "saturated_ms": 1000 * max(d["saturated_s"] for d in fw.per_drone),
            "fw_error": max(d["max_error"] for d in fw.per_drone),
            "se3_error": plan.closed.worst("max_error")["max_error"],
            "fw_s": fw.seconds, "plan_s": t_plan, "hover": fw.hover_command, "model": fw.model,
        })
        print(rows[-1], flush=True)
    lines = ["| | " + " | ".join(r["label"] for r in rows) + " |", "|---|" + "---|" * len(rows)]

    def row(name, fmt):
        lines.append(f"| {name} | " + " | ".join(fmt(r) for r in rows) + " |")

    row("largest jerk step at a joint (m/s^3)", lambda r: f"{r['jerk_step']:.2f}")
    row(f"peak motor command at the joints (of {UINT16_MAX})", lambda r: f"{r['joints']:.0f} ({r['joints_where']})")
    row("peak motor command between the joints", lambda r: f"{r['between']:.0f}")
    row("time past full scale, worst drone (ms)", lambda r: f"{r['saturated_ms']:.0f}")
    row("firmware flight: largest tracking error (m)", lambda r: f"{r['fw_error']:.4f}")
    row("SE(3) check: largest tracking error (m)", lambda r: f"{r['se3_error']:.4f}")
    row("the plan", lambda r: r["verdict"])
    row("firmware flight, 10 drones (s) / whole plan (s)", lambda r: f"{r['fw_s']:.2f} / {r['plan_s']:.1f}")
    text = "\n".join([
        "# The firmware's controller at the joints", "",
        "`python benchmarks/firmware_controller.py` (2 cores, no GPU; one run). Model: "
        f"{rows[0]['model']}; hover command massThrust x mass x g = {rows[0]['hover']:.0f}. "
        "Times in the table are from the trajectory start (take-off 3.5 s before).", "",
        *lines, "",
        "A jerk step J at a joint steps the high-level commander's rate setpoint by about J / g within one "
        "2-ms controller period; `kd_omega_rp` (200) makes that 200 x (J / g) / 0.002 of moment, clamped to "
        "+-32000, and the legacy power distribution adds half of the roll and half of the pitch moment to a "
        "motor: up to 32000 over the hover command when both axes step.", ""])
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
