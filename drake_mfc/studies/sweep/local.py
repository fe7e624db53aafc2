"""The local backend: cells in processes on this machine (one process, ``workers`` 1)."""
from __future__ import annotations

from .cells import init_worker, payload, run_cell, write_record


def run(spec, todo, out, workers, bar, failures, address=None) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if workers == 1:
        for cid, c in todo:
            try:
                write_record(out, cid, run_cell(payload(spec, c)))
            except Exception as e:        # a cell's failure is reported, the others still run
                failures[cid] = f"{type(e).__name__}: {e}"
            bar.update(1)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=init_worker) as ex:
        futs = {ex.submit(run_cell, payload(spec, c)): cid for cid, c in todo}
        for f in as_completed(futs):
            cid = futs[f]
            try:
                write_record(out, cid, f.result())
            except Exception as e:
                failures[cid] = f"{type(e).__name__}: {e}"
            bar.update(1)
