"""The whole lab flight of the default plan (ten drones, 62 s) on both backends of
the radio seam, in one run: stock cflib over UDP against the emulated drones
(real time), and the twin backend (the same firmware model in process, on a
simulated clock).

    python benchmarks/twin_flight.py [--repeats 1]

Each run: ``upload(preflight=True)`` (connect, set-up, write, read back,
define, estimator settle, on-board checks) then ``fly`` (arm, take off, start,
the watched trajectory, land). Prints and writes
benchmarks/results/twin_flight.md: wall seconds of each phase, the simulated
seconds the twin covered, the ratio of the two backends' wall times, and the
largest tracking error each flew.
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one(backend_name: str, plan, fleet, arena, cache) -> dict:
    from drake_mfc.flight.lab.phases import fly_plan, tracking_error
    from drake_mfc.flight.lab.upload import upload
    from drake_mfc.flight.twin.backend import TwinBackend
    from drake_mfc.flight.twin.emulator import EmulatedFleet

    def run(backend):
        t0 = time.perf_counter()
        rep, links = upload(plan, fleet, arena=arena, preflight=True, keep_links=True, toc_cache=cache,
                            progress=False, backend=backend)
        assert rep.ok, rep.failures
        t1 = time.perf_counter()
        fl = fly_plan(plan, links, fleet, arena, log=lambda m: None, backend=backend)
        t2 = time.perf_counter()
        err = max(e[:, 1].max() for e in tracking_error(plan, fl).values())
        return {"upload_s": t1 - t0, "fly_s": t2 - t1, "total_s": t2 - t0, "tracking_m": err}

    if backend_name == "twin":
        b = TwinBackend(fleet)
        out = run(b)
        out["simulated_s"] = b.clock.monotonic()
        return out
    with EmulatedFleet.for_fleet(fleet, rate=1000.0):
        out = run(None)
    out["simulated_s"] = float("nan")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/twin_flight.md")
    a = ap.parse_args()
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.formats.planfile import read_plan, write_plan
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.scenario import Scenario

    fleet, arena = Fleet.load(ROOT / "flight/crazyflies.yaml"), Arena.load(ROOT / "flight/arena.yaml")
    with tempfile.TemporaryDirectory() as tmp:
        pf = Path(tmp) / "plan.mcap"
        write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), arena, fleet,
                             closed_loop=False), pf)
        plan = read_plan(pf)
        rows = []
        for k in range(a.repeats):
            for name in ("cflib-udp", "twin"):
                cache = Path(tmp) / f"toc-{name}-{k}"
                if name == "cflib-udp":
                    one(name, plan, fleet, arena, cache)          # fills the TOC cache: the run measured is warm
                r = one(name, plan, fleet, arena, cache)
                rows.append((name, r))
                print(f"{name:10s} upload {r['upload_s']:6.1f} s  fly {r['fly_s']:6.1f} s  total {r['total_s']:6.1f} s"
                      f"  simulated {r['simulated_s']:6.1f} s  largest tracking error {r['tracking_m']:.4f} m",
                      flush=True)
    udp = min(r["total_s"] for n, r in rows if n == "cflib-udp")
    twin = min(r["total_s"] for n, r in rows if n == "twin")
    lines = ["# The lab flight on both backends of the radio seam", "",
             f"`python benchmarks/twin_flight.py --repeats {a.repeats}`; {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores; the default plan (10 drones, 62 s), warm TOC cache for cflib.", "",
             "| backend | upload (s) | fly (s) | total wall (s) | simulated (s) | largest tracking error (m) |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {r['upload_s']:.1f} | {r['fly_s']:.1f} | {r['total_s']:.1f} | {r['simulated_s']:.1f} | "
              f"{r['tracking_m']:.4f} |" for n, r in rows]
    lines += ["", f"Twin against cflib over UDP, best of each: {udp / twin:.1f}x less wall time."]
    a.out.write_text("\n".join(lines) + "\n")
    print(lines[-1])
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
