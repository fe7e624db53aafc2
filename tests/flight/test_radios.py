"""Several radios (issue 33, 3 and 4): 30 drones on 3 Crazyradios flown end to end on
the twin: one take-off and one start broadcast a radio, all radios together; a
dead drone on one radio, or a whole radio gone silent, lands everyone on every radio."""
from pathlib import Path

import numpy as np
import pytest

from drake_mfc.errors import UploadError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import read_plan, write_plan
from drake_mfc.flight.lab.fly import fly
from drake_mfc.flight.lab.radio import broadcast_groups, broadcast_together, hl_start_trajectory, radio_of
from drake_mfc.flight.lab.upload import upload
from drake_mfc.flight.planning.layout import fleet_document, layout
from drake_mfc.flight.planning.plan import make_plan
from drake_mfc.flight.twin.backend import SimClock, TwinBackend
from drake_mfc.flight.twin.emulator import Faults
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
ARENA = Arena.load(ROOT / "flight/arena.yaml")
FAST = ARENA.merged({"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}, "closed_loop": {"enabled": False}})
FLEET30 = Fleet.from_dict(fleet_document(layout(30, ARENA, radios=3)), "30 drones on 3 radios")
RADIOS = {}
for _n in FLEET30.names:
    RADIOS.setdefault(radio_of(FLEET30.robot(_n).uri), []).append(_n)


@pytest.fixture(scope="module")
def plan30(tmp_path_factory):
    """4 epochs (2 s) for the 30 drones."""
    p = tmp_path_factory.mktemp("radios") / "p30.mcap"
    write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), FAST, FLEET30, epochs=4), p)
    return read_plan(p)


