"""What the commands share: argparse types, the run options, scenario
resolution, output-folder checks and the printed metrics."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from ..core.errors import DrakeMfcError
# the argparse types for plain numbers live with the settings' kinds, so a bound is written once
from ..common.settings import int_at_least, nonneg_float, nonneg_int, positive_float, positive_int, unit_float  # noqa: F401


def run_options(p: argparse.ArgumentParser, default_episodes: int = 100) -> None:
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file, e.g. diagrams/formation.yaml")
    p.add_argument("--policy", metavar="P",
                   help="policy file (.safetensors), a shipped policy (policies/<task>) or a built-in "
                        "controller (zero, random, rules, oracle); default: the scenario's policy")
    p.add_argument("--agents", type=positive_int, metavar="N", help="swarm size (default: the scenario's)")
    p.add_argument("--episodes", type=positive_int, default=default_episodes, metavar="K",
                   help=f"number of episodes; episode k uses seed S+k (default: {default_episodes})")
    p.add_argument("--seed", type=nonneg_int, metavar="S", help="seed of episode 0 (default: the scenario's)")
    p.add_argument("--c-rep", type=nonneg_float, metavar="C",
                   help="switch potential-field collision avoidance on with repulsion coefficient C")
    p.add_argument("--no-avoidance", action="store_true", help="switch collision avoidance off")
    p.add_argument("--max-speed", type=positive_float, metavar="V",
                   help="avoidance speed limit: saturate each agent's velocity norm at V (swarm units per unit "
                        "time) before every Euler substep (default: the scenario's avoidance.max_speed, null = none)")
    p.add_argument("--open-loop", action="store_true",
                   help="decentralised open-loop control with decision rules fixed by one large-swarm rollout")
    prior_agents_option(p)
    p.add_argument("--out", metavar="DIR", help="output folder (default: runs/<scenario>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def prior_agents(text: str) -> float:
    """argparse type of ``--prior-agents``: a number >= 0, or inf."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give a number of agents >= 0 (0: the histogram as measured), "
                                         "or inf (the open loop's prediction only)")
    return v


def prior_agents_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--prior-agents", type=prior_agents, metavar="N0",
                   help="closed loop: the mean-field observer's weight of its prediction, in agents (the policy "
                        "decides from (1 - k) x prediction + k x the swarm's histogram, k = N / (N + N0); "
                        "0: the histogram as measured; default: the policy's own, docs/model.md)")


def scenario_from_args(args):
    from ..scenario import Scenario

    if args.c_rep is not None and args.no_avoidance:
        raise DrakeMfcError("--c-rep and --no-avoidance contradict each other; give one of them")
    s = Scenario.load(args.scenario)
    if args.policy is None and getattr(s, "policy_defaulted", False) and not getattr(args, "quiet", False):
        print(f"notice: {args.scenario} has no 'policy:' key; using the default controller {s.policy!r} "
              "(give --policy or add policy: to the file)", file=sys.stderr)
    return s.with_options(agents=args.agents, seed=args.seed, policy=args.policy, c_rep=args.c_rep,
                          open_loop=True if args.open_loop else None,
                          avoidance=False if args.no_avoidance else None,
                          max_speed=getattr(args, "max_speed", None),
                          prior_agents=getattr(args, "prior_agents", None))


def check_out_dir(out: Path, option: str = "--out") -> None:
    """Refuse an output folder that cannot be one, before any work starts: the
    missing folders are made and a file written in the last one (as root,
    ``os.access`` says yes to /proc and to read-only mounts), then everything
    made here is removed again, so a refusal later leaves nothing behind."""
    import tempfile

    if out.exists() and not out.is_dir():
        raise DrakeMfcError(f"{option} {out}: is a file; give a folder for the outputs")
    made = []
    try:
        probe = out
        while not probe.exists():
            made.append(probe)
            probe = probe.parent
        if not probe.is_dir():
            raise DrakeMfcError(f"{option} {out}: {probe} is a file, not a folder")
        try:
            for d in reversed(made):
                d.mkdir()
            with tempfile.TemporaryFile(dir=out):
                pass
        except OSError as e:
            where = next((d for d in reversed(made) if not d.exists()), out)
            raise DrakeMfcError(f"{option} {out}: cannot write there ({where}: {e.strerror or e}); "
                                "give a folder you can write to") from None
    finally:
        for d in made:                                   # deepest first; only what was made here
            try:
                d.rmdir()
            except OSError:
                pass


