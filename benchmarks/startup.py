"""Start-up time of every ``drake-mfc`` command's ``--help`` (what a user waits
for before anything happens), and which heavy libraries it imports.

    python benchmarks/startup.py [--repeats 5]

Each figure is the fastest of ``--repeats`` fresh interpreter runs of
``python -m drake_mfc <command> --help`` (wall-clock, output discarded). The
heavy column lists which of torch, pydrake, numba, matplotlib, cflib, ot,
scipy the command's help imported (none is needed to print help).
"""
from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import time

HEAVY = ("torch", "pydrake", "numba", "matplotlib", "cflib", "ot", "scipy")
PROBE = ("import runpy, sys\n"
         "sys.argv = ['drake-mfc'] + sys.argv[1:]\n"
         "try:\n"
         "    runpy.run_module('drake_mfc', run_name='__main__')\n"
         "except SystemExit:\n"
         "    pass\n"
         f"print('HEAVY=' + ','.join(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr)\n")


def commands() -> list[str]:
    from drake_mfc.cli import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    return sorted(sub.choices)


def measure(args: list[str], repeats: int) -> tuple[float, str]:
    best, heavy = float("inf"), ""
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=120)
        best = min(best, time.perf_counter() - t0)
        heavy = next((ln[6:] for ln in r.stderr.splitlines() if ln.startswith("HEAVY=")), "?")
    return best, heavy or "none"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args()
    base, _ = measure(["--version"], a.repeats)
    print(f"# drake-mfc start-up, fastest of {a.repeats} runs ({platform.machine()}, Python "
          f"{platform.python_version()})\n")
    print("| command | seconds | heavy imports |")
    print("|---|---|---|")
    rows = [("--help", *measure(["--help"], a.repeats))]
    rows += [(f"{c} --help", *measure([c, "--help"], a.repeats)) for c in commands()]
    for name, sec, heavy in rows:
        print(f"| `drake-mfc {name}` | {sec:.2f} | {heavy} |", flush=True)
    print(f"\n`drake-mfc --version`: {base:.2f} s; slowest help: {max(r[1] for r in rows):.2f} s")


if __name__ == "__main__":
    main()
