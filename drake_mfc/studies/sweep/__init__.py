"""Sweeps: a grid of independent cells (evaluations or training runs), each
stored as its own file so a sweep resumes, run as local processes or as Ray
tasks (docs/architecture.md, "Scaling out").

    scenario: diagrams/aggregation.yaml
    grid:                     # every combination is one cell
      policy: [policies/aggregation, oracle]
      agents: [10, 100, 1000]
      c_rep: [null, 0.001]
      control: [closed_loop, open_loop]
    episodes: 20
    seed: 0

Evaluation grid keys: policy, agents, c_rep (null: avoidance off), max_speed,
control, seed, limit. A training sweep has ``kind: train`` and grid keys among
seed, mode, agents, steps, preset and the PPO settings (lr, gamma, lam, ...),
and ``eval_every`` (environment steps between the training's score evaluations,
as ``train --eval-every``; 0: none, for cells whose score nobody reads);
``settings:`` holds the settings shared by every cell (e.g. ``steps``).

Cell ``k`` is written atomically to ``DIR/cells/<id>.json`` (the id hashes the
resolved scenario, the cell and the shared settings); a rerun skips finished
cells and redoes missing or unreadable ones. ``DIR/results.csv`` has one row
per cell. Workers return their records and the driver writes them, so a Ray
cluster needs no shared disk.

The package: ``spec`` (the file and its cells), ``cells`` (one cell in a worker, its record),
one module a backend (``local``, ``ray``; a new backend is a module with ``run`` named in
:data:`BACKENDS`), and here the driver.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from ...core.errors import ConfigError, DrakeMfcError
from ...common.io import write_csv
from . import local, ray
from .cells import read_record, run_cell  # noqa: F401
from .spec import EVAL_KEYS, KINDS, RECORD_VERSION, TRAIN_KEYS, SweepSpec  # noqa: F401

#: the backends by name: each a module whose ``run(spec, todo, out, workers, bar, failures, address=)``
#: runs the cells ``todo`` and writes their records (``cells.write_record``)
BACKENDS = {"local": local.run, "ray": ray.run}


@dataclass
class SweepReport:
    total: int
    skipped: int
    ran: int
    seconds: float
    results_csv: Path
    failures: dict[str, str] = field(default_factory=dict)


def run_sweep(spec: SweepSpec, out: str | Path, backend: str = "local", workers: int | None = None,
              address: str | None = None, progress: bool = True) -> SweepReport:
    from tqdm.auto import tqdm

    if backend not in BACKENDS:
        raise ConfigError("--backend", backend, " or ".join(BACKENDS))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DrakeMfcError(f"--out {out}: is a file; give a folder for the sweep")
    (out / "cells").mkdir(parents=True, exist_ok=True)
    cells = spec.cells()
    ids = [spec.cell_id(c) for c in cells]
    todo = [(cid, c) for cid, c in zip(ids, cells) if read_record(out / "cells" / f"{cid}.json", c) is None]
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    failures: dict[str, str] = {}
    bar = tqdm(total=len(todo), desc=f"sweep {Path(spec.source).stem or 'cells'}", unit="cell",
               disable=None if progress else True)
    try:
        if todo:
            BACKENDS[backend](spec, todo, out, workers, bar, failures, address=address)
    finally:
        bar.close()
    csv_path = write_results(spec, out)
    return SweepReport(len(cells), len(cells) - len(todo), len(todo) - len(failures), time.perf_counter() - t0,
                       csv_path, failures)


def write_results(spec: SweepSpec, out: Path) -> Path:
    """``DIR/results.csv``: the grid's columns and each cell's numbers, in grid order."""
    keys = list(spec.grid)
    if spec.kind == "evaluate":
        extra = ["return_mean", "return_ci95", "min_distance_min", "stable", "limit_return", "limit_error", "wall_s",
                 "cell_id"]
    else:
        extra = ["final_return", "steps", "policy", "wall_s", "cell_id"]
    rows = []
    for c in spec.cells():
        cid = spec.cell_id(c)
        rec = read_record(out / "cells" / f"{cid}.json", c)
        vals = ["" if c[k] is None else c[k] for k in keys]
        if rec is None:
            rows.append(vals + [""] * (len(extra) - 1) + [cid])
            continue
        if spec.kind == "evaluate":
            m = rec["metrics"]
            lim = m.get("limit") or {}
            rows.append(vals + [m["return"]["mean"], m["return"]["ci95"], m["min_distance"]["min"],
                               m.get("avoidance", {}).get("stable"), lim.get("return", ""), lim.get("error_estimate", ""),
                               round(rec["wall_s"], 3), cid])
        else:
            rows.append(vals + [rec["final_return"], rec["steps"], rec.get("policy", ""), round(rec["wall_s"], 3), cid])
    path = out / "results.csv"
    write_csv(path, keys + extra, rows)
    return path
