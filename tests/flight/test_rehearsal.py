"""``upload --start --rehearse``: the whole lab sequence with the motors held off
by the firmware's own override (``motorPowerSet.enable`` = 1, ``m1``..``m4`` = 0),
on the twin; the emulator honours the override as the firmware does."""
import struct
from pathlib import Path

import pytest

from drake_mfc.core.errors import UploadError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import read_plan, write_plan
from drake_mfc.flight.lab.phases import PREFLIGHT_TIMEOUT_MAX_S, fly_plan, rehearsal_window
from drake_mfc.flight.lab.upload import upload
from drake_mfc.flight.planning.plan import make_plan
from drake_mfc.flight.timeline import flight_timeline
from drake_mfc.flight.twin.backend import TwinBackend
from drake_mfc.flight.twin.emulator import EmulatedCrazyflie, Faults
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
FLEET = Fleet.load(ROOT / "flight/crazyflies.yaml")
ARENA = Arena.load(ROOT / "flight/arena.yaml")
FAST = ARENA.merged({"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}, "closed_loop": {"enabled": False}})
#: the high-level commander's take-off (COMMAND_TAKEOFF_2): group 0, 1 m, yaw 0, no yaw, 1 s
TAKEOFF = struct.pack("<BBff?f", 7, 0, 1.0, 0.0, False, 1.0)
OVERRIDE = ("motorPowerSet.m1", "motorPowerSet.m2", "motorPowerSet.m3", "motorPowerSet.m4", "motorPowerSet.enable")


@pytest.fixture(scope="module")
def short_plan(tmp_path_factory):
    p = tmp_path_factory.mktemp("rehearse") / "short.mcap"
    write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), FAST, FLEET, epochs=4), p)
    return read_plan(p)


def _sets(drone, name):
    return [(e.t, e.data["value"]) for e in drone.events if e.kind == "param_set" and e.data["name"] == name]


