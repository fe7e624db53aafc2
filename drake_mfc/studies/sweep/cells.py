"""One cell of a sweep, run from plain data in a worker (a process or a Ray task), and its record
on disk: what every backend runs and how the driver keeps what it returns."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from ...core.errors import ConfigError
from ...common.io import atomic_open, write_json
from .spec import RECORD_VERSION, SweepSpec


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
    from ...scenario import Scenario

    t0 = time.perf_counter()
    scn = Scenario.from_dict(payload["scenario"], name=payload["scenario"].get("name", ""))
    cell, kind = payload["cell"], payload["kind"]
    if kind == "evaluate":
        from ...env.evaluate import evaluate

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
            from ..limit import limit_return
            st = payload["settings"]
            metrics["limit"] = limit_return(s, agents=int(st.get("limit_agents", 100_000)),
                                            replicas=int(st.get("limit_replicas", 4)),
                                            grid=int(st.get("limit_grid", 48))).to_dict()
        out = {"metrics": metrics}
    else:
        import tempfile

        from ...learn import PPOConfig
        from ...learn.config import preset_key, preset_settings
        from ...learn.run import EVAL_EVERY, read_progress, train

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


def init_worker() -> None:
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def read_record(path: Path, cell: dict) -> dict | None:
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("version") != RECORD_VERSION or rec.get("cell") != cell:
        return None
    return rec


def payload(spec: SweepSpec, cell: dict) -> dict:
    return {"scenario": spec.scenario_obj().to_dict(), "cell": cell, "kind": spec.kind, "episodes": spec.episodes,
            "seed": spec.seed, "settings": spec.settings}


def write_record(out: Path, cid: str, rec: dict) -> None:
    if "policy_safetensors_hex" in rec:                         # a training cell: its policy beside the record
        data = bytes.fromhex(rec.pop("policy_safetensors_hex"))
        with atomic_open(out / "cells" / f"{cid}.safetensors", "wb") as f:
            f.write(data)
        rec["policy"] = f"cells/{cid}.safetensors"
    write_json(out / "cells" / f"{cid}.json", rec)
