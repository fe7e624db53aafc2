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
"""
from __future__ import annotations

import functools
import hashlib
import itertools
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path


from .errors import ConfigError, DrakeMfcError
from .io import atomic_open, load_yaml, write_csv, write_json

KINDS = ("evaluate", "train")


@functools.lru_cache(maxsize=64)
def _file_sha1(path: str, mtime_ns: int, size: int) -> str:
    """SHA-1 of a file, read once per (path, modification time, size): cell ids
    of a sweep's many cells share one read of their policy file."""
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()


EVAL_KEYS = ("policy", "agents", "c_rep", "max_speed", "control", "seed", "limit")
TRAIN_KEYS = ("seed", "mode", "agents", "steps", "preset", "lr", "gamma", "lam", "kl_coeff", "kl_target", "clip",
              "vf_clip", "vf_coeff", "entropy_coeff", "train_batch", "minibatch", "sgd_iters", "num_envs",
              "target_samples", "obs_scale", "init", "init_episodes", "init_epochs", "init_std",
              "init_rounds", "init_occupied_only", "bc_coeff", "network", "init_log_std",
              "lr_schedule", "reward_scale", "eval_every")
EVAL_SETTINGS = ("limit_agents", "limit_replicas", "limit_grid", "batch_size")
RECORD_VERSION = 1


