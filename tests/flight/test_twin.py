"""The twin backend: the lab flight in process on a simulated clock, against the
same firmware model the cflib path flies over UDP."""
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import free_udp_block

from drake_mfc.core.errors import UploadError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import read_plan, write_plan
from drake_mfc.flight.lab.phases import fly_plan, tracking_error
from drake_mfc.flight.lab.upload import upload
from drake_mfc.flight.planning.plan import make_plan
from drake_mfc.flight.twin.backend import SimClock, TwinBackend
from drake_mfc.flight.twin.emulator import EmulatedFleet, Faults
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
FLEET = Fleet.load(ROOT / "flight/crazyflies.yaml")
ARENA = Arena.load(ROOT / "flight/arena.yaml")
#: short take-off and landing, no closed-loop check: these tests are about the protocol
FAST = ARENA.merged({"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}, "closed_loop": {"enabled": False}})


@pytest.fixture(scope="module")
def short_plan(tmp_path_factory):
    """4 epochs (2 s) for the default ten drones."""
    p = tmp_path_factory.mktemp("twin") / "short.mcap"
    write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), FAST, FLEET, epochs=4), p)
    return read_plan(p)


def test_the_sim_clock_ends_each_sleep_on_time_and_steps_every_drone():
    clock, seen = SimClock(step=0.01), []
    clock.add(lambda now, dt: seen.append(dt))
    for s in (0.025, 1e-13, 0.3, 0.0):
        t0 = clock.monotonic()
        clock.sleep(s)
        assert clock.monotonic() == t0 + s           # never short of the target (a watch loop would spin)
    assert abs(sum(seen) - 0.325) < 1e-12 and max(seen) <= 0.01 + 1e-15


@pytest.mark.long(22)
def test_the_default_plan_flies_on_the_twin_faster_than_real_time(tmp_path, default_plan):
    """The README's flight (ten drones, the 62-s plan) through upload, pre-flight
    and fly on the twin: every drone passes, starts, tracks its plan within 5 cm
    and lands, in simulated time longer than the wall time it took."""
    plan_file = tmp_path / "plan.mcap"
    write_plan(default_plan, plan_file)
    plan = read_plan(plan_file)
    b = TwinBackend(FLEET)
    t0 = time.perf_counter()
    rep, links = upload(plan, FLEET, arena=ARENA, preflight=True, keep_links=True, progress=False, backend=b,
                        toc_cache=tmp_path / "toc")
    assert rep.ok, rep.failures
    fl = fly_plan(plan, links, FLEET, ARENA, backend=b, log=lambda m: None)
    wall = time.perf_counter() - t0
    assert fl.ok and fl.start_spread <= ARENA.flight.max_start_spread
    assert b.clock.monotonic() > max(p.duration for p in plan.polys.values()) + ARENA.takeoff.duration
    assert b.clock.monotonic() > wall
    err = tracking_error(plan, fl)
    assert set(err) == set(FLEET.names) and max(e[:, 1].max() for e in err.values()) < 0.05
    for n in FLEET.names:
        kinds = b[n].kinds()
        assert [k for k in kinds if k in ("takeoff", "start_trajectory", "land", "stop")] == [
            "takeoff", "start_trajectory", "land", "stop"], n
        assert not b[n].flying and b[n].true_pos[2] < 0.05, n


@pytest.mark.long(20)
def test_twin_and_cflib_leave_the_same_firmware_state(short_plan, tmp_path):
    """The same upload through stock cflib over UDP and through the twin: every
    drone ends with the same trajectory memory, definitions and parameters, and
    the same parameter writes in the same order (the twin speaks the packets
    cflib sends, so a change on one side only fails here)."""
    base = free_udp_block(len(FLEET.names))
    udp = Fleet.from_dict({"robots": {n: {"enabled": True, "uri": f"udp://127.0.0.1:{base + i}",
                                          "initial_position": list(FLEET.robot(n).initial_position), "type": "cf21"}
                                      for i, n in enumerate(FLEET.names)},
                           "robot_types": {"cf21": {"motion_capture": {"enabled": False}}}})
    with EmulatedFleet.for_fleet(udp) as emu:
        rep, _ = upload(short_plan, udp, arena=FAST, preflight=True, progress=False, toc_cache=tmp_path / "toc")
        assert rep.ok, rep.failures
        wire = {n: (bytes(emu[n].memory), emu[n].trajectories, dict(emu[n].params),
                    [e.data["name"] for e in emu[n].events if e.kind == "param_set"]) for n in FLEET.names}
    b = TwinBackend(udp)
    rep, _ = upload(short_plan, udp, arena=FAST, preflight=True, progress=False, backend=b,
                    toc_cache=tmp_path / "toc")
    assert rep.ok, rep.failures
    for n in FLEET.names:
        twin = (bytes(b[n].memory), b[n].trajectories, dict(b[n].params),
                [e.data["name"] for e in b[n].events if e.kind == "param_set"])
        assert twin == wire[n], n


