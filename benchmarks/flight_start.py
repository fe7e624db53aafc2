"""Time from ``upload`` to take-off for the default 10-drone fleet on one emulated
radio, with a cold and a warm TOC cache, in one run.

    python benchmarks/flight_start.py [--rate 1000] [--repeats 1]

Each run: the emulated fleet (flight/crazyflies.yaml, drones standing on their
initial_position, one shared radio at ``--rate`` round trips a second), then
``upload(preflight=True)`` (connect, set-up from the fleet file, trajectory
write and read-back, estimator settle, pre-flight checks) and ``fly`` until the
take-off packets are sent (arming included). Cold: an empty TOC cache (every
drone downloads about 420 parameter and 700 log entries); warm: the same
cache again. Each with cflib's stock connect (every parameter's value read
before the first write) and with the link's (values read only when asked for).
The flight itself is a 2-second plan. Writes benchmarks/results/flight_start.md.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one(pf, fleet, arena, cache, rate, read_all_params: bool) -> dict:
    import resource

    from drake_mfc.flight.lab.phases import fly_plan
    from drake_mfc.flight.lab.link import CflibBackend
    from drake_mfc.flight.lab.upload import upload
    from drake_mfc.flight.twin.emulator import EmulatedFleet

    marks = {}
    backend = CflibBackend(read_all_params=read_all_params)
    with EmulatedFleet.for_fleet(fleet, rate=rate) as emu:
        t0 = time.monotonic()
        c0 = resource.getrusage(resource.RUSAGE_SELF)
        rep, links = upload(pf, fleet, arena=arena, preflight=True, keep_links=True, toc_cache=cache,
                            progress=False, backend=backend)
        c1 = resource.getrusage(resource.RUSAGE_SELF)
        marks["CPU s of the upload (process)"] = c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime
        marks["packets per drone"] = sum(d.received for d in emu.drones.values()) / len(emu.drones)
        assert rep.ok, rep.failures
        marks["upload + pre-flight"] = time.monotonic() - t0

        def log(msg):
            if msg.startswith("take off") and "take-off sent" not in marks:
                marks["take-off sent"] = time.monotonic() - t0
        fly_plan(pf, links, fleet, arena, log=log, backend=backend)
    return marks


def main() -> None:
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.flight.formats.planfile import read_plan, write_plan
    from drake_mfc.scenario import Scenario

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="emulated radio round trips per second")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/flight_start.md"))
    a = ap.parse_args()
    arena = Arena.load(ROOT / "flight/arena.yaml")
    fleet = Fleet.load(ROOT / "flight/crazyflies.yaml")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        plan = Path(tmp) / "short.mcap"
        write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), arena, fleet, epochs=4),
                   plan)
        pf = read_plan(plan)
        for r in range(a.repeats):
            row = {}
            for eager in (True, False):          # cflib's stock connect (every value read), then the link's
                cache = Path(tmp) / f"toc{r}-{eager}"
                row[eager] = (one(pf, fleet, arena, cache, a.rate, eager), one(pf, fleet, arena, cache, a.rate, eager))
                print(f"run {r}, read_all_params={eager}: cold {row[eager][0]}, warm {row[eager][1]}", flush=True)
            rows.append(row)
    best = lambda eager, i, k: min(row[eager][i][k] for row in rows)
    lines = [f"10 drones, one emulated radio at {a.rate:g} round trips/s, best of {a.repeats}; cflib's stock connect "
             "(every parameter value read before the first write) against the link's (values read only when asked "
             "for), measured in the same run", "",
             "| from upload | TOC cache | stock cflib | drake-mfc link | link / stock |", "|---|---|---|---|---|"]
    for k in ("upload + pre-flight", "take-off sent", "CPU s of the upload (process)", "packets per drone"):
        for i, cache in ((0, "cold"), (1, "warm")):
            lines.append(f"| {k} | {cache} | {best(True, i, k):.2f} | {best(False, i, k):.2f} | "
                         f"{best(False, i, k) / best(True, i, k):.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    p = Path(a.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("# Upload to take-off\n\n`python benchmarks/flight_start.py`\n\n" + text)
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
