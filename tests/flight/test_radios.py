"""Several radios (issue 33, 3 and 4): 30 drones on 3 Crazyradios flown end to end on
the twin: one take-off and one start broadcast a radio, all radios together; a
dead drone on one radio, or a whole radio gone silent, lands everyone on every radio."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from drake_mfc.core.errors import UploadError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import read_plan, write_plan
from drake_mfc.flight.lab.phases import fly_plan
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

    class Slow(Rec):                            # a send that takes 1 ms: each copy's spread over the radios
        def send_copy(self, payload):
            super().send_copy(payload)
            clock.sleep(0.001)

    rounds = []
    broadcast_together([Slow(0), Rec(1)], hl_start_trajectory(1, 0x80), 4, 1.0, clock, rounds)
    assert len(rounds) == 4 and all(b - a == pytest.approx(0.001) for a, b in rounds)     # within TIGHT_ROUND_S

    # a last copy wider than TIGHT_ROUND_S over the radios (the sender preempted between two sends) is
    # followed by another round, as many as it takes up to TIGHTEN_EXTRA: the drones act on the last copy
    from drake_mfc.flight.lab.radio import TIGHT_ROUND_S, TIGHTEN_EXTRA

    late = {4, 5}                                 # rounds (0-based) whose sends stall: the last planned and the next

    class Stalls(Rec):
        def send_copy(self, payload):
            super().send_copy(payload)
            if self.k == 0 and len(rounds) in late:
                clock.sleep(2 * TIGHT_ROUND_S)

    rounds = []
    t0, t1 = broadcast_together([Stalls(0), Stalls(1)], hl_start_trajectory(1, 0x80), 5, 1.0, clock, rounds)
    assert len(rounds) == 7 and rounds[-1][1] - rounds[-1][0] <= TIGHT_ROUND_S
    assert rounds[-1][0] - rounds[-2][0] >= 0.001                       # still the fleet's delay apart
    rounds = []                                   # every round wide: TIGHTEN_EXTRA more, then it stops
    broadcast_together([Slow(0), Slow(1), Slow(2)], hl_start_trajectory(1, 0x80), 4, 1.0, clock, rounds)
    assert len(rounds) == 4 + TIGHTEN_EXTRA
    rounds = []                                   # one radio: nothing to close, however slow its send
    late = set(range(10))
    broadcast_together([Stalls(0)], hl_start_trajectory(1, 0x80), 4, 1.0, clock, rounds)
    assert len(rounds) == 4 and rounds[-1][1] - rounds[-1][0] > TIGHT_ROUND_S


@pytest.mark.long(40)
def test_thirty_drones_on_three_radios_take_off_and_start_with_one_broadcast_a_radio(plan30):
    b = CountingTwin(FLEET30)
    rep, links = upload(plan30, FLEET30, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    assert rep.ok, rep.failures
    said = []
    fl = fly_plan(plan30, links, FLEET30, FAST, backend=b, log=said.append)
    assert fl.ok and fl.landed
    # a person reads it: every 5 s a line a radio, not one a drone
    status = [m for m in said if "up, worst tracking" in m]
    assert status and len(status) % 3 == 0
    assert {m.split(":")[0].split()[-1] for m in status} == {"/".join(k[1:]) for k in RADIOS}
    flying = [m for m in status if m.lstrip().startswith("trajectory")]
    assert flying and all("10/10 up" in m for m in flying)
    worst = [float(m.split("worst tracking ")[1].split(" m")[0]) for m in flying]
    assert max(worst) < FAST.flight.tracking_tolerance and min(worst) > 0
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
        fly_plan(plan30, links, FLEET30, FAST, backend=b, log=lambda m: None)
    assert set(e.value.failures) == set(victims)
    assert all("lost the link" in v for v in e.value.failures.values())
    fl = e.value.flight
    assert fl.told_to_land and fl.landed == "unknown"
    assert fl.landed_state == {n: "unknown" if n in victims else True for n in FLEET30.names}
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
    from drake_mfc.core.errors import ConfigError

    b = TwinBackend(FLEET30)
    rep, _ = upload(plan30, FLEET30, arena=FAST, preflight=False, progress=False, backend=b)
    assert rep.ok, rep.failures
    periods = {round(lb["period"], 4) for n in FLEET30.names for lb in b[n]._logs.values() if lb["running"]}
    assert periods == {0.05}
    one = Fleet.from_dict(fleet_document(layout(30, ARENA, radios=1, per_radio=30)), "30 on one radio")
    short = FAST.merged({"flight": {"link_timeout": 0.11}})               # two periods at 20 Hz: accepted
    with pytest.raises(ConfigError, match=r"link_timeout.*16\.6667 Hz"):     # 500 / 30 a second each
        upload(plan30, one, arena=short, preflight=False, progress=False, backend=TwinBackend(one))


# -- motion capture at this scale: the firmware's packed poses, a radio's broadcast --------------------------
def test_quatcompress_is_the_firmwares():
    from drake_mfc.flight.lab.radio import quatcompress, quatdecompress

    assert quatcompress((0.0, 0.0, 0.0, 1.0)) == 3 << 30                  # w largest, the others zero
    # -q is q: the largest made positive, which flips every other sign bit (zeros too, as the C does)
    assert quatcompress((0.0, 0.0, 0.0, -1.0)) == (3 << 30) | (1 << 29) | (1 << 19) | (1 << 9)
    assert quatcompress((1.0, 0.0, 0.0, 0.0)) == 0
    # x largest; y = -0.5 -> sign bit and 9-bit magnitude round(511 * 0.5 / 0.7071) = 361
    c = quatcompress((0.8660254, -0.5, 0.0, 0.0))
    assert c >> 30 == 0 and (c >> 20) & 0x3FF == (1 << 9) | 361 and c & 0xFFFFF == 0
    rng = np.random.default_rng(2)
    for q in rng.normal(size=(200, 4)):
        q /= np.linalg.norm(q)
        back = np.array(quatdecompress(quatcompress(q)))
        assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 0.002


def test_poses_pack_two_a_packet_with_each_drones_id():
    from drake_mfc.flight.lab.radio import pack_poses, quatcompress, radio_id

    assert radio_id("radio://0/80/2M/E7E7E7E70A") == 10 and radio_id("radio://0/80/2M") == 0xE7
    assert radio_id("udp://127.0.0.1:513") == 1 and radio_id("usb://0") is None
    items = [(1, (0.5, -1.25, 0.0015), (0, 0, 0, 1)), (2, (40.0, 0, 0), (0, 0, 0, 1)), (3, (0, 0, 1), (1, 0, 0, 0))]
    out = pack_poses(items)
    assert [len(p) for p in out] == [23, 12] and all(p[0] == 9 and len(p) <= 30 for p in out)
    import struct as st
    assert st.unpack("<BhhhI", out[0][1:12]) == (1, 500, -1250, 2, quatcompress((0, 0, 0, 1)))
    assert st.unpack("<BhhhI", out[0][12:23])[1] == 32767                # clamped to int16 millimetres
    assert st.unpack("<BhhhI", out[1][1:12])[0] == 3


def test_positions_pack_four_a_packet_on_their_own_channel_with_no_type_byte():
    import struct as st

    from drake_mfc.flight.lab.radio import LOC_POSITION_PACKED, pack_positions

    # crtp_localization_service.c: EXT_POSITION_PACKED = channel 2, extPositionPackedItem
    # {uint8 id; int16 x, y, z mm}, up to 4 a packet, read from data[0] (no type byte)
    assert LOC_POSITION_PACKED == 2
    items = [(i, (0.001 * i, -0.5, 1.25)) for i in range(1, 6)]
    out = pack_positions(items)
    assert [len(p) for p in out] == [28, 7]
    assert [st.unpack("<Bhhh", out[0][k:k + 7]) for k in range(0, 28, 7)] == \
        [(i, i, -500, 1250) for i in range(1, 5)]
    assert st.unpack("<Bhhh", out[1]) == (5, 5, -500, 1250)
    assert st.unpack("<Bhhh", pack_positions([(7, (-40.0, 0, 0))])[0])[1] == -32768   # clamped to int16 mm


def test_the_forwarder_packs_a_radios_drones_and_sends_the_others_one_by_one():
    from drake_mfc.flight.lab.setup import MocapForwarder

    class Bc:
        def __init__(self):
            self.sent = []

        def send_copy(self, payload, port=8, channel=0):
            self.sent.append((port, channel, payload))

        def close(self):
            pass

    class Ln:
        def __init__(self):
            import threading
            self.lost, self.poses = threading.Event(), []

        def send_extpose(self, p, q):
            self.poses.append((p, q))

        def send_extpos(self, p):
            self.poses.append((p, None))

    import threading
    fwd = object.__new__(MocapForwarder)                      # no motion-capture child process: frames by hand
    fwd._lock, fwd.links, fwd.radios, fwd.sent, fwd.packets = threading.Lock(), {}, {}, 0, 0
    bc0, bc1 = Bc(), Bc()
    links = {n: Ln() for n in ("a", "b", "c", "d", "e", "u")}
    for n, ln in links.items():
        fwd.attach(n, ln)
    fwd.use_broadcasts({"r0": (bc0, {"a": 1, "b": 2, "c": 3}), "r1": (bc1, {"d": 4, "e": 5})})
    links["e"].lost.set()
    frame = {n: ((0.1, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0)) for n in links}
    fwd.send_frame(frame)
    assert [(p, c) for p, c, _ in bc0.sent] == [(6, 1), (6, 1)] and [len(x) for _, _, x in bc0.sent] == [23, 12]
    assert len(bc1.sent) == 1 and len(bc1.sent[0][2]) == 12              # e lost: d alone
    assert links["u"].poses == [frame["u"]] and all(not links[n].poses for n in "abcde")
    assert fwd.sent == 5 and fwd.packets == 4

    # bodies tracked without an orientation (the tracker's NaN quaternion): positions alone,
    # packed four a packet on the position channel, or one extpos a link
    nan = (float("nan"),) * 4
    bc0.sent, bc1.sent, links["u"].poses = [], [], []
    fwd.send_frame({**frame, "a": ((0.1, 0.2, 0.3), nan), "b": ((1.0, 2.0, 0.5), nan), "u": ((0.4, 0.5, 0.6), nan)})
    assert [(p, c, len(x)) for p, c, x in bc0.sent] == [(6, 1, 12), (6, 2, 14)]     # c's pose; a and b packed
    import struct as st
    assert st.unpack("<Bhhh", bc0.sent[1][2][7:]) == (2, 1000, 2000, 500)
    assert links["u"].poses == [((0.4, 0.5, 0.6), None)]


def test_a_radio_whose_tracked_drones_share_a_packed_id_keeps_one_pose_packet_a_link():
    """Packed motion capture goes to the drone whose address ends in the item's id:
    a radio with two tracked drones ending alike is not packed (each would take the
    other's pose), and both are warned; the other radios are."""
    from drake_mfc.flight.lab.radio import radio_id, shared_radio_ids
    from drake_mfc.flight.lab.upload import pack_mocap

    assert radio_id("udp://127.0.0.2:20010") == 20010 & 0xFF              # an emulated drone: its port's low byte
    doc = fleet_document(layout(6, ARENA, radios=2))
    names = list(doc["robots"])
    doc["robots"][names[1]]["uri"] = doc["robots"][names[1]]["uri"][:-4] + "FF" + doc["robots"][names[0]]["uri"][-2:]
    doc["robot_types"] = {"cf21": {"motion_capture": {"enabled": True, "marker": "default"}}}
    fleet = Fleet.from_dict(doc, "clash")
    assert fleet.uses_mocap(names[0])
    (key, clashes), = shared_radio_ids(fleet, names).items()
    assert clashes == [(radio_id(fleet.robot(names[0]).uri), names[:2])]

    class Mocap:
        def use_broadcasts(self, radios):
            self.radios = radios

    class Backend:
        udp_broadcasts = False

        def broadcaster(self, uri, repeats, delay_ms):
            return uri

    mocap = Mocap()
    warnings = pack_mocap(mocap, fleet, names, Backend())
    (other, (_, ids)), = mocap.radios.items()
    assert other != key and sorted(ids) == names[3:]
    assert sorted(warnings) == names[:2]
    assert "packed motion-capture id" in warnings[names[0]] and names[1] in warnings[names[0]]


def test_an_emulated_drone_takes_only_its_own_item_of_a_packed_pose():
    from drake_mfc.flight.lab.radio import pack_poses
    from drake_mfc.flight.twin.emulator import EmulatedCrazyflie

    drones = [EmulatedCrazyflie(f"d{i}", None, clock=SimClock(), radio_id=i, positioning="extpos") for i in (1, 2, 3)]
    for payload in pack_poses([(1, (1.0, 2.0, 0.0), (0, 0, 0, 1)), (3, (-1.0, 0.5, 0.25), (0, 0, 0, 1))]):
        for d in drones:
            d._handle((6 << 4) | 0x0C | 1, payload)
    assert [d.extpos_received for d in drones] == [1, 0, 1]
    np.testing.assert_allclose(drones[0]._extpos[1], [1.0, 2.0, 0.0])
    np.testing.assert_allclose(drones[2]._extpos[1], [-1.0, 0.5, 0.25])
    assert "extpose_packed" in drones[0].kinds()


def test_an_emulated_drone_takes_only_its_own_item_of_packed_positions():
    from drake_mfc.flight.lab.radio import pack_positions
    from drake_mfc.flight.twin.emulator import EmulatedCrazyflie

    drones = [EmulatedCrazyflie(f"d{i}", None, clock=SimClock(), radio_id=i, positioning="extpos")
              for i in (1, 2, 3, 4, 5, 6)]
    items = [(i, (0.5 * i, -1.0, 0.25)) for i in (1, 3, 4, 5, 6)]      # 2 not in the frame
    for payload in pack_positions(items):
        for d in drones:
            d._handle((6 << 4) | 0x0C | 2, payload)
    assert [d.extpos_received for d in drones] == [1, 0, 1, 1, 1, 1]
    np.testing.assert_allclose(drones[3]._extpos[1], [2.0, -1.0, 0.25])    # the fourth item of the first packet
    np.testing.assert_allclose(drones[5]._extpos[1], [3.0, -1.0, 0.25])    # the only item of the second
    assert "extpos_packed" in drones[0].kinds()


def test_status_lines_count_the_drones_up_and_name_the_worst_per_radio():
    from types import SimpleNamespace

    from drake_mfc.flight.lab.phases import status_lines

    names = FLEET30.names[:4] + FLEET30.names[10:12]                     # 4 on the first radio, 2 on the second
    z = {n: 1.0 for n in names}
    z[names[1]] = 0.05                                                   # still on the floor
    off = {n: 0.0 for n in names}
    off[names[2]] = 0.12

    class Tel:
        def __init__(self, n):
            self.n, self.t_latest, self.history = n, 0.0, []

        def get(self):
            return {"stateEstimate.x": off[self.n], "stateEstimate.y": 0.0, "stateEstimate.z": z[self.n],
                    "pm.vbat": 3.9 if self.n != names[3] else 3.6}

        def timed_history(self, since=0):
            return self.history[since:]

    f = SimpleNamespace(names=names, fleet=FLEET30, rehearse=False, arena=FAST, status_from={},
                        links={n: SimpleNamespace(telemetry={"pose": Tel(n)}) for n in names},
                        expected=lambda n, phase, t: (np.array([0.0, 0.0, z[n]]), False),
                        expected_many=lambda n, phase, ts: (np.tile([0.0, 0.0, z[n]], (len(ts), 1)), False))
    lines = status_lines(f, "trajectory")
    assert len(lines) == 2
    assert "0/80/2M: 3/4 up, worst tracking 0.120 m (cf03), lowest battery 3.60 V (cf04)" in lines[0]
    assert "1/90/2M: 2/2 up, worst tracking 0.000 m" in lines[1]
    # the worst of every sample since the last line, not only the latest: a spike between two lines shows
    tel = f.links[names[0]].telemetry["pose"]
    spike = {"stateEstimate.x": 0.2, "stateEstimate.y": 0.0, "stateEstimate.z": 1.0, "pm.vbat": 3.9}
    tel.history = [(0.1, tel.get()), (0.2, spike), (0.3, tel.get())]
    assert "worst tracking 0.200 m (cf01)" in status_lines(f, "trajectory")[0]
    assert "worst tracking 0.120 m (cf03)" in status_lines(f, "trajectory")[0]     # that window is read
    f.rehearse = True
    assert "worst tracking" not in status_lines(f, "trajectory")[0]      # on the floor: no tracking


# -- the emulator is a lab: one loopback host a radio, its broadcasts over UDP ------------------------------
def test_an_emulated_radio_broadcasts_to_its_drones_only_and_answers_nothing():
    """A copy to the radio's broadcast address reaches its drones only, is answered
    by none, and every drone acts on it at the moment it went on air, however late
    the emulator's own thread for that drone got to it (its lag is recorded)."""
    import socket
    import time

    from conftest import free_udp_block

    from drake_mfc.flight.lab.link import UdpBroadcaster
    from drake_mfc.flight.twin.emulator import EmulatedFleet

    base = free_udp_block(4)
    robots = [("a", f"udp://127.0.0.1:{base}"), ("b", f"udp://127.0.0.1:{base + 1}"),
              ("c", f"udp://127.0.0.2:{base + 2}"), ("d", f"udp://127.0.0.2:{base + 3}")]
    with EmulatedFleet(robots, rate=1000.0) as emu:
        assert sorted(emu.radios) == ["127.0.0.1", "127.0.0.2"] and emu["c"].radio is emu["d"].radio
        assert emu["a"].radio is not emu["c"].radio
        bc = UdpBroadcaster(f"udp://127.0.0.2:{base + 2}", 3, 0.0)
        assert bc.addr == ("127.0.0.2", base + 1)                  # the port below the radio's lowest
        with emu["d"]._lock:                    # d's emulator thread gets to the copies 0.2 s late
            for _ in range(3):
                bc.send_copy(hl_start_trajectory(1, 0x80))
            time.sleep(0.2)
        # a reply would come back to the sender: there must be none
        bc._sock.settimeout(0.3)
        with pytest.raises(socket.timeout):
            bc._sock.recvfrom(64)
        bc.close()
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and not all(
                sum(e.kind == "start_trajectory_refused" or e.kind == "start_trajectory" for e in emu[n].events)
                for n in "cd"):
            time.sleep(0.02)
        got = {n: [e.kind for e in emu[n].events if e.kind.startswith("start_trajectory")] for n in "abcd"}
        assert got["a"] == got["b"] == []                          # another radio's broadcast
        assert len(got["c"]) == 3 and len(got["d"]) == 3           # every copy, its radio's drones
        assert [b.received for b in emu.broadcasts if b.host == "127.0.0.2"] == [3]
        # both drones act on each copy when it went on air, not when the emulator got to it
        on_air = {n: [emu[n]._t0 + e.t for e in emu[n].events if e.kind.startswith("start_trajectory")] for n in "cd"}
        assert np.allclose(on_air["c"], on_air["d"], atol=2e-3), on_air
        assert emu["d"].broadcast_lag > 0.15 and emu["c"].broadcast_lag < 0.15


@pytest.mark.long(40)
def test_upload_emulate_flies_a_fleet_on_two_emulated_radios_with_a_broadcast_each(tmp_path, capsys):
    """docs/flight.md's 100-drone flight, at six on two radios: `drake-mfc fleet`
    lays it out, `plan` plans it, `upload --emulate --start` takes the radios from
    the fleet file and starts every drone with one broadcast a radio."""
    from conftest import free_udp_block

    from drake_mfc.cli import main

    arena = tmp_path / "arena.yaml"
    arena.write_text(yaml.safe_dump(FAST.to_dict()))
    fleet, plan = tmp_path / "fleet.yaml", tmp_path / "plan.mcap"
    assert main(["fleet", "6", "--radios", "2", "--emulated", "--port", str(free_udp_block(6)), "--out", str(fleet),
                 "--arena", str(arena)]) == 0
    assert main(["plan", "--fleet", str(fleet), "--arena", str(arena), "--epochs", "4", "--out", str(plan),
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["upload", str(plan), "--fleet", str(fleet), "--arena", str(arena), "--emulate", "--start",
                 "--toc-cache", str(tmp_path / "toc"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "2 emulated radio(s)" in out and "127.0.0.1 (3), 127.0.0.2 (3)" in out
    assert "take off: one broadcast on each radio" in out
    assert "started: one broadcast on each of 2 radios at once" in out and "flight done" in out


def test_links_close_all_at_once_and_one_by_one_on_a_stepped_clock():
    """Closing a cflib link waits out its receive thread's 1-s socket timeout, so
    a fleet's links close in parallel (each close starts before any has ended);
    a backend whose links are not concurrent closes them one after another."""
    import threading
    import time

    from drake_mfc.flight.lab.radio import close_links

    spans, lock = [], threading.Lock()

    class Slow:
        def close(self):
            t0 = time.monotonic()
            time.sleep(0.2)
            with lock:
                spans.append((t0, time.monotonic()))

    close_links([Slow() for _ in range(6)])
    assert len(spans) == 6
    assert max(s for s, _ in spans) < min(e for _, e in spans)          # all open at once
    spans.clear()
    close_links([Slow() for _ in range(3)], concurrent=False)
    spans.sort()
    assert all(spans[k][1] <= spans[k + 1][0] for k in range(2))         # one after another


@pytest.mark.long(5)
def test_radio_processes_stop_on_request_even_started_with_ctrl_c_ignored(tmp_path):
    """A lab run in the background of a non-interactive shell (nohup ... &) starts
    its emulated radios with SIGINT ignored, where Python installs no Ctrl-C
    handler: the radios must still stop when asked and write their records (they
    did not, and each took its 60-s bound before being killed, recordless)."""
    import signal
    import time

    from conftest import free_udp_block

    from drake_mfc.flight.twin.processes import RadioProcesses

    doc = fleet_document(layout(2, ARENA, radios=2, emulated=True, base_port=free_udp_block(3)))
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    fleet = Fleet.load(path)
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)           # what the children inherit
    try:
        radios = RadioProcesses(fleet, path, 1000.0).__enter__()
    finally:
        signal.signal(signal.SIGINT, old)
    t0 = time.monotonic()
    drones = radios.drones                                         # stops them, reads their records
    assert time.monotonic() - t0 < 20
    assert not radios.errors and sorted(drones) == sorted(fleet.names)


def test_an_emulated_radio_times_a_copy_by_its_arrival_not_by_when_its_thread_got_to_it():
    """The emulated radio reads when a broadcast copy reached it from the kernel
    (SO_TIMESTAMPNS): copies that waited in its socket while its thread was held
    (here: on the radio's lock for 0.2 s, as a loaded host holds it) still go on
    air a slot after they arrived, so the drones start when the lab sent them."""
    import time

    from conftest import free_udp_block

    from drake_mfc.flight.lab.link import UdpBroadcaster
    from drake_mfc.flight.twin.emulator import EmulatedFleet

    base = free_udp_block(2)
    robots = [("c", f"udp://127.0.0.2:{base}"), ("d", f"udp://127.0.0.2:{base + 1}")]
    with EmulatedFleet(robots, rate=1000.0) as emu:
        bc = UdpBroadcaster(robots[0][1], 3, 0.0)
        with emu.radios["127.0.0.2"]._lock:
            sent = time.monotonic()
            for _ in range(3):
                bc.send_copy(hl_start_trajectory(1, 0x80))
            time.sleep(0.2)
        bc.close()
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and not all(
                sum(e.kind.startswith("start_trajectory") for e in emu[n].events) == 3 for n in "cd"):
            time.sleep(0.02)
        for n in "cd":
            on_air = [emu[n]._t0 + e.t for e in emu[n].events if e.kind.startswith("start_trajectory")]
            assert len(on_air) == 3 and max(abs(t - sent) for t in on_air) < 0.02, (n, [t - sent for t in on_air])
