"""The README's timings: each command a user runs from the README, timed as a
user runs it (a fresh process, wall-clock, imports included), on a named machine.

    python benchmarks/readme_timings.py [--out benchmarks/results/readme_timings.md] [--tests]

Runs in a scratch copy of the user-facing folders (diagrams/, flight/ without
plans), so nothing in the checkout changes. The main job is timed twice: with
an empty table-of-contents cache (a lab's very first connect) and again with
the cache the first run left (every later flight). ``--tests`` also times the
README's test command (``python3 -m pytest``, about ten minutes). Prints a
Markdown table and writes it to ``--out``.
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLAN = "flight/plans/moving_gaussian_flight.mcap"


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(next(ln for ln in Path("/proc/meminfo").read_text().splitlines()
                      if ln.startswith("MemTotal")).split()[1])
        mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, StopIteration, ValueError):
        pass
    import importlib.metadata as md
    vers = ", ".join(f"{p} {md.version(p)}" for p in ("torch", "drake", "cflib") if _has(p))
    return (f"{cpu}, {os.cpu_count()} cores{mem}, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}; {vers}")


def _has(dist: str) -> bool:
    import importlib.metadata as md
    try:
        md.version(dist)
        return True
    except md.PackageNotFoundError:
        return False


def timed(cmd: list[str], cwd: Path, env: dict) -> tuple[float, str]:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=3600)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return dt, r.stdout


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "readme_timings.md"))
    ap.add_argument("--tests", action="store_true", help="also time python3 -m pytest (about ten minutes)")
    a = ap.parse_args()
    dm = [sys.executable, "-m", "drake_mfc"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "work"
        work.mkdir()
        shutil.copytree(ROOT / "diagrams", work / "diagrams")
        shutil.copytree(ROOT / "flight", work / "flight", ignore=shutil.ignore_patterns("plans", "*.png"))
        env = {**os.environ, "DRAKE_MFC_TOC_CACHE": str(Path(tmp) / "toc"),
               "DRAKE_MFC_SCORE_CACHE": str(Path(tmp) / "scores")}
        steps = [
            ("drake-mfc --help", dm + ["--help"]),
            ("drake-mfc plan (the main job's plan, closed-loop check included)", dm + ["plan"]),
            ("drake-mfc upload PLAN --emulate --start, empty TOC cache (first connect)",
             dm + ["upload", PLAN, "--emulate", "--start", "--quiet"]),
            ("drake-mfc upload PLAN --emulate --start, warm TOC cache",
             dm + ["upload", PLAN, "--emulate", "--start", "--quiet"]),
            ("drake-mfc upload PLAN --emulate (upload only, warm cache)", dm + ["upload", PLAN, "--emulate", "--quiet"]),
            ("drake-mfc evaluate diagrams/formation.yaml (100 episodes)",
             dm + ["evaluate", "diagrams/formation.yaml", "--out", "runs/formation", "--quiet"]),
            ("drake-mfc train diagrams/aggregation.yaml --steps 400000 (evaluations included)",
             dm + ["train", "diagrams/aggregation.yaml", "--steps", "400000", "--out", "runs/agg", "--quiet"]),
        ]
        for label, cmd in steps:
            dt, _ = timed(cmd, work, env)
            rows.append((label, dt))
            print(f"{label}: {dt:.1f} s", flush=True)
        main_cold = rows[1][1] + rows[2][1]
        main_warm = rows[1][1] + rows[3][1]
        rows.insert(4, ("main job (plan + upload --emulate --start), first run / later runs",
                        f"{main_cold:.0f} / {main_warm:.0f}"))
    if a.tests:
        dt, out = timed([sys.executable, "-m", "pytest", "-q"], ROOT, dict(os.environ))
        rows.append((f"python3 -m pytest ({out.strip().splitlines()[-1]})", dt))
    text = [f"Machine: {machine()}", "",
            f"`python benchmarks/readme_timings.py{' --tests' if a.tests else ''}`, "
            f"{time.strftime('%Y-%m-%d')}; wall-clock of a fresh process each, imports included", "",
            "| command | seconds |", "| --- | --- |"]
    text += [f"| {lab} | {v if isinstance(v, str) else f'{v:.1f}'} |" for lab, v in rows]
    body = "\n".join(text) + "\n"
    print(body)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmpf = out.with_suffix(".tmp")
    tmpf.write_text(body)
    tmpf.replace(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
