"""Closed loop against open loop, flown (issue 42).

    python benchmarks/closed_loop.py [--flights 5] [--epochs 60] [--big 100] [--big-epochs 20]

1. **Returns, 10 drones.** Formation, the moving Gaussian and task allocation with their
   shipped policies on the default fleet (10 drones, flight/crazyflies.yaml) and arena, each
   flown ``--flights`` times (seeds 0, 1, ...) closed loop (``fly_closed_loop``: the diagram
   with the fleet as its plant, go_to every 0.2 s) and open loop (``make_plan`` then
   ``upload`` and ``fly``: the plan's trajectories), on the in-process twin: the project's
   emulated firmware (twin/emulator.py: go_to, trajectories, estimator) on a simulated clock,
   so many flights take minutes, not hours. The flown return is the task's reward of the
   estimates measured at each epoch (``episode_rewards``; for open loop at the epochs' flown
   times); beside it the diagram's prediction at the same N from the same spots (closed loop:
   the diagram with its swarm plant; open loop: the plan's own rollout), with 95 % intervals
   over the flights. Task allocation has no open loop (its limit is random).
2. **A gust.** The same, with 3 drones pushed 0.5 m at mid-flight (the emulator's
   ``push_after``/``push``; flight.tracking_tolerance raised to 0.8 m for these runs, else the
   watch lands everyone): the return lost against the same seed's calm flight, and the epochs
   until the per-epoch reward is back within 5 % of the calm flight's at that epoch.
3. **100 drones on 7 emulated radios, in real time over stock cflib** (``drake-mfc fleet 100
   --radios 7 --emulated`` then ``drake-mfc fly --emulate --start --json``): decision latency
   (latch to last command out), rounds late, commands sent and refused, go_to packets a radio
   a second, the closest pair of estimates against the separation required.
4. **The twin against real time**: formation seed 0 on the default 10 drones flown by ``drake-mfc fly --emulate
   --start`` (real time, stock cflib, the emulator's UDP drones) beside the twin's flight of the same seed.

Writes benchmarks/results/closed_loop.md. One run on this machine (2 cores).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("formation", "moving_gaussian", "task_allocation")
GUSTED = ("cf01", "cf05", "cf09")


def _ci(v) -> tuple[float, float]:
    v = np.asarray(v, dtype=float)
    return float(v.mean()), float(1.96 * v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")


def _cell(v) -> str:
    m, h = _ci(v)
    return f"{m:.2f} ± {h:.2f}"


def _twin(fleet, faults):
    from drake_mfc.flight.twin.backend import TwinBackend

    return TwinBackend(fleet, faults or {})


def closed_flight(scenario, arena, fleet, seed: int, faults=None, backend=_twin, feed_forward: bool = True) -> dict:
    """One closed-loop flight; ``backend(fleet, faults)`` makes the radio seam (default the twin);
    ``feed_forward``: the linear go_to leading with the field's velocity (else the smooth go_to only)."""
    from drake_mfc.diagram.builder import build_diagram
    from drake_mfc.flight.lab.closedloop import fly_closed_loop, hover_plan
    from drake_mfc.flight.lab.upload import upload

    plan = hover_plan(fleet, arena, scenario.horizon * scenario.avoidance.dt * arena.seconds_per_unit, scenario, seed)
    b = backend(fleet, faults)
    rep, links = upload(plan, fleet, arena=arena, preflight=True, keep_links=True, progress=False, backend=b,
                        trajectories=False)
    assert rep.ok, rep.failures
    fl, rec = fly_closed_loop(scenario, links, fleet, arena, plan, b, seed, log=lambda m: None,
                              feed_forward=feed_forward)
    predicted = build_diagram(scenario).simulate(seed, initial_positions=np.asarray(rec.initial))
    return {"flown": rec.flown_return, "rewards": rec.rewards, "predicted": predicted.episode_return,
            "ok": fl.ok, "faults": fl.faults, "refused": len(rec.refused), "closest": rec.closest,
            "late": len(rec.late), "latency": rec.latency_stats(), "left": dict(fl.left),
            "linear": int(sum(rec.linear)), "sent": int(sum(rec.accepted)),
            "tracking": max((float(np.max(v[:, 1])) for v in rec.tracking.values() if len(v)), default=float("nan")),
            "clock_rates": {n: links[n].telemetry["pose"].rate for n in links}}


