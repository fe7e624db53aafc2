"""Each firmware's own commands and clock (issue 47): every packet the tool packs itself takes
the form the drone's CRTP protocol version knows (START_TRAJECTORY before 10, GO_TO before 8;
a radio of mixed drones broadcasts what all understand), the emulator answers a command its
version lacks as the firmware does (ENOEXEC on a unicast, nothing on a broadcast), and a drone
whose clock runs off wall time is timed by its fitted rate and named, never faulted."""
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml

from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import read_plan, write_plan
from drake_mfc.flight.lab.phases import fly_plan
from drake_mfc.flight.lab.radio import Telemetry, hl_go_to, hl_start_trajectory
from drake_mfc.flight.lab.upload import upload
from drake_mfc.flight.planning.plan import make_plan
from drake_mfc.flight.twin.backend import SimClock, TwinBackend
from drake_mfc.flight.twin.emulator import ENOEXEC, EmulatedCrazyflie, Faults
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
ARENA = Arena.load(ROOT / "flight/arena.yaml")
FAST = ARENA.merged({"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}, "closed_loop": {"enabled": False}})


@pytest.fixture(scope="module")
def fleet4(tmp_path_factory) -> Fleet:
    d = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    d["robots"] = dict(list(d["robots"].items())[:4])
    f = tmp_path_factory.mktemp("versions") / "fleet.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    return Fleet.load(f)


@pytest.fixture(scope="module")
def plan4(fleet4, tmp_path_factory):
    p = tmp_path_factory.mktemp("versions_plan") / "p4.mcap"
    write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), FAST, fleet4, epochs=4), p)
    return read_plan(p)