def check_output(path: Path, suffixes: tuple[str, ...], option: str) -> None:
    """Refuse a bad output path before any work starts."""
    if path.suffix not in suffixes:
        raise DrakeMfcError(f"{option} {path}: give a file ending in {' or '.join(suffixes)}")
    if path.is_dir():
        raise DrakeMfcError(f"{option} {path}: is a folder; give a file name")
    check_out_dir(path.parent, option)


class JsonReport:
    """``--json``: the command's usual report goes to stderr and one JSON document
    to stdout when it ends, nothing else there; the exit code is unchanged. The
    command fills ``doc``; an error (exit 2) still ends in a document, with
    ``ok: false``, the ``error`` and its ``report`` lines (and whatever the
    command had filled in)."""

    def __init__(self, args, command: str):
        self.on = bool(getattr(args, "json", False))
        self.doc: dict = {"schema": f"drake-mfc.{command}/1", "ok": True}
        self._stdout = None

    def __enter__(self) -> "JsonReport":
        if self.on:
            self._stdout = sys.stdout
            sys.stdout = sys.stderr
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if not self.on:
            return False
        sys.stdout = self._stdout
        if isinstance(exc, KeyboardInterrupt):            # Ctrl-C: the document says so (exit 130 stays)
            self.doc["ok"] = False
            self.doc["error"] = "interrupted (Ctrl-C)"
            self.doc.setdefault("outcome", "interrupted")
        elif exc is not None:
            if not isinstance(exc, DrakeMfcError):
                return False
            self.doc["ok"] = False
            self.doc["error"] = str(exc).split("\n")[0]
            failures = getattr(exc, "failures", None)
            if failures:
                self.doc["failures"] = dict(failures)
            self.doc["report"] = list(getattr(exc, "report", None) or [f"{k}: {v}" for k, v in (failures or {}).items()])
        import json

        print(json.dumps(_plain(self.doc), indent=2, allow_nan=False))
        return False


def _plain(x):
    """JSON-safe: numpy scalars and arrays as numbers and lists, inf/nan as null, paths as strings."""
    import math

    import numpy as np

    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x


def json_option(p) -> None:
    p.add_argument("--json", action="store_true",
                   help="print one JSON document on stdout (the report goes to stderr instead); exit codes unchanged")


def write_run(out: Path, s, metrics: dict, rollout: dict, title: str) -> None:
    """metrics.json, rollout.npz, snapshots.png and the resolved scenario.yaml (each atomically)."""
    from ..common.io import atomic_open, write_figure, write_json, write_npz
    from ..studies.plots import snapshots

    write_json(out / "metrics.json", metrics)
    write_npz(out / "rollout.npz", rollout)
    with atomic_open(out / "scenario.yaml", "w") as f:
        yaml.safe_dump(s.to_dict(), f, sort_keys=False)
    fig = snapshots(rollout, s.space, title)
    write_figure(out / "snapshots.png", fig)
    import matplotlib.pyplot as plt
    plt.close(fig)