def open_flight(scenario, arena, fleet, seed: int, folder: Path, faults=None, backend=_twin) -> dict:
    """One open-loop flight (plan, upload, fly); ``backend`` as :func:`closed_flight`'s."""
    from drake_mfc.flight.formats.planfile import read_plan, write_plan
    from drake_mfc.flight.lab.phases import fly_plan, tracking_error
    from drake_mfc.flight.lab.upload import upload
    from drake_mfc.flight.planning.plan import make_plan, unwarp, warp
    from drake_mfc.core.tasks import episode_rewards

    plan = make_plan(scenario, arena, fleet, seed=seed)
    path = folder / f"ol_{scenario.task}_{seed}.mcap"
    write_plan(plan, path)
    pf = read_plan(path)
    b = backend(fleet, faults)
    rep, links = upload(pf, fleet, arena=arena, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    fl = fly_plan(pf, links, fleet, arena, log=lambda m: None, backend=b)
    s = plan.scenario
    T, dt, spu = s.horizon, s.avoidance.dt, arena.seconds_per_unit
    flown_T, sigma = warp(arena, T * dt * spu)
    t_epoch = unwarp(sigma, flown_T, np.arange(T + 1) * dt * spu)     # when each epoch is flown
    pos = []
    for n in pf.names:
        smp = fl.samples[n]
        pos.append(np.stack([np.interp(t_epoch, smp[:, 0], smp[:, k]) for k in (1, 2, 3)], axis=1))
    x = arena.to_swarm(np.stack(pos, axis=1))                          # [T+1, N, 2]
    r = episode_rewards(s.task_obj, s.space, x, np.zeros((T, len(pf.names), 2)), seed).numpy()
    errors = tracking_error(pf, fl)
    return {"flown": float(r.sum()), "rewards": r, "predicted": plan.episode_return, "ok": fl.ok, "faults": fl.faults,
            "t_mid": float(t_epoch[T // 2]),
            "tracking": max((float(e[:, 1].max()) for e in errors.values() if len(e)), default=float("nan")),
            "clock_rates": {n: links[n].telemetry["pose"].rate for n in links}}


def recovery_epochs(gust: np.ndarray, calm: np.ndarray, k0: int) -> int | None:
    """Epochs after the push (at epoch ``k0``) until the gusted flight's reward is first back
    within 5 % of the calm flight's at the same epoch (a closed loop need not come back to the
    same swarm, only to as good a one); None if it never is."""
    for j in range(k0 + 1, len(gust)):
        if gust[j] >= calm[j] - 0.05 * abs(calm[j]):
            return j - k0
    return None


def returns(flights: int, epochs: int, folder: Path) -> tuple[list, list]:
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import plan_scenario
    from drake_mfc.flight.twin.emulator import Faults
    from drake_mfc.scenario import Scenario

    arena, fleet = Arena.load(ROOT / "flight/arena.yaml"), Fleet.load(ROOT / "flight/crazyflies.yaml")
    windy = arena.merged({"flight": {"tracking_tolerance": 0.8}})
    rows, gusts = [], []
    for task in TASKS:
        base = Scenario.load(ROOT / "diagrams" / f"{task}.yaml")
        cl_s = plan_scenario(base, arena, fleet, epochs, control=None)
        mid = cl_s.horizon // 2
        row = {"task": task, "cl": [], "ol": [], "ol_refused": None}
        g = {"task": task, "cl_loss": [], "ol_loss": [], "cl_rec": [], "ol_rec": []}
        for seed in range(flights):
            t0 = time.perf_counter()
            calm = closed_flight(cl_s, arena, fleet, seed)
            row["cl"].append(calm)
            push = {n: Faults(push_after=mid * cl_s.avoidance.dt * arena.seconds_per_unit, push=(0.5, 0.0, 0.0))
                    for n in GUSTED}
            gc = closed_flight(cl_s, windy, fleet, seed, push)
            g["cl_loss"].append(calm["flown"] - gc["flown"])
            g["cl_rec"].append(recovery_epochs(gc["rewards"], calm["rewards"], mid))
            try:
                ol_s = base.replace(control="open_loop")
            except Exception as e:                               # noqa: BLE001 -- the scenario refuses it
                row["ol_refused"] = str(e).splitlines()[0]
                print(task, seed, "closed", round(calm["flown"], 3), "open refused", f"{time.perf_counter() - t0:.0f} s",
                      flush=True)
                continue
            ol = open_flight(ol_s.replace(steps=epochs), arena, fleet, seed, folder)
            row["ol"].append(ol)
            go = open_flight(ol_s.replace(steps=epochs), windy, fleet, seed, folder,
                             {n: Faults(push_after=ol["t_mid"], push=(0.5, 0.0, 0.0)) for n in GUSTED})
            g["ol_loss"].append(ol["flown"] - go["flown"])
            g["ol_rec"].append(recovery_epochs(go["rewards"], ol["rewards"], mid))
            print(task, seed, "closed", round(calm["flown"], 3), "open", round(ol["flown"], 3),
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
        rows.append(row)
        gusts.append(g)
    return rows, gusts


def crosscheck(epochs: int, folder: Path) -> dict:
    """Formation seed 0 closed loop on the default fleet in real time over stock cflib (``drake-mfc fly
    --emulate --start``): the twin's flight of the same seed should say the same."""
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "drake_mfc", "fly", "diagrams/formation.yaml", "--emulate", "--start",
                        "--epochs", str(epochs), "--seed", "0", "--json", "--quiet", "--flown", str(folder / "x.mcap"),
                        "--toc-cache", str(folder / "toc")], env=env, cwd=ROOT, capture_output=True, text=True)
    try:
        doc = json.loads(r.stdout)
    except json.JSONDecodeError:
        return {"error": (r.stderr or r.stdout)[-1000:]}
    cl = doc.get("flight", {}).get("closed_loop", {})
    return {"ok": doc.get("ok"), "flown": cl.get("flown_return"), "predicted": cl.get("diagram_return"),
            "latency": cl.get("decision_latency_ms", {}), "late": len(cl.get("rounds_late", [])),
            "refused": len(cl.get("commands_refused", []))}


def big(n: int, epochs: int, folder: Path) -> dict:
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    fleet, arena = folder / f"fleet{n}.yaml", folder / f"arena{n}.yaml"
    radios = 7 if n >= 100 else max(1, -(-n // 15))
    subprocess.run([sys.executable, "-m", "drake_mfc", "fleet", str(n), "--radios", str(radios), "--emulated",
                    "--out", str(fleet), "--arena-out", str(arena)], check=True, env=env, cwd=ROOT,
                   capture_output=True)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "drake_mfc", "fly", "diagrams/formation.yaml", "--fleet", str(fleet),
                        "--arena", str(arena), "--emulate", "--start", "--epochs", str(epochs), "--json", "--quiet",
                        "--flown", str(folder / "big.mcap"), "--toc-cache", str(folder / "toc")],
                       env=env, cwd=ROOT, capture_output=True, text=True)
    try:
        doc = json.loads(r.stdout)
    except json.JSONDecodeError:
        return {"n": n, "error": (r.stderr or r.stdout)[-2000:]}
    cl = doc.get("flight", {}).get("closed_loop", {})
    secs = cl.get("rounds", 0) * 0.2
    return {"n": n, "radios": radios, "ok": doc.get("ok"), "wall": time.perf_counter() - t0, "stage": doc.get("stage"),
            "faults": doc.get("flight", {}).get("faults"), **cl,
            "go_to_per_radio_s": cl.get("commands_sent", 0) / radios / secs if secs else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, default=5)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--big", type=int, default=100, help="drones of the real-time flight (0: skip)")
    ap.add_argument("--big-epochs", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/closed_loop.md"))
    a = ap.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="drake-mfc-cl-"))
    rows, gusts = returns(a.flights, a.epochs, folder)
    lines = [f"## Returns: 10 drones, {a.epochs} epochs, {a.flights} flights each (twin, simulated clock)", "",
             "| task | closed loop flown | closed loop, the diagram | open loop flown | open loop, the diagram (plan) | "
             "closed - open, flown | closed - open, the diagram |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        cf, cp = [x["flown"] for x in r["cl"]], [x["predicted"] for x in r["cl"]]
        if r["ol"]:
            of, op = [x["flown"] for x in r["ol"]], [x["predicted"] for x in r["ol"]]
            lines.append(f"| {r['task']} | {_cell(cf)} | {_cell(cp)} | {_cell(of)} | {_cell(op)} | "
                         f"{_cell(np.subtract(cf, of))} | {_cell(np.subtract(cp, op))} |")
        else:
            lines.append(f"| {r['task']} | {_cell(cf)} | {_cell(cp)} | not flown: {r['ol_refused'][:90]} | - | - | - |")
    lat = [x["latency"].get("worst_ms", 0) for r in rows for x in r["cl"]]
    lines += ["", f"Closed-loop flights: {sum(x['ok'] for r in rows for x in r['cl'])} of "
                  f"{sum(len(r['cl']) for r in rows)} ok; commands refused {sum(x['refused'] for r in rows for x in r['cl'])}; "
                  f"closest pair {min(x['closest'] for r in rows for x in r['cl']):.3f} m (separation 0.3 m); "
                  f"rounds late {sum(x['late'] for r in rows for x in r['cl'])} (simulated clock: latency "
                  f"here is the twin's packet time, worst {max(lat):.0f} ms)", "",
              f"## A gust: {', '.join(GUSTED)} pushed 0.5 m at mid-flight (epoch {a.epochs // 2})", "",
              "| task | return lost, closed loop | return lost, open loop | epochs to recover, closed loop | "
              "epochs to recover, open loop |", "|---|---|---|---|---|"]

    def rec(v):
        n = sum(x is None for x in v)
        v = [x for x in v if x is not None]
        return (f"{np.mean(v):.1f}" if v else "-") + (f" ({n} never)" if n else "")

    for g in gusts:
        lines.append(f"| {g['task']} | {_cell(g['cl_loss'])} | {_cell(g['ol_loss']) if g['ol_loss'] else '-'} | "
                     f"{rec(g['cl_rec'])} | {rec(g['ol_rec'])} |")
    x = crosscheck(a.epochs, folder)
    twin = rows[0]["cl"][0]
    lines += ["", "## The twin against real time (formation, seed 0, the default 10 drones)", "",
              "| flight | flown return | the diagram | refused | rounds late | decision latency |", "|---|---|---|---|---|---|",
              f"| twin (simulated clock) | {twin['flown']:.2f} | {twin['predicted']:.2f} | {twin['refused']} | {twin['late']} | - |"]
    if "error" in x:
        lines.append(f"| real time over cflib | failed: {x['error'][-300:]} | | | | |")
    else:
        L = x["latency"]
        lines.append(f"| real time over cflib (`drake-mfc fly --emulate --start --seed 0`) | {x['flown']:.2f} | "
                     f"{x['predicted']:.2f} | {x['refused']} | {x['late']} | median {L.get('median_ms', float('nan')):.1f} ms, "
                     f"worst {L.get('worst_ms', float('nan')):.1f} ms |")
    if a.big:
        b = big(a.big, a.big_epochs, folder)
        print(b, flush=True)
        lines += ["", f"## {a.big} drones on 7 emulated radios, closed loop in real time over cflib "
                      f"(formation, {a.big_epochs} epochs)", ""]
        if "error" in b:
            lines.append(f"failed: {b['error'][-600:]}")
        else:
            L = b.get("decision_latency_ms", {})
            lines += ["| measure | value |", "|---|---|",
                      f"| flight | ok {b['ok']}, stage {b['stage']}, faults {b['faults'] or 'none'}, {b['wall']:.0f} s |",
                      f"| decision latency (latch to last command out) | median {L.get('median_ms', float('nan')):.1f} ms, "
                      f"99th percentile {L.get('p99_ms', float('nan')):.1f} ms, worst {L.get('worst_ms', float('nan')):.1f} ms |",
                      f"| where it goes: the diagram (decision, field) / the check / sending, median (worst) | "
                      f"{L.get('diagram_median_ms', float('nan')):.1f} ({L.get('diagram_worst_ms', float('nan')):.1f}) / "
                      f"{L.get('check_median_ms', float('nan')):.1f} ({L.get('check_worst_ms', float('nan')):.1f}) / "
                      f"{L.get('send_median_ms', float('nan')):.1f} ({L.get('send_worst_ms', float('nan')):.1f}) ms |",
                      f"| oldest pose used | {b.get('pose_age_ms_max', float('nan')):.0f} ms |",
                      f"| rounds late | {len(b.get('rounds_late', []))} of {b.get('rounds')} |",
                      f"| commands | {b.get('commands_sent')} sent, {len(b.get('commands_refused', []))} refused |",
                      f"| go_to packets a radio a second | {b['go_to_per_radio_s']:.0f} |",
                      f"| closest pair of estimates | {b.get('closest_pair_m', float('nan')):.3f} m (separation "
                      f"{b.get('separation_required_m')} m) |",
                      f"| flown return / the diagram's | {b.get('flown_return', float('nan')):.2f} / "
                      f"{b.get('diagram_return', float('nan')):.2f} |"]
    lines += ["", f"Machine: {os.uname().machine}, {os.cpu_count()} cores; `python benchmarks/closed_loop.py "
                  f"--flights {a.flights} --epochs {a.epochs} --big {a.big} --big-epochs {a.big_epochs}`."]
    text = "# Closed loop against open loop, flown\n\n" + "\n".join(lines) + "\n"
    print(text)
    from drake_mfc.common.io import atomic_open

    with atomic_open(a.out, "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
