"""``drake-mfc reproduce``: the paper's figures with their numbers."""
from __future__ import annotations

from pathlib import Path

from ._common import backend_options, check_out_dir, positive_int


def register(sub) -> None:
    rp = sub.add_parser("reproduce", help="regenerate the paper's figures (PNG + CSV) through the sweep engine",
                        description="Write the paper's experiments as figures with the numbers behind each "
                                    "(see drake_mfc/studies/reproduce.py): training curves, formation snapshots, J_N against "
                                    "N with the mean-field limit, closed against open loop, collision avoidance, "
                                    "the flight scenario. Evaluations run as sweeps under DIR/sweeps, so a rerun "
                                    "resumes. Default: 10 episodes per cell; --full: the paper's 100.")
    rp.add_argument("--out", default="runs/reproduce", metavar="DIR", help="output folder (default: runs/reproduce)")
    rp.add_argument("--full", action="store_true", help="100 episodes per cell (the paper's); default 10")
    rp.add_argument("--episodes", type=positive_int, metavar="K", help="episodes per cell (overrides --full)")
    rp.add_argument("--only", nargs="+", metavar="FIGURE",
                    help="curves, snapshots, objective_vs_n, open_loop, avoidance, flight (default: all)")
    rp.add_argument("--quick", action="store_true", help="a smoke run: two small N per figure, small limits")
    backend_options(rp)
    rp.set_defaults(func=run)


def run(args) -> int:
    import time

    from ..studies.reproduce import reproduce

    out = Path(args.out)
    check_out_dir(out)
    t0 = time.perf_counter()
    reproduce(out, full=args.full, episodes=args.episodes, only=args.only, backend=args.backend,
              workers=args.workers, address=args.address, progress=not args.quiet, quick=args.quick)
    print(f"wrote {out}/*.png and *.csv in {time.perf_counter() - t0:.0f} s")
    return 0
