"""The Markdown tables of RESULTS.md's experiment sections, printed from the
CSVs that ``drake-mfc reproduce`` writes (so the tables are rebuilt, not typed).

    python benchmarks/reproduce_tables.py [DIR]     (default: benchmarks/results/reproduce)
"""
from __future__ import annotations

import csv
import sys
from collections import defaultdict
from pathlib import Path


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def pm(r: dict, key: str = "return") -> str:
    return f"{float(r[key + '_mean']):.2f} +- {float(r[key + '_ci95']):.2f}"


def objective_vs_n(d: Path) -> None:
    tasks = ("aggregation", "formation", "moving_gaussian")
    cell = defaultdict(dict)
    limits = {}
    for r in rows(d / "objective_vs_n.csv"):
        cell[int(r["agents"])][(r["task"], r["controller"])] = pm(r)
        if r["limit_return"]:
            limits[r["task"]] = f"**{float(r['limit_return']):.2f} +- {float(r['limit_error']):.2f}**"
    print("| N | aggregation MFC | MARL | formation MFC | MARL | moving Gaussian MFC | MARL |")
    print("|---|---|---|---|---|---|---|")
    for n in sorted(cell):
        out = [cell[n].get((t, c), "") for t in tasks for c in ("mfc", "marl")]
        print(f"| {n} | " + " | ".join(out) + " |")
    print("| limit (4 x 100,000 particles) | " + " | ".join(x for t in tasks for x in (limits.get(t, ""), "")) + " |")
    print()


def open_loop(d: Path) -> None:
    cell = defaultdict(dict)
    for r in rows(d / "open_loop.csv"):
        cell[int(r["agents"])][(r["task"], r["control"])] = pm(r)
    print("| N | aggregation closed | aggregation open | formation closed | formation open |")
    print("|---|---|---|---|---|")
    for n in sorted(cell):
        out = [cell[n].get((t, c), "") for t in ("aggregation", "formation") for c in ("closed_loop", "open_loop")]
        print(f"| {n} | " + " | ".join(out) + " |")
    print()


def avoidance(d: Path) -> None:
    cell = defaultdict(dict)
    ns = set()
    for r in rows(d / "avoidance.csv"):
        key = (r["c_rep"], r["max_speed"])
        n = int(r["agents"])
        ns.add(n)
        flag = "" if r["stable"] == "True" else " (unstable)"
        cell[key][n] = f"{float(r['return_mean']):.2f} / {float(r['min_distance_min']):.3f}{flag}"
    ns = sorted(ns)
    print("| c_rep | speed limit | " + " | ".join(f"N = {n}" for n in ns) + " |")
    print("|---|---|" + "---|" * len(ns))
    for (c, ms), v in cell.items():
        if c == "off" and ms != "none":
            continue
        print(f"| {c} | {'-' if c == 'off' else ms} | " + " | ".join(v.get(n, "") for n in ns) + " |")
    print()


def flight(d: Path) -> None:
    r = rows(d / "flight.csv")[0]
    print(f"flight: {r['episodes']} episodes, return {pm(r)}, minimal distance {float(r['min_distance_min']):.3f}, "
          f"mean over episodes {float(r['min_distance_mean']):.3f}, stable {r['stable']}")


def main():
    d = Path(sys.argv[1] if len(sys.argv) > 1 else "benchmarks/results/reproduce")
    for fn in (objective_vs_n, open_loop, avoidance, flight):
        fn(d)


if __name__ == "__main__":
    main()