class CountingTwin(TwinBackend):
    """The twin, counting the broadcasts it opens (one per radio and command)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.opened: list[str] = []

    def broadcaster(self, uri, repeats, delay_ms):
        self.opened.append(uri)
        return super().broadcaster(uri, repeats, delay_ms)


def test_the_fleet_has_three_radios_of_ten():
    assert sorted(len(v) for v in RADIOS.values()) == [10, 10, 10]
    assert broadcast_groups(FLEET30, FLEET30.names) == RADIOS
    # one link that is not a Crazyradio's: no broadcast reaches it, so none is sent at all
    mixed = fleet_document(layout(3, ARENA, radios=1))
    mixed["robots"]["cf02"]["uri"] = "udp://127.0.0.1:19851"
    mixed = Fleet.from_dict(mixed, "mixed")
    assert broadcast_groups(mixed, mixed.names) is None


def test_broadcasts_go_out_on_every_radio_together():
    """Copy k on each radio in turn, then the next after the delay: the last copy
    leaves (repeats - 1) x delay after the first, however many radios."""
    sent = []

    class Rec:
        def __init__(self, k):
            self.k = k

        def send_copy(self, payload):
            sent.append((clock.monotonic(), self.k, payload))

    clock = SimClock()
    t0, t1 = broadcast_together([Rec(0), Rec(1), Rec(2)], hl_start_trajectory(1, 0x80), 15, 1.0, clock)
    assert len(sent) == 45 and t1 - t0 == pytest.approx(0.014)
    assert [k for _, k, _ in sent[:6]] == [0, 1, 2, 0, 1, 2]
    assert {t for t, _, _ in sent[:3]} == {t0} and {p for _, _, p in sent} == {hl_start_trajectory(1, 0x80)}


@pytest.mark.long(40)
def test_thirty_drones_on_three_radios_take_off_and_start_with_one_broadcast_a_radio(plan30):
    b = CountingTwin(FLEET30)
    rep, links = upload(plan30, FLEET30, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    fl = fly(plan30, links, FLEET30, FAST, backend=b, log=lambda m: None)
    assert fl.ok and fl.landed
    # take-off and start: each radio opened twice, once a command; every drone heard its radio's copies
    assert len(b.opened) == 6 and sorted(radio_of(u) for u in b.opened) == sorted(list(RADIOS) * 2)
    assert "on each of 3 radios at once" in fl.start_method
    assert fl.start_spread <= (FLEET30.broadcasts.num_repeats - 1) * FLEET30.broadcasts.delay_between_repeats_ms / 1e3 \
        + 1e-9
    starts = []
    for n in FLEET30.names:
        ev = [e for e in b[n].events if e.kind == "start_trajectory"]
        assert len(ev) == FLEET30.broadcasts.num_repeats, n      # every copy of its radio's broadcast
        starts.append(ev[-1].t)
        assert [e.data.get("group_mask") for e in b[n].events if e.kind == "takeoff"][-1] == 0x80
        assert not b[n].flying and b[n].true_pos[2] < 0.05, n
    assert max(starts) - min(starts) < 0.010                    # the last copies: the same moment on every radio


@pytest.mark.long(40)
@pytest.mark.parametrize("dead", ["one drone", "a radio"])
def test_a_dead_drone_or_a_silent_radio_lands_everyone_on_every_radio(plan30, dead):
    radio = list(RADIOS.values())[1]
    victims = [radio[3]] if dead == "one drone" else radio
    b = TwinBackend(FLEET30, {n: Faults(link_lost_after=0.5) for n in victims})
    rep, links = upload(plan30, FLEET30, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    with pytest.raises(UploadError) as e:
        fly(plan30, links, FLEET30, FAST, backend=b, log=lambda m: None)
    assert set(e.value.failures) == set(victims)
    assert all("lost the link" in v for v in e.value.failures.values())
    assert e.value.flight.landed
    for n in FLEET30.names:
        if n in victims:
            continue                                           # silent: they hear nothing more
        kinds = b[n].kinds()
        assert "land" in kinds and "stop" in kinds, n
        assert not b[n].flying and b[n].true_pos[2] < 0.05, n
    aborted = [e.value.flight.aborted_at[n] for n in FLEET30.names if n not in victims]
    assert np.allclose(aborted, aborted[0])                     # one decision lands them all


def test_telemetry_fits_each_radios_budget():
    """flight.log_rate (20 Hz) until the drones of a radio would take more than half
    its 1,000 round trips a second, then that half split evenly, never below 10 Hz."""
    from drake_mfc.flight.lab.radio import telemetry_rate

    assert set(telemetry_rate(FLEET30, FLEET30.names, 20.0).values()) == {20.0}         # 10 a radio
    dense = Fleet.from_dict(fleet_document(layout(80, ARENA.merged({"bounds": {"low": [-5, -5, 0], "high": [5, 5, 2]},
                                                                     "metres_per_unit": 2.0}),
                                                  radios=2, per_radio=40)), "80 on 2")
    rates = telemetry_rate(dense, dense.names, 20.0)
    assert set(rates.values()) == {12.5}                                                   # 500 / 40
    assert set(telemetry_rate(dense, dense.names, 10.0).values()) == {10.0}
    one = Fleet.from_dict(fleet_document(layout(50, ARENA.merged({"bounds": {"low": [-5, -5, 0], "high": [5, 5, 2]},
                                                                   "metres_per_unit": 2.0}),
                                                radios=1, per_radio=50)), "50 on 1")
    assert set(telemetry_rate(one, one.names, 100.0).values()) == {10.0}


def test_the_upload_logs_each_drone_at_its_radios_rate(plan30):
    """What the upload asks for is what the budget says: the twin's log blocks run
    at 50 ms (20 Hz) for 10 drones a radio; and a link timeout shorter than two
    periods of the slowest budgeted stream is refused before anything is sent."""
    from drake_mfc.errors import ConfigError

    b = TwinBackend(FLEET30)
    rep, _ = upload(plan30, FLEET30, arena=FAST, preflight=False, progress=False, backend=b)
    assert rep.ok, rep.failures
    periods = {round(lb["period"], 4) for n in FLEET30.names for lb in b[n]._logs.values() if lb["running"]}
    assert periods == {0.05}
    one = Fleet.from_dict(fleet_document(layout(30, ARENA, radios=1, per_radio=30)), "30 on one radio")
    short = FAST.merged({"flight": {"link_timeout": 0.11}})               # two periods at 20 Hz: accepted
    with pytest.raises(ConfigError, match=r"link_timeout.*16\.6667 Hz"):     # 500 / 30 a second each
        upload(plan30, one, arena=short, preflight=False, progress=False, backend=TwinBackend(one))
