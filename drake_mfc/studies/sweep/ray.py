"""The Ray backend: cells as Ray tasks, on this machine or a cluster (``address``); workers
return their records, so a cluster needs no shared disk."""
from __future__ import annotations

import os

from ...core.errors import DrakeMfcError
from .cells import payload, run_cell, write_record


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


def run(spec, todo, out, workers, bar, failures, address=None) -> None:
    ray = ray_init(address, workers)
    remote = ray.remote(num_cpus=1)(run_cell)
    pending = {remote.remote(payload(spec, c)): cid for cid, c in todo}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            cid = pending.pop(ref)
            try:
                write_record(out, cid, ray.get(ref))
            except Exception as e:
                failures[cid] = f"{type(e).__name__}: {e}"
            bar.update(1)
