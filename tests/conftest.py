import os

if os.environ.get("PYTEST_XDIST_WORKER"):
    # in parallel, one thread each (torch, numba, OpenMP; the commands the tests run inherit it): the
    # workers share the cores, and spinning thread pools on oversubscribed cores cost more than they give
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import pytest  # noqa: E402
import torch  # noqa: E402

from drake_mfc.scenario import Scenario

torch.set_default_dtype(torch.float64)


def pytest_collection_modifyitems(config, items):
    """Every test not marked ``long`` or ``slow`` is ``quick``: ``pytest -m quick``
    is the edit-test loop. The longest tests go first (``@pytest.mark.long(seconds)``:
    measured serially on two cores), so that in parallel none starts last."""
    def seconds(item) -> float:
        m = item.get_closest_marker("long")
        return float(m.args[0]) if m is not None and m.args else 2.0 if m is not None else 0.0

    for item in items:
        if item.get_closest_marker("long") is None and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.quick)
    items.sort(key=seconds, reverse=True)            # stable: the file order within equal weights
    workers = getattr(config, "workerinput", {}).get("workercount", 1)
    if workers > 1:
        items[:] = _deal(items, workers, seconds)


def _deal(items: list, workers: int, seconds) -> list:
    """The order in which ``--dist worksteal`` hands each worker a balanced share:
    it gives worker i the next ``remaining // (workers - i)`` items in a row, so
    the long tests (longest first) are dealt to the least loaded share and the
    quick ones fill the shares up to those counts; a worker that runs dry steals
    from the end of another's share (quick tests)."""
    sizes, left = [], len(items)
    for i in range(workers):
        sizes.append(left // (workers - i))
        left -= sizes[-1]
    shares: list[list] = [[] for _ in range(workers)]
    load = [0.0] * workers
    rest = []
    for item in items:                               # already longest first
        s = seconds(item)
        free = [i for i in range(workers) if len(shares[i]) < sizes[i]]
        if s <= 0 or not free:
            rest.append(item)
            continue
        i = min(free, key=lambda k: load[k])
        shares[i].append(item)
        load[i] += s
    for item in rest:
        i = next(k for k in range(workers) if len(shares[k]) < sizes[k])
        shares[i].append(item)
    return [item for share in shares for item in share]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """``DRAKE_MFC_TEST_CPU=FILE``: append each test's wall and CPU seconds (this
    process's threads and the commands it waited for) to FILE, a line each, to see
    what the suite spends its cores on (``scripts/test_cpu.py`` sums it)."""
    out = os.environ.get("DRAKE_MFC_TEST_CPU")
    if not out:
        yield
        return
    import resource
    import time

    def cpu() -> float:
        a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime

    t0, c0 = time.perf_counter(), cpu()
    yield
    with open(out, "a") as f:
        f.write(f"{time.perf_counter() - t0:.2f}\t{cpu() - c0:.2f}\t{item.nodeid}\n")


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: a worker per core plus one. The lab flights and the docs' flights
    wait in real time on the emulated drones, so one more worker keeps the cores busy."""
    import os

    return (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1) + 1


@pytest.fixture
def small():
    """A factory of small scenarios for fast tests."""
    def make(task="aggregation", agents=20, steps=5, **kw):
        return Scenario(task=task, agents=agents, steps=steps, name=task, **kw)
    return make


@pytest.fixture(autouse=True, scope="session")
def _score_cache(tmp_path_factory):
    """Training runs score their policies against cached references; keep that
    cache inside the test session rather than in the user's ~/.cache."""
    import os

    old = os.environ.get("DRAKE_MFC_SCORE_CACHE")
    os.environ["DRAKE_MFC_SCORE_CACHE"] = str(tmp_path_factory.mktemp("score_cache"))
    yield
    if old is None:
        os.environ.pop("DRAKE_MFC_SCORE_CACHE", None)
    else:
        os.environ["DRAKE_MFC_SCORE_CACHE"] = old


def free_udp_block(n: int, tries: int = 200) -> int:
    """The first of ``n`` consecutive UDP ports on 127.0.0.1 that are free now,
    drawn from a range of its own per pytest-xdist worker (gw0: 20000-21499,
    gw1: 21500-22999, ...; below Linux's ephemeral ports), so tests that serve
    emulated drones run in parallel without meeting on a port. The port below the
    block is free too: the emulated radio's broadcast address."""
    import os
    import random
    import socket

    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    lo = 20000 + 1500 * (int(worker[2:]) % 8 if worker[2:].isdigit() else 0)
    rnd = random.Random()
    for _ in range(tries):
        base = rnd.randrange(lo + 1, lo + 1500 - n)
        socks = []
        try:
            for p in range(base - 1, base + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free UDP ports in {lo}-{lo + 1499}")


@pytest.fixture
def udp_ports():
    """``udp_ports(n)``: the first of n consecutive free loopback UDP ports (see
    :func:`free_udp_block`)."""
    return free_udp_block


@pytest.fixture(scope="session")
def default_plan():
    """The README's plan (the moving Gaussian's shipped policy on flight/arena.yaml and
    flight/crazyflies.yaml, closed-loop check included), made once per test process
    for every module that reads it; tests must not change it."""
    from pathlib import Path

    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.planning.plan import make_plan

    root = Path(__file__).resolve().parents[1]
    return make_plan(Scenario.load(root / "diagrams/moving_gaussian_flight.yaml"), Arena.load(root / "flight/arena.yaml"),
                     Fleet.load(root / "flight/crazyflies.yaml"))

