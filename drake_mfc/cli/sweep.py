"""``drake-mfc sweep``: a grid of evaluations or training runs."""
from __future__ import annotations

import sys
from pathlib import Path

from ._common import backend_options, check_out_dir


def register(sub) -> None:
    sw = sub.add_parser("sweep", help="run a grid of evaluations or training runs (local processes or Ray)",
                        description="Run every cell of a sweep file (a scenario, a grid and shared settings; see "
                                    "drake_mfc/studies/sweep/) as its own evaluation or training run, each stored in "
                                    "DIR/cells/<id>.json; a rerun skips finished cells and redoes missing or broken "
                                    "ones; DIR/results.csv has one row per cell.")
    sw.add_argument("sweep", metavar="SWEEP.yaml", help="sweep file")
    backend_options(sw)
    sw.add_argument("--out", metavar="DIR", help="sweep folder (default: runs/sweeps/<sweep file name>)")
    sw.set_defaults(func=run)


def run(args) -> int:
    from ..studies.sweep import SweepSpec, run_sweep

    spec = SweepSpec.load(args.sweep)
    out = Path(args.out or Path("runs/sweeps") / Path(args.sweep).stem)
    check_out_dir(out)
    n = len(spec.cells())
    if not args.quiet:
        print(f"sweep {args.sweep}: {n} {spec.kind} cells, backend {args.backend}"
              + (f" at {args.address}" if args.address else "") + f", out {out}", file=sys.stderr)
    rep = run_sweep(spec, out, backend=args.backend, workers=args.workers, address=args.address,
                    progress=not args.quiet)
    print(f"{rep.total} cells: {rep.skipped} already done, {rep.ran} run, {len(rep.failures)} failed; "
          f"{rep.seconds:.1f} s; wrote {rep.results_csv}")
    for cid, why in rep.failures.items():
        print(f"  cell {cid} failed: {why}", file=sys.stderr)
    return 1 if rep.failures else 0