def print_metrics(s, m: dict) -> None:
    r, md = m["return"], m["min_distance"]
    av = ("avoidance off" if s.c_rep is None else f"c_rep = {s.c_rep:g}" + (
        f", max_speed = {s.avoidance.max_speed:g}" if s.avoidance.max_speed is not None else ""))
    print(f"{s.name or s.task}: policy {s.policy}, N = {s.agents}, {m['episodes']} episode(s), "
          f"{'open' if s.open_loop else 'closed'} loop, {av}")
    if m["episodes"] == 1:
        print(f"return {r['mean']:.4f} (one episode: no confidence interval)")
    else:
        print(f"return {r['mean']:.4f} +- {r['ci95']:.4f} (95% CI), std {r['std']:.4f}")
    if md["min"] is None or md["min"] == float("inf"):
        print("min inter-agent distance: none (one agent)")
    else:
        print(f"min inter-agent distance: mean {md['mean']:.4f}, min {md['min']:.4f}")
    a = m.get("avoidance", {})
    if a.get("enabled") and a.get("max_step_ratio") is not None:
        print(f"avoidance {'stable' if a['stable'] else 'UNSTABLE'}: largest substep {a['max_step']:.4g}, "
              f"step ratio {a['max_step_ratio']:.3g} (safe <= {a['stable_fraction']:g})")
    warn_unstable(m)


def warn_unstable(m: dict) -> None:
    from ..env.evaluate import stability_warning

    w = stability_warning(m["avoidance"])
    if w:
        print(w, file=sys.stderr)


def backend_options(p: argparse.ArgumentParser) -> None:
    """The sweep engine's options, shared by ``sweep`` and ``reproduce``."""
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: processes on this machine (default); ray: Ray tasks (a local Ray on 127.0.0.1, "
                        "or an existing cluster with --address)")
    p.add_argument("--address", metavar="ADDR", help="an existing Ray cluster, e.g. 10.0.0.5:6379 or ray://host:10001")
    p.add_argument("--workers", type=positive_int, metavar="K", help="parallel cells (default: the cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


DEFAULT_FLIGHT_SCENARIO = "diagrams/moving_gaussian_flight.yaml"
DEFAULT_ARENA = "flight/arena.yaml"
DEFAULT_FLEET = "flight/crazyflies.yaml"


# -- the prior agents' calibration (drake-mfc calibrate, and train's end) --------------------------
def swarm_sizes_arg(text: str) -> tuple[int, ...]:
    from ..learn.config import _sizes

    return _sizes(text)


def prior_agents_grid(text: str) -> tuple[float, ...]:
    import argparse
    import math

    try:
        g = tuple(float(x) for x in text.split(","))
    except ValueError:
        g = ()
    if not g or any(not (math.isfinite(x) and x >= 0) for x in g):
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated finite numbers of agents >= 0, "
                                         "e.g. 0,10,30,100")
    return tuple(sorted(g))


def calibration_options(p, what: str) -> None:
    from ..learn.calibrate import EPISODES, GRID, SIZES

    p.add_argument("--calibrate-episodes", type=nonneg_int, default=EPISODES, metavar="E",
                   help=f"{what}episodes per swarm size and candidate (seeded apart from evaluation's; "
                        f"default: {EPISODES}" + ("; 0: skip the calibration)" if what else ")"))
    p.add_argument("--calibrate-sizes", type=swarm_sizes_arg, default=SIZES, metavar="N,N,...",
                   help=f"swarm sizes it must do well at (default: {','.join(map(str, SIZES))})")
    p.add_argument("--calibrate-grid", type=prior_agents_grid, default=GRID, metavar="N0,N0,...",
                   help=f"candidate prior agents (default: {','.join(f'{g:g}' for g in GRID)})")


def report(cal, path, write: bool, writer) -> None:
    print(f"prior agents N0 against the {cal.reference}: mean return gain over {cal.episodes} episodes "
          f"(seeds {cal.seed}..) per swarm size")
    print(cal.table())
    print(f"chosen N0 = {cal.prior_agents:g} (its smallest gain {min(cal.gain[cal.grid.index(cal.prior_agents)]):+.3f})")
    if write:
        writer(path, cal)
        print(f"wrote prior_agents {cal.prior_agents:g} into {path}")