@dataclass
class SweepSpec:
    scenario: str
    grid: dict[str, list]
    kind: str = "evaluate"
    episodes: int = 20
    seed: int = 0
    settings: dict = field(default_factory=dict)
    source: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError("kind", self.kind, ", ".join(KINDS))
        allowed = EVAL_KEYS if self.kind == "evaluate" else TRAIN_KEYS
        if not isinstance(self.grid, dict) or not self.grid:
            raise ConfigError("grid", self.grid, "a mapping of option names to lists of values")
        for k, v in self.grid.items():
            if k not in allowed:
                raise ConfigError(f"grid.{k}", v, f"one of {', '.join(allowed)} ({self.kind} cells)")
            if not isinstance(v, list) or not v:
                raise ConfigError(f"grid.{k}", v, "a non-empty list of values")
        for name in ("episodes", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "episodes" else 0):
                raise ConfigError(name, v, f"an integer >= {1 if name == 'episodes' else 0}")
        if not isinstance(self.settings, dict):
            raise ConfigError("settings", self.settings, "a mapping")
        allowed_s = EVAL_SETTINGS if self.kind == "evaluate" else TRAIN_KEYS
        for k in self.settings:
            if k not in allowed_s:
                raise ConfigError(f"settings.{k}", self.settings[k], f"one of {', '.join(allowed_s)}")
        self.scenario_obj()                                   # validate the scenario now

    def scenario_obj(self):
        from .scenario import Scenario

        p = Path(self.scenario)
        if not p.is_absolute() and self.source and not p.exists():
            q = Path(self.source).parent / p
            if q.exists():
                p = q
        return Scenario.load(p)

    def cells(self) -> list[dict]:
        keys = list(self.grid)
        return [dict(zip(keys, combo)) for combo in itertools.product(*(self.grid[k] for k in keys))]

    def cell_id(self, cell: dict) -> str:
        scn = self.scenario_obj()
        doc = {"kind": self.kind, "scenario": scn.to_dict(), "cell": cell,
               "episodes": self.episodes, "seed": self.seed, "settings": self.settings, "version": RECORD_VERSION}
        if self.kind == "evaluate":
            # a policy file's content, not only its name: retraining a policy reruns its cells
            from .shipped import policy_path

            f = policy_path(str(cell.get("policy", scn.policy)))
            if f is not None and f.is_dir():
                f = f / "policy.safetensors"
            if f is not None and f.is_file():
                st = f.stat()
                doc["policy_sha1"] = _file_sha1(str(f.resolve()), st.st_mtime_ns, st.st_size)
        return hashlib.sha1(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]

    @classmethod
    def load(cls, path: str | Path) -> "SweepSpec":
        p = Path(path)
        d = load_yaml(p, "sweep")
        if not isinstance(d, dict):
            raise ConfigError("sweep", type(d).__name__, "a mapping with scenario and grid")
        known = {"scenario", "grid", "kind", "episodes", "seed", "settings"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(unknown[0], d[unknown[0]], "one of the keys " + ", ".join(sorted(known)))
        if "scenario" not in d or "grid" not in d:
            raise ConfigError("scenario" if "scenario" not in d else "grid", None, "a required key")
        return cls(scenario=str(d["scenario"]), grid=d["grid"], kind=d.get("kind", "evaluate"),
                   episodes=d.get("episodes", 20), seed=d.get("seed", 0), settings=d.get("settings") or {},
                   source=str(p))


# -- one cell (runs in a worker) -----------------------------------------------------
def run_cell(payload: dict) -> dict:
    """Run one cell from plain data (picklable for processes and Ray) and return its record."""
    import numba
    import torch

    threads = (torch.get_num_threads(), numba.get_num_threads())
    torch.set_num_threads(1)                 # one core per cell: parallelism is across cells
    numba.set_num_threads(1)
    try:
        return _run_cell(payload)
    finally:
        torch.set_num_threads(threads[0])
        numba.set_num_threads(threads[1])


def _run_cell(payload: dict) -> dict:
    from .scenario import Scenario

    t0 = time.perf_counter()
    scn = Scenario.from_dict(payload["scenario"], name=payload["scenario"].get("name", ""))
    cell, kind = payload["cell"], payload["kind"]
    if kind == "evaluate":
        from .evaluate import evaluate

        s = scn.replace(seed=int(cell.get("seed", payload["seed"])))
        if "policy" in cell:
            s = s.with_options(policy=str(cell["policy"]))
        if "agents" in cell:
            s = s.with_options(agents=int(cell["agents"]))
        if "c_rep" in cell:
            s = s.with_options(avoidance=False) if cell["c_rep"] is None else s.with_options(c_rep=float(cell["c_rep"]))
        if "max_speed" in cell and cell["max_speed"] is not None:
            s = s.with_options(max_speed=float(cell["max_speed"]))
        if "control" in cell:
            if cell["control"] not in ("closed_loop", "open_loop"):
                raise ConfigError("grid.control", cell["control"], "closed_loop or open_loop")
            s = s.replace(control=cell["control"])
        res = evaluate(s, episodes=payload["episodes"], batch_size=int(payload["settings"].get("batch_size", 32)),
                       progress=False)
        metrics = res.metrics()
        if cell.get("limit"):
            from .limit import limit_return
            st = payload["settings"]
            metrics["limit"] = limit_return(s, agents=int(st.get("limit_agents", 100_000)),
                                            replicas=int(st.get("limit_replicas", 4)),
                                            grid=int(st.get("limit_grid", 48))).to_dict()
        out = {"metrics": metrics}
    else:
        import tempfile

        from .learn import PPOConfig
        from .learn.config import preset_key, preset_settings
        from .learn.run import EVAL_EVERY, read_progress, train

        opts = {**payload["settings"], **cell}
        s = scn.with_options(agents=int(opts.pop("agents"))) if "agents" in opts else scn
        kw = preset_settings(opts.pop("preset", "shipped"), preset_key(s), opts.get("mode", "mfc"))
        kw.update(opts)
        kw.setdefault("seed", payload["seed"])
        kw["checkpoint_every"] = 0
        eval_every = kw.pop("eval_every", EVAL_EVERY)
        if isinstance(eval_every, bool) or not isinstance(eval_every, int) or eval_every < 0:
            raise ConfigError("eval_every", eval_every, "an integer >= 0 (0: no score evaluations)")
        cfg = PPOConfig(**kw)
        with tempfile.TemporaryDirectory(prefix="drake-mfc-cell-") as tmp:
            train(s, cfg, Path(tmp) / "run", progress=False, eval_every=eval_every)
            rows = read_progress(Path(tmp) / "run" / "progress.csv")
            policy = (Path(tmp) / "run" / "policy.safetensors").read_bytes()
        done = [r for r in rows if r["mean_return"] == r["mean_return"]]
        out = {"final_return": done[-1]["mean_return"] if done else None, "steps": rows[-1]["steps"],
               "progress": rows, "policy_safetensors_hex": policy.hex()}
    return {"version": RECORD_VERSION, "kind": kind, "cell": cell, "wall_s": time.perf_counter() - t0, **out}


def _init_worker() -> None:
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")


# -- the driver ----------------------------------------------------------------------
@dataclass
class SweepReport:
    total: int
    skipped: int
    ran: int
    seconds: float
    results_csv: Path
    failures: dict[str, str] = field(default_factory=dict)


def _read_record(path: Path, cell: dict) -> dict | None:
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("version") != RECORD_VERSION or rec.get("cell") != cell:
        return None
    return rec


def _payload(spec: SweepSpec, cell: dict) -> dict:
    return {"scenario": spec.scenario_obj().to_dict(), "cell": cell, "kind": spec.kind, "episodes": spec.episodes,
            "seed": spec.seed, "settings": spec.settings}


def _write_record(out: Path, cid: str, rec: dict) -> None:
    if "policy_safetensors_hex" in rec:                         # a training cell: its policy beside the record
        data = bytes.fromhex(rec.pop("policy_safetensors_hex"))
        with atomic_open(out / "cells" / f"{cid}.safetensors", "wb") as f:
            f.write(data)
        rec["policy"] = f"cells/{cid}.safetensors"
    write_json(out / "cells" / f"{cid}.json", rec)


def run_sweep(spec: SweepSpec, out: str | Path, backend: str = "local", workers: int | None = None,
              address: str | None = None, progress: bool = True) -> SweepReport:
    from tqdm.auto import tqdm

    if backend not in ("local", "ray"):
        raise ConfigError("--backend", backend, "local or ray")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DrakeMfcError(f"--out {out}: is a file; give a folder for the sweep")
    (out / "cells").mkdir(parents=True, exist_ok=True)
    cells = spec.cells()
    ids = [spec.cell_id(c) for c in cells]
    todo = [(cid, c) for cid, c in zip(ids, cells) if _read_record(out / "cells" / f"{cid}.json", c) is None]
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    failures: dict[str, str] = {}
    bar = tqdm(total=len(todo), desc=f"sweep {Path(spec.source).stem or 'cells'}", unit="cell",
               disable=None if progress else True)
    try:
        if todo and backend == "local":
            _run_local(spec, todo, out, workers, bar, failures)
        elif todo:
            _run_ray(spec, todo, out, workers, address, bar, failures)
    finally:
        bar.close()
    csv_path = write_results(spec, out)
    return SweepReport(len(cells), len(cells) - len(todo), len(todo) - len(failures), time.perf_counter() - t0,
                       csv_path, failures)


def _run_local(spec, todo, out, workers, bar, failures) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if workers == 1:
        for cid, c in todo:
            try:
                _write_record(out, cid, run_cell(_payload(spec, c)))
            except Exception as e:        # a cell's failure is reported, the others still run
                failures[cid] = f"{type(e).__name__}: {e}"
            bar.update(1)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_init_worker) as ex:
        futs = {ex.submit(run_cell, _payload(spec, c)): cid for cid, c in todo}
        for f in as_completed(futs):
            cid = futs[f]
            try:
                _write_record(out, cid, f.result())
            except Exception as e:
                failures[cid] = f"{type(e).__name__}: {e}"
            bar.update(1)


def ray_init(address: str | None, workers: int):
    """Start (or join) Ray; a local Ray listens on 127.0.0.1 only (these variables
    must be set before ray is first imported: a program that imported ray itself
    should set them first)."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    # (no NUMBA_NUM_THREADS here: changing it in this process after numba started its
    # threads is an error; run_cell pins every cell to one thread itself)
    try:
        import ray
    except ImportError:
        raise DrakeMfcError("--backend ray needs Ray: pip install -c constraints.txt -e \".[ray]\"") from None
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
    return ray


def _run_ray(spec, todo, out, workers, address, bar, failures) -> None:
    ray = ray_init(address, workers)
    remote = ray.remote(num_cpus=1)(run_cell)
    pending = {remote.remote(_payload(spec, c)): cid for cid, c in todo}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            cid = pending.pop(ref)
            try:
                _write_record(out, cid, ray.get(ref))
            except Exception as e:
                failures[cid] = f"{type(e).__name__}: {e}"
            bar.update(1)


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
        rec = _read_record(out / "cells" / f"{cid}.json", c)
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