def _rehearse(plan, arena, faults=None):
    b = TwinBackend(FLEET, faults or {})
    rep, links = upload(plan, FLEET, arena=arena, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    return b, links


def test_a_rehearsal_runs_every_phase_with_the_motors_off_and_undoes_the_override(short_plan):
    logs = []
    b, links = _rehearse(short_plan, FAST)
    fl = fly_plan(short_plan, links, FLEET, FAST, backend=b, log=logs.append, rehearse=True)
    assert fl.ok and fl.rehearsal is not None and fl.rehearsal["released"] == FLEET.names
    assert any("tracking and altitude checks are skipped" in m for m in logs)
    for n in FLEET.names:
        d = b[n]
        kinds = d.kinds()
        # every phase's commands reached the drone, in order, and it never left the floor
        assert [k for k in kinds if k in ("takeoff", "start_trajectory", "land", "stop")] == [
            "takeoff", "start_trajectory", "land", "stop"], n
        assert not d.has_flown and d.true_pos[2] == 0.0, n
        arming = [e.t for e in d.events if e.kind == "arming_request" and e.data["arm"]]
        disarming = [e.t for e in d.events if e.kind == "arming_request" and not e.data["arm"]]
        # the override is on (outputs zeroed first) before the arming request, and off only after the disarm
        assert [v for _, v in _sets(d, "motorPowerSet.enable")] == [1, 0], n
        (t_on, _), (t_off, _) = _sets(d, "motorPowerSet.enable")
        assert all(_sets(d, m) and _sets(d, m)[0][1] == 0 and _sets(d, m)[0][0] <= t_on for m in OVERRIDE[:4]), n
        assert t_on < arming[0] and disarming and t_off >= disarming[-1], n
        assert d.params["motorPowerSet.enable"] == 0 and d.params["supervisor.prefltTimeout"] == 30000, n
        # the preflight timeout covered the sequence: never disarmed by it
        assert "disarmed" not in kinds, n


def test_without_the_override_the_same_sequence_flies(short_plan):
    b, links = _rehearse(short_plan, FAST)
    assert fly_plan(short_plan, links, FLEET, FAST, backend=b, log=lambda m: None).ok
    assert all(b[n].has_flown for n in FLEET.names)
    assert all(not _sets(b[n], "motorPowerSet.enable") for n in FLEET.names)


def test_a_fault_in_a_rehearsal_still_undoes_the_override_on_every_drone(short_plan):
    """A lost link on one drone: everyone lands, and every drone that still hears
    gets its override undone; the silent one is named as still overridden."""
    logs = []
    b, links = _rehearse(short_plan, FAST, {"cf04": Faults(link_lost_after=0.5)})
    with pytest.raises(UploadError) as e:
        fly_plan(short_plan, links, FLEET, FAST, backend=b, log=logs.append, rehearse=True)
    assert "lost the link" in e.value.failures["cf04"]
    reh = e.value.flight.rehearsal
    assert reh["released"] == [n for n in FLEET.names if n != "cf04"] and set(reh["not_released"]) == {"cf04"}
    assert any("cf04" in m and "power-cycle" in m for m in logs)
    for n in FLEET.names:
        if n != "cf04":
            assert b[n].params["motorPowerSet.enable"] == 0 and not b[n].has_flown, n
    assert b["cf04"].params["motorPowerSet.enable"] == 1


def test_a_rehearsal_ignores_tracking_but_not_the_supervisor(short_plan):
    b, links = _rehearse(short_plan, FAST, {"cf02": Faults(supervisor_after=0.5, supervisor_fault="tumbled")})
    with pytest.raises(UploadError) as e:
        fly_plan(short_plan, links, FLEET, FAST, backend=b, log=lambda m: None, rehearse=True)
    assert e.value.failures == {"cf02": "the supervisor reports it tumbled"}
    assert all(b[n].params["motorPowerSet.enable"] == 0 for n in FLEET.names)


def test_the_rehearsal_window_fits_the_firmwares_preflight_timeout(default_plan):
    """The firmware disarms an armed drone that has not flown after
    supervisor.prefltTimeout (a uint16 of ms): a sequence that fits gets a timeout
    covering it; the default plan's (69.7 s) does not, so its rehearsal lands early,
    within the limit, and says so."""
    short = rehearsal_window(FAST, 2.0)
    tl = flight_timeline(FAST, 2.0)
    assert short["timeout_ms"] >= 1000 * short["sequence_s"] and not short["shortened"]
    assert short["trajectory_s"] == pytest.approx(tl["land"] - tl["start"])          # all of it, as in flight
    duration = max(p.duration for p in default_plan.polys)
    long = rehearsal_window(ARENA, duration)
    assert long["timeout_ms"] == 65535 and long["sequence_s"] > PREFLIGHT_TIMEOUT_MAX_S
    assert 0 < long["trajectory_s"] < duration
    assert long["land_s"] + ARENA.landing.duration < PREFLIGHT_TIMEOUT_MAX_S


@pytest.mark.long(8)
def test_the_default_plans_rehearsal_lands_before_the_firmware_would_disarm(tmp_path, default_plan):
    plan_file = tmp_path / "plan.mcap"
    write_plan(default_plan, plan_file)
    plan = read_plan(plan_file)
    logs = []
    b, links = _rehearse(plan, ARENA)
    fl = fly_plan(plan, links, FLEET, ARENA, backend=b, log=logs.append, rehearse=True)
    assert fl.ok, fl.faults
    assert any("lands after" in m and "supervisor.prefltTimeout" in m for m in logs)
    for n in FLEET.names:
        assert "disarmed" not in b[n].kinds() and not b[n].has_flown, n
        assert [v for _, v in _sets(b[n], "supervisor.prefltTimeout")] == [65535, 30000], n


def test_the_emulator_holds_the_motors_as_the_firmware_does():
    """motorPowerSet.enable = 1 with zero outputs: a take-off command does not
    lift it, the supervisor does not see it flying, and the preflight timeout
    disarms it and stops the high-level commander (crtpCommanderBlock)."""
    d = EmulatedCrazyflie("cf", None)
    d.params.update({"motorPowerSet.enable": 1, "supervisor.prefltTimeout": 2000})
    d._supervisor(1, bytes([0x01, 1]))                         # arm
    assert d.armed
    d._hl_command(7, TAKEOFF)
    for k in range(150):
        d._step(k * 0.01, 0.01)
    assert d.true_pos[2] == 0.0 and not d.flying and d.armed
    for k in range(150, 260):
        d._step(k * 0.01, 0.01)
    assert not d.armed and "disarmed" in d.kinds() and d._plan is None
    # the same without the override takes off
    d = EmulatedCrazyflie("cf", None)
    d._supervisor(1, bytes([0x01, 1]))
    d._hl_command(7, TAKEOFF)
    for k in range(150):
        d._step(k * 0.01, 0.01)
    assert d.flying and d.true_pos[2] > 0.1
    # zero outputs in the air: it drops, and the supervisor no longer sees it flying
    d.params["motorPowerSet.enable"] = 1
    d._step(1.5, 0.01)
    assert d.true_pos[2] == 0.0 and not d.flying