@pytest.mark.parametrize("fault,says", [(Faults(drift_after=0.5, drift_speed=2.0), "left its plan"),
                                        (Faults(link_lost_after=0.5), "lost the link"),
                                        (Faults(refuse_arming=True), "refused to arm")])
def test_a_fault_on_the_twin_lands_every_drone_and_names_the_one(short_plan, fault, says):
    b = TwinBackend(FLEET, {"cf04": fault})
    rep, links = upload(short_plan, FLEET, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    with pytest.raises(UploadError) as e:
        fly_plan(short_plan, links, FLEET, FAST, backend=b, log=lambda m: None)
    assert says in e.value.failures["cf04"] and set(e.value.failures) == {"cf04"}
    fl = e.value.flight
    assert fl.told_to_land and fl.stage == ("arming" if says == "refused to arm" else "trajectory")
    assert fl.outcome == "aborted"
    # landed: only what was seen on the ground; the silent drone is unknown, not landed
    want = {n: True for n in FLEET.names}
    if says == "lost the link":
        want["cf04"] = "unknown"
    assert fl.landed_state == want and fl.landed == (True if says != "lost the link" else "unknown")
    assert set(fl.landed_why) == {n for n, v in want.items() if v is not True}
    for n in FLEET.names:
        if n == "cf04" and says == "lost the link":
            continue                       # silent: it hears nothing more
        kinds = b[n].kinds()
        assert "land" in kinds or "takeoff" not in kinds, n     # every drone that rose was told to land
        assert kinds.count("stop") >= 1 or "takeoff" not in kinds, n
    assert np.isfinite(b.clock.monotonic())


def test_take_off_packets_spread_over_the_limit_abort_before_the_start(short_plan):
    """One slow link (0.15 s a packet) spreads the take-off packets over more than
    flight.max_start_spread (0.1 s) where no broadcast starts them: the flight is
    aborted before any trajectory starts, everyone told to land."""
    b = TwinBackend(FLEET, {"cf10": Faults(delay=0.15)})
    rep, links = upload(short_plan, FLEET, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    with pytest.raises(UploadError) as e:
        fly_plan(short_plan, links, FLEET, FAST, backend=b, log=lambda m: None)
    assert set(e.value.failures) == {"fleet"} and "take-off packets spread over" in e.value.failures["fleet"]
    assert e.value.flight.takeoff_spread > FAST.flight.max_start_spread
    for n in FLEET.names:
        kinds = b[n].kinds()
        assert "start_trajectory" not in kinds and "land" in kinds and "stop" in kinds, n
    # the same flight within the limit flies
    ok = ARENA.merged({"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}, "closed_loop": {"enabled": False},
                       "flight": {"max_start_spread": 0.5}})
    b = TwinBackend(FLEET, {"cf10": Faults(delay=0.15)})
    rep, links = upload(short_plan, FLEET, arena=ok, preflight=True, keep_links=True, progress=False, backend=b)
    assert fly_plan(short_plan, links, FLEET, ok, backend=b, log=lambda m: None).ok


@pytest.mark.parametrize("what", ["tumbled", "crashed", "locked"])
def test_a_supervisor_fault_in_flight_lands_everyone_and_names_the_drone(short_plan, what):
    b = TwinBackend(FLEET, {"cf04": Faults(supervisor_after=0.5, supervisor_fault=what)})
    rep, links = upload(short_plan, FLEET, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    with pytest.raises(UploadError) as e:
        fly_plan(short_plan, links, FLEET, FAST, backend=b, log=lambda m: None)
    assert e.value.failures == {"cf04": f"the supervisor reports it {what}"}
    fl = e.value.flight
    assert fl.told_to_land and fl.landed is False
    # the faulted drone is down but not landed; every other one was seen on the ground
    assert fl.landed_state == {n: (n != "cf04") for n in FLEET.names}
    assert f"not landed: the supervisor reports it {what}" in fl.landed_why["cf04"]
    for n in FLEET.names:
        kinds = b[n].kinds()
        assert "start_trajectory" in kinds and "stop" in kinds, n
        assert "land" in kinds or n == "cf04" and "land_refused" in kinds, n     # told to land (cf04 cannot)
        if n != "cf04":
            assert not b[n].flying and b[n].true_pos[2] < 0.05, n