def _fly(plan, fleet, faults=None, **twin):
    b = TwinBackend(fleet, faults or {}, **twin)
    b.udp_broadcasts = True                   # its radios broadcast, as the emulator's and Crazyradios do
    rep, links = upload(plan, fleet, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    lines: list[str] = []
    return b, fly_plan(plan, links, fleet, FAST, backend=b, log=lines.append), lines


def _unknown_commands(b, n) -> list[int]:
    """The high-level command numbers drone ``n``'s firmware did not know (answered ENOEXEC)."""
    return [e.data.get("command") for e in b[n].events if e.kind == "hl_unknown"]


def test_the_packers_take_the_protocols_form():
    """Bug: START_TRAJECTORY_2 (13) or GO_TO_2 (12) sent to a firmware that knows neither."""
    assert hl_start_trajectory(1, 2, 12)[0] == 13 and hl_start_trajectory(1, 2, 10)[0] == 13
    old = hl_start_trajectory(1, 2, 9)
    assert old == struct.pack("<BBBBBf", 5, 2, 0, 0, 1, 1.0)         # group, relative, reversed, id, scale
    assert hl_go_to((1, 2, 3), 0.5, protocol=8)[0] == 12
    assert hl_go_to((1, 2, 3), 0.5, protocol=7) == struct.pack("<BBBfffff", 4, 0, 0, 1, 2, 3, 0.0, 0.5)


def test_the_emulator_refuses_a_command_its_version_lacks():
    """Protocol 7: GO_TO_2 and START_TRAJECTORY_2 get ENOEXEC and do nothing; GO_TO (4) is flown."""
    d = EmulatedCrazyflie("cf01", None, clock=SimClock(), protocol_version=7)
    assert d._hl_command(12, hl_go_to((0, 0, 1), 1.0, protocol=12)) == ENOEXEC
    assert d._hl_command(13, hl_start_trajectory(1, 0, 12)) == ENOEXEC
    assert [e.data["command"] for e in d.events if e.kind == "hl_unknown"] == [12, 13]
    assert d._plan is None
    d12 = EmulatedCrazyflie("cf02", None, clock=SimClock())
    assert d12._hl_command(12, hl_go_to((0, 0, 1), 1.0)) != ENOEXEC           # blocked (not armed), but known


def test_a_protocol_7_fleet_starts_from_one_broadcast_with_no_command_refused(plan4, fleet4):
    b, fl, lines = _fly(plan4, fleet4, protocol_version=7)
    assert fl.ok, (fl.faults, lines)
    assert "one broadcast" in fl.start_method
    for n in fleet4.names:
        assert not _unknown_commands(b, n), f"{n} got a command its protocol lacks"
        assert any(e.kind == "start_trajectory" for e in b[n].events)


def test_a_mixed_radio_broadcasts_what_all_its_drones_understand(plan4, fleet4):
    """One drone of the radio on protocol 7, the rest 12: the start goes as START_TRAJECTORY (5),
    every drone starts, and the radio is named once."""
    old = fleet4.names[1]
    b, fl, lines = _fly(plan4, fleet4, protocol_version={old: 7})
    assert fl.ok, (fl.faults, lines)
    assert all(any(e.kind == "start_trajectory" for e in b[n].events) for n in fleet4.names)
    notes = [m for m in lines if "speak CRTP protocols" in m]
    assert len(notes) == 1 and "7: " + old in notes[0] and "protocol 7's form" in notes[0]


def test_a_protocol_7_fleet_flies_closed_loop_with_go_to(tmp_path):
    """The closed loop's go_to goes as COMMAND_GO_TO (4) to protocol-7 drones: none refused."""
    from test_closed_loop import closed

    s, b, (fl, rec), lines = closed(tmp_path, n=3, epochs=3, protocol_version=7)
    assert fl.ok, (fl.faults, lines)
    for n in b.fleet.drones:
        assert not _unknown_commands(b, n)
        assert b[n].go_tos > 0 and not rec.refused


# -- the drone's clock -------------------------------------------------------------------
class _Clock:
    t = 0.0

    def monotonic(self):
        return self.t


@pytest.mark.parametrize("rate", [0.9, 1.0, 1.07])
def test_telemetry_fits_the_drones_clock_rate(rate):
    """Stamps of a clock at ``rate``, arriving 4 ms + an exponential delay late: the fit finds
    the rate within 0.1 % and times the latest sample within 10 ms of when it was measured.
    Bugs: the offset alone (a 0.9 clock's samples seem 1 s old after 10 s), the slope's sign."""
    c = _Clock()
    tel = Telemetry(["x"], c)
    rng = np.random.default_rng(1)
    for k in range(3000):                                  # 30 s at 100 Hz
        measured = k * 0.01
        c.t = measured + 0.004 + rng.exponential(0.01)
        tel.on_data(int(measured * rate * 1000 + 5000), {"x": 1.0}, None)
        if k > 600:
            assert abs(tel.t_latest - measured) < 0.012
    assert tel.rate == pytest.approx(rate, rel=1e-3)
    assert tel.to_host(20.0 * rate + 5.0, 0.0) == pytest.approx(20.0, abs=0.012)


def test_a_drone_whose_clock_runs_at_0_9_flies_and_is_named_once(plan4, fleet4):
    slow = fleet4.names[2]
    b, fl, lines = _fly(plan4, fleet4, {slow: Faults(clock_rate=0.9)})
    assert fl.ok, (fl.faults, lines)
    assert list(fl.clock_rates) == [slow] and fl.clock_rates[slow] == pytest.approx(0.9, abs=0.005)
    named = [m for m in lines if "clock runs at" in m]
    assert len(named) == 1 and slow in named[0] and "slow" in named[0]


def test_an_off_clock_is_named_once_however_often_it_is_looked_at():
    from types import SimpleNamespace

    from drake_mfc.flight.lab.phases import FlightLog, note_clocks

    fast, right = SimpleNamespace(rate=1.02), SimpleNamespace(rate=1.004)
    said: list[str] = []
    f = SimpleNamespace(names=["a", "b"], fl=FlightLog(), log=said.append,
                        links={"a": SimpleNamespace(telemetry={"pose": fast}),
                               "b": SimpleNamespace(telemetry={"pose": right})})
    for _ in range(3):
        note_clocks(f)
    assert f.fl.clock_rates == {"a": 1.02} and len(said) == 1 and "2.0 % fast" in said[0]
