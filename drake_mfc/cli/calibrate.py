"""``drake-mfc calibrate``: choose a policy's prior agents N0 by measurement."""
from __future__ import annotations

from ._common import calibration_options, report


def register(sub) -> None:
    c = sub.add_parser("calibrate", help="choose a policy's prior agents N0 (the closed loop's observer) by "
                                         "measurement",
                       description="Fly the policy closed loop with the mean-field observer for every candidate N0 "
                                   "and every swarm size, against the open loop (tasks with a deterministic "
                                   "mean-field limit) or the plain closed loop (N0 = 0), on the same calibration "
                                   "episodes; choose, among the N0 never worse than the reference at any size, the one "
                                   "with the largest mean gain relative to the reference's return (where none "
                                   "is, the largest smallest gain), and "
                                   "with --write put it into the policy file's header (prior_agents; how it was "
                                   "chosen: observer). drake-mfc train does this at its end (docs/training.md, "
                                   "\"The fleet's N\").")
    c.add_argument("policy", metavar="POLICY", help="policy.safetensors of an MFC policy")
    c.add_argument("--scenario", metavar="SCENARIO",
                   help="scenario to calibrate on (default: the one the policy was trained on, by its header's "
                        "scenario name)")
    calibration_options(c, "")
    c.add_argument("--write", action="store_true", help="write the chosen N0 into POLICY's header (atomically)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=run)


def run(args) -> int:
    from ..core.errors import DrakeMfcError
    from ..learn.calibrate import calibrate, write_prior_agents
    from ..learn.policy import load_policy
    from ..scenario import Scenario

    if args.calibrate_episodes < 1:
        raise DrakeMfcError("--calibrate-episodes: give at least 1")
    pol = load_policy(args.policy)
    if pol.mode != "mfc":
        raise DrakeMfcError(f"{args.policy}: a {pol.mode} policy; the observer applies to MFC policies only")
    s = Scenario.load(args.scenario or pol.header.get("scenario") or pol.header["task"])
    report(calibrate(s, args.policy, args.calibrate_sizes, args.calibrate_grid, args.calibrate_episodes,
                     progress=not args.quiet), args.policy, args.write, write_prior_agents)
    return 0
