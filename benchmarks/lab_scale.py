"""The whole lab flight at 10, 30 and 100 emulated drones on 1, 3 and 7 radios.

    python benchmarks/lab_scale.py [--sizes 10 30 100]

Per size, as a lab would run it: ``drake-mfc fleet N --radios R --emulated``
(the arena scaled where the grid needs it), the plan (the shipped policy,
c_rep 0.05: the scenario's 0.03 leaves the budget short at 30 and 100 drones,
measured in benchmarks/results/plan_scale.md), then against the emulator (one
emulated Crazyradio a loopback host, 1,000 round trips a second each, in this
process as ``upload --emulate`` runs it) with stock cflib:

- cold: connect (empty table-of-contents cache), set up, upload, verify,
  pre-flight; no flight;
- warm: the same with the cache the cold run left, then arm, take off, start
  (one broadcast a radio, all radios together), the whole flight, land.

Prints: plan time; cold upload; warm upload and warm upload-to-all-started;
the start broadcast's send spread (first copy to last, what the flight holds
to ``flight.max_start_spread``; in brackets the widest spread of one copy over
the radios and that of the last copy, which the drones act on) and the drones' effective start spread (the
last copy each emulated drone took, at the moment it went on air at its
radio, from its record; beside it the longest any emulated drone's thread took
to get to a copy: the emulator's own lag on the shared cores); packets a radio takes a
second (mean over the warm run, every datagram an emulated radio received);
the largest tracking error; CPU seconds of this process (lab and emulator
together) against wall seconds. One run each, 2 cores; writes
benchmarks/results/lab_scale.md.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import yaml


ROOT = Path(__file__).resolve().parents[1]
RADIOS = {10: 1, 30: 3, 100: 7}


def _t(e):
    return e["t"] if isinstance(e, dict) else e.t


def _kind(e):
    return e["kind"] if isinstance(e, dict) else e.kind


def run(n: int, work: Path, processes: bool = True) -> dict:
    from drake_mfc.core.errors import UploadError
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.formats.planfile import read_plan, write_plan
    from drake_mfc.flight.lab.phases import fly_plan, tracking_error
    from drake_mfc.flight.lab.link import CflibBackend
    from drake_mfc.flight.lab.upload import upload
    from drake_mfc.flight.planning.layout import fleet_document, layout
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.cli._flight import emulated_fleet
    from drake_mfc.scenario import Scenario

    arena = Arena.load(ROOT / "flight/arena.yaml")
    lay = layout(n, arena, radios=RADIOS[n], emulated=True, base_port=24000)
    fleet = Fleet.from_dict(fleet_document(lay), f"{n} emulated drones")
    arena = lay.arena
    fleet_file = work / f"fleet{n}.yaml"
    fleet_file.write_text(yaml.safe_dump(fleet_document(lay), sort_keys=False))
    t = time.perf_counter()
    plan = make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml").with_options(c_rep=0.05), arena,
                     fleet)
    t_plan = time.perf_counter() - t
    write_plan(plan, work / f"plan{n}.mcap")
    plan = read_plan(work / f"plan{n}.mcap")
    toc = work / f"toc{n}"
    out = {"n": n, "radios": RADIOS[n], "plan_s": t_plan, "emulator": "a process a radio" if processes and
           RADIOS[n] > 1 else "in process"}
    for kind in ("cold", "warm"):
        with emulated_fleet(fleet, fleet_file if processes else None) as emu:
            backend = CflibBackend(udp_broadcasts=True)
            c0, w0 = time.process_time(), time.perf_counter()
            rep, links = upload(plan, fleet, arena=arena, preflight=True, keep_links=kind == "warm", progress=False,
                                toc_cache=toc, backend=backend)
            out[f"{kind}_upload_s"] = rep.seconds
            out[f"{kind}_ok"] = rep.ok
            if not rep.ok:
                out[f"{kind}_failures"] = dict(list(rep.failures.items())[:3])
            if kind == "cold" or not rep.ok:
                for ln in (links or {}).values():
                    ln.close()
                continue
            said: list[tuple[float, str]] = []
            try:
                fl = fly_plan(plan, links, fleet, arena, backend=backend,
                         log=lambda m: said.append((time.perf_counter(), m)))
                out["flight"] = "flown, every drone landed"
            except UploadError as e:
                fl = e.flight
                out["flight"] = "aborted: " + "; ".join(f"{k}: {v}" for k, v in list(e.failures.items())[:2])
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            started = [t for t, m in said if m.startswith("started:")]
            out["to_started_s"] = started[0] - w0 if started else None
            out["send_spread_ms"] = fl.start_spread * 1000
            out["radio_spread_ms"] = fl.start_radio_spread * 1000
            out["last_radio_spread_ms"] = fl.start_last_radio_spread * 1000
            last, per_radio, lag = [], {}, []
            for d in emu.drones.values():           # in process, or the radios' records (stops them)
                ev = [_t(e) for e in d.events if _kind(e) == "start_trajectory"]
                t0 = d.t0 if hasattr(d, "t0") else d._t0
                if ev:
                    last.append(t0 + ev[-1])
                summ = d.summary()
                per_radio[d.host] = per_radio.get(d.host, 0) + summ["packets"]
                lag.append(summ.get("broadcast_lag_ms", 0.0))
            out["effective_spread_ms"] = (max(last) - min(last)) * 1000 if len(last) == n else None
            out["emulator_lag_ms"] = max(lag) if lag else None
            out["packets_per_radio_s"] = max(per_radio.values()) / wall if per_radio else None
            if getattr(emu, "errors", None):
                out["emulator_errors"] = emu.errors
            err = tracking_error(plan, fl)
            out["max_tracking_m"] = max((float(e[:, 1].max()) for e in err.values() if len(e)), default=None)
            out["cpu_s"], out["wall_s"] = cpu, wall
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 100])
    ap.add_argument("--in-process", action="store_true",
                    help="every emulated radio in this process (as before issue 33's radio processes)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/lab_scale.md"))
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="lab_scale_"))
    rows = []
    try:
        for n in a.sizes:
            rows.append(run(n, work, processes=not a.in_process))
            print(rows[-1], flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    lines = ["| drones (radios, emulator) | plan | upload, cold cache | upload, warm | warm: upload to all started | "
             "start: sent over (a copy over the radios, widest / last) / drones started within (emulator's own lag) | packets a radio a second | largest tracking error | "
             "CPU / wall (warm run) | flight |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['n']} ({r['radios']}, {r['emulator']}) | {r['plan_s']:.1f} s | {r['cold_upload_s']:.1f} s"
            f"{'' if r['cold_ok'] else ' (failed)'} | {r['warm_upload_s']:.1f} s | {f(r.get('to_started_s'), '.1f')} s | "
            f"{f(r.get('send_spread_ms'), '.1f')} ms ({f(r.get('radio_spread_ms'), '.2f')} / "
            f"{f(r.get('last_radio_spread_ms'), '.2f')} ms) / "
            f"{f(r.get('effective_spread_ms'), '.1f')} ms "
            f"({f(r.get('emulator_lag_ms'), '.0f')} ms) | "
            f"{f(r.get('packets_per_radio_s'), '.0f')} | {f(r.get('max_tracking_m'), '.3f')} m | "
            f"{f(r.get('cpu_s'), '.0f')} / {f(r.get('wall_s'), '.0f')} s | {r.get('flight', '-')} |")
    text = "\n".join(["# The lab flight against the swarm's size", "",
                      f"`python benchmarks/lab_scale.py{' --in-process' if a.in_process else ''}` (2 cores; one "
                      "run each; the emulated radios run as `upload --emulate` runs them"
                      + (": all in the lab's process" if a.in_process else ": in the lab's process for one radio, "
                         "a process a radio for several") + ").", "", *lines, ""])
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
