"""Flight pipeline timings: plan (simulation, fit, checks, write) and the upload of
10 emulated Crazyflies, sequential against parallel, in one run.

    python benchmarks/flight.py [--repeats 3]

Plan: the default flight scenario (moving Gaussian, shipped policy, open loop,
10 drones, 60 epochs, 30 pieces each) with flight/arena.yaml and
flight/crazyflies.yaml. Upload: the same plan to 10 emulated drones on loopback
UDP (stock cflib), byte-exact read-back included. Best of ``--repeats``; writes
benchmarks/results/flight.md.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.twin.emulator import EmulatedFleet
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.flight.formats.planfile import read_plan, write_plan
    from drake_mfc.flight.lab.upload import upload
    from drake_mfc.scenario import Scenario

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/flight.md"))
    a = ap.parse_args()
    arena, fleet = Arena.load(ROOT / "flight/arena.yaml"), Fleet.load(ROOT / "flight/crazyflies.yaml")
    scn = Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml")
    best: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "plan.mcap"
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            plan = make_plan(scn, arena, fleet)
            t1 = time.perf_counter()
            write_plan(plan, out)
            t2 = time.perf_counter()
            pf = read_plan(out)
            t3 = time.perf_counter()
            row = {**{f"plan: {k}": v for k, v in plan.timings.items()}, "plan: write MCAP": t2 - t1,
                   "plan: total (simulate, fit, check, write)": t2 - t0, "read plan (CRC checks)": t3 - t2}
            for k, v in row.items():
                best[k] = min(best.get(k, float("inf")), v)
        for mode in ("sequential", "parallel"):
            for _ in range(a.repeats):
                with EmulatedFleet.for_fleet(fleet):
                    rep, _ = upload(pf, fleet, parallel=mode == "parallel", progress=False)
                assert rep.ok, rep.failures
                key = f"upload 10 drones, {mode}"
                best[key] = min(best.get(key, float("inf")), rep.seconds)
    m = plan.margins
    lines = ["| step | seconds (best of %d) |" % a.repeats, "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in best.items()]
    ratio = best["upload 10 drones, sequential"] / best["upload 10 drones, parallel"]
    lines.append(f"| parallel speed-up | {ratio:.1f}x |")
    marg = ["", "Default plan margins:", "",
            f"- pieces per drone: {m['pieces_per_drone']} ({m['pieces_per_drone'] * 132} of 4096 bytes), "
            f"{m['duration_s']:.0f} s of flight",
            f"- closest approach: {m['separation']['value']:.3f} m ({m['separation']['where']}, limit "
            f"{m['separation']['limit']:g} m)",
            f"- peak speed: {m['speed']['value']:.3f} m/s (limit {m['speed']['limit']:g})",
            f"- peak acceleration: {m['acceleration']['value']:.3f} m/s^2 (limit {m['acceleration']['limit']:g})",
            f"- worst fit error: {m['fit_error']['value']:.4f} m ({m['fit_error']['where']} at "
            f"t = {m['fit_error']['t']:.2f} s; tolerance {m['fit_error']['limit']:g} m)",
            f"- closest to the arena bounds: {-m['bounds']['value']:.3f} m inside"]
    text = "\n".join(lines + marg) + "\n"
    print(text)
    p = Path(a.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("# Flight pipeline timings\n\n`python benchmarks/flight.py`\n\n" + text)
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
