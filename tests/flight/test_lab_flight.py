"""Lab flight against the firmware's twin: fleet-file set-up, pre-flight checks,
arming, the start, the watched flight, faults, the flown log."""
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import free_udp_block

from drake_mfc.cli import main
from drake_mfc.core.errors import ConfigError, DrakeMfcError, UploadError
from drake_mfc.flight.config import Arena, Fleet, MocapSystem
from drake_mfc.flight.formats.planfile import read_plan, write_plan
from drake_mfc.flight.lab.phases import broadcast_radio
from drake_mfc.flight.lab.link import (
    Broadcaster,
    Link,
    default_connect_timeout,
    init_cflib,
    radio_of,
)
from drake_mfc.flight.lab.setup import FLIGHT_GROUP, MocapForwarder
from drake_mfc.flight.lab.upload import upload
from drake_mfc.flight.planning.plan import make_plan
from drake_mfc.flight.twin.emulator import (
    LOG_TOC_SIZE,
    PARAM_TOC_SIZE,
    EmulatedCrazyflie,
    EmulatedFleet,
    Faults,
)
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
FLIGHT = ROOT / "diagrams/moving_gaussian_flight.yaml"
#: short take-off and landing so that a flight test takes seconds
FAST = {"takeoff": {"height": 1.0, "duration": 1.0}, "landing": {"height": 0.0, "duration": 1.0}}


def spot(i):
    return [-1.0 + 0.5 * (i % 5), -0.25 + 0.5 * (i // 5), 0.0]


def write_fleet(tmp_path, base_port, n, *, types=None, all_=None, robot_extra=None, typ="cf21", mocap=None):
    robots = {f"cf{i + 1:02d}": {"enabled": True, "uri": f"udp://127.0.0.1:{base_port + i}",
                                 "initial_position": spot(i), "type": typ} for i in range(n)}
    for k, v in (robot_extra or {}).items():
        robots[k].update(v)
    d = {"robots": robots, "robot_types": types or {
        "cf21": {"motion_capture": {"enabled": False}, "big_quad": False,
                 "battery": {"voltage_warning": 3.8, "voltage_critical": 3.7}},
        "cf21_mocap": {"motion_capture": {"enabled": True, "marker": "m", "dynamics": "default"},
                       "battery": {"voltage_warning": 3.8, "voltage_critical": 3.7}}}}
    if all_ is not None:
        d["all"] = all_
    if mocap is not None:
        d["motion_capture"] = mocap
    f = tmp_path / f"fleet{base_port}.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    return f


@pytest.fixture(scope="module")
def arena_file(tmp_path_factory):
    a = Arena.load(ROOT / "flight/arena.yaml").to_dict()
    a.update(FAST)
    # a 1-s landing from 1 m needs more thrust than a Crazyflie has (the closed-loop check says so); these
    # tests are about the upload and the flight protocol, not the plan's realism (tests/flight/test_plan_realism.py)
    a["closed_loop"]["enabled"] = False
    f = tmp_path_factory.mktemp("arena") / "arena.yaml"
    f.write_text(yaml.safe_dump(a))
    return f


@pytest.fixture(scope="module")
def plans(tmp_path_factory, arena_file):
    """4-epoch plans (2 s, 2 pieces) for fleets of n drones on the grid ``spot``."""
    folder, made = tmp_path_factory.mktemp("labplans"), {}

    def get(n: int) -> Path:
        if n not in made:
            fleet = Fleet.load(write_fleet(folder, 28000, n))
            made[n] = folder / f"p{n}.mcap"
            write_plan(make_plan(Scenario.load(FLIGHT), Arena.load(arena_file), fleet, epochs=4), made[n])
        return made[n]
    return get


@pytest.fixture(scope="module")
def toc(tmp_path_factory):
    return tmp_path_factory.mktemp("toc")


def run_upload(plan, fleet_file, toc, arena_file, *extra):
    return main(["upload", str(plan), "--fleet", str(fleet_file), "--toc-cache", str(toc), "--arena",
                 str(arena_file), "--quiet", *extra])


# -- the emulator is the firmware's twin ------------------------------------------
@pytest.mark.long
def test_emulator_serves_tables_of_contents_of_the_firmwares_size(toc):
    d = EmulatedCrazyflie("x", free_udp_block(1)).start()
    try:
        init_cflib()
        link = Link(d.uri, toc, 30)
        try:
            assert len(link.cf.param.toc.toc) and sum(len(g) for g in link.cf.param.toc.toc.values()) == PARAM_TOC_SIZE
            assert sum(len(g) for g in link.cf.log.toc.toc.values()) == LOG_TOC_SIZE
            assert link.param_type("stabilizer.estimator") == "uint8_t"
            assert link.param_type("locSrv.extPosStdDev") == "float"
            assert link.cf.param.toc.get_element_by_complete_name("kalman.quadIsFlying").access == 1   # read-only
            assert link.cf.log.toc.get_element_by_complete_name("supervisor.info").ctype == "uint16_t"
            assert link.cf.platform.get_protocol_version() == 12
            # the high-level commander refuses flight while not armed, and says so in its reply
            link.cf.high_level_commander.takeoff(1.0, 1.0)
            t_end = time.monotonic() + 3
            while not link.hl_errors and time.monotonic() < t_end:
                time.sleep(0.02)
            assert link.hl_errors and "EBUSY" in link.hl_errors[0] and "takeoff" in link.hl_errors[0]
            assert "takeoff" not in d.kinds() and "takeoff_refused" in d.kinds()
            # a reset estimator settles from on-board positioning and the flag clears itself
            link.set_param("kalman.resetEstimation", 1, 5)
            assert d.params["kalman.resetEstimation"] == 0 and d.variance.max() > 0.5
        finally:
            link.close()
    finally:
        d.close()


@pytest.mark.long(3)
def test_a_link_sends_no_latency_pings(toc):
    """cflib pings every link ten times a second from a thread of its own (its
    latency statistics); the lab's links turn that off: no echo request reaches
    the drone and no ping thread runs (100 links' pings took 44% of a core)."""
    d = EmulatedCrazyflie("x", free_udp_block(1)).start()
    try:
        init_cflib()
        link = Link(d.uri, toc, 30)
        try:
            time.sleep(0.5)
            assert d.echoes == 0
            assert not [t for t in threading.enumerate() if t.name == "ping_thread" and t.is_alive()]
        finally:
            link.close()
    finally:
        d.close()


@pytest.mark.long(5)
def test_closing_a_link_in_the_middle_of_an_upload_returns(plans, toc):
    """cflib's memory module sends a write's next chunk from the link's incoming
    thread under its write lock; a send on a socket closed under it raises into
    the link-error callback, which waits on the same lock, and the close waited
    with it, forever (seen under load at 100 drones: a retry closing a link
    mid-upload). Here a write's reply is held at the link's incoming thread
    (for at most 1.5 s, as a loaded interpreter might) while the link closes,
    and the socket takes a while to be dropped after closing: the close returns
    and the writer gets its answer."""
    from cflib.crtp.crtpstack import CRTPPort

    pf = read_plan(plans(1))
    poly = pf.polys[pf.names[0]]
    d = EmulatedCrazyflie("x", free_udp_block(1)).start()
    try:
        init_cflib()
        link = Link(d.uri, toc, 30)

        class ClosingSlowly:
            """The driver's socket: a send after its close raises (EBADF) until cflib's
            driver drops it (the window between ``socket.close()`` and ``self.socket = None``,
            widened as a loaded interpreter may)."""

            def __init__(self, sock):
                self._sock, self.closed = sock, threading.Event()

            def send(self, data):
                if self.closed.is_set():
                    raise OSError(9, "Bad file descriptor")
                return self._sock.send(data)

            def close(self):
                self._sock.close()
                self.closed.set()
                time.sleep(1.0)

            def __getattr__(self, name):
                return getattr(self._sock, name)

        sock = link.cf.link.socket = ClosingSlowly(link.cf.link.socket)
        held, replies = threading.Event(), []

        def hold(pk):
            if pk.channel == 2:                                               # a write's reply
                replies.append(pk)
                if len(replies) == 10:                                        # the tenth chunk's
                    held.set()
                    sock.closed.wait(1.5)

        link.cf.add_port_callback(CRTPPort.MEM, hold)
        link.cf.incoming.cb.insert(0, link.cf.incoming.cb.pop())             # before the memory module's
        done = []

        def write():
            try:
                link.write_trajectory(poly.pack(), poly, "poly4d", 5.0)
                done.append("written")
            except Exception as e:
                done.append(type(e).__name__)

        writer = threading.Thread(target=write, daemon=True)
        writer.start()
        assert held.wait(5)
        closer = threading.Thread(target=link.close, daemon=True)
        closer.start()
        closer.join(10)
        assert not closer.is_alive(), "the close hung"
        writer.join(10)
        assert done, "the write never got an answer"
    finally:
        d.close()


def test_with_an_empty_cache_one_drone_downloads_the_tables_and_the_rest_read_the_cache(plans, tmp_path,
                                                                                         arena_file):
    """A shared table-of-contents cache: the first drone connects alone, so it
    alone downloads the two tables (cflib caches them by CRC); the other drones
    of the same firmware connect after it and read them from the cache."""
    ff = write_fleet(tmp_path, free_udp_block(4), 4)
    fleet = Fleet.load(ff)
    with EmulatedFleet.for_fleet(fleet) as emu:
        rep, _ = upload(read_plan(plans(4)), fleet, arena=Arena.load(arena_file), toc_cache=tmp_path / "cold",
                        progress=False)
        assert rep.ok, rep.failures
        served = {n: emu[n].toc_items for n in fleet.names}
        distinct = len(emu[fleet.names[0]].toc_served)
    first, *rest = fleet.names
    # every entry of both tables from the first drone (a request resent after a
    # timeout under load is served twice, so count distinct entries) ...
    assert distinct == PARAM_TOC_SIZE + LOG_TOC_SIZE, (distinct, served)
    assert served[first] >= distinct, served
    # ... and not one entry asked of any other drone
    assert all(served[n] == 0 for n in rest), served


@pytest.mark.long
def test_a_cold_connect_takes_the_radios_time_and_a_warm_cache_saves_it(tmp_path):
    """Three drones on one emulated radio at 1000 round trips/s: a connect bounded
    below the TOC download fails naming the connect; the fleet's default succeeds;
    with the TOC cache warm the connect is much faster."""
    ff = write_fleet(tmp_path, free_udp_block(3), 3)
    fleet = Fleet.load(ff)
    cache = tmp_path / "toc"
    init_cflib()
    with EmulatedFleet.for_fleet(fleet, rate=1000.0):
        t0 = time.monotonic()
        with pytest.raises(Exception, match="connecting"):
            Link(fleet.robots[0].uri, cache, 0.5)
        uris = [r.uri for r in fleet.robots]
        assert default_connect_timeout(uris) == 10 + 8 * 3
        times = []
        for _ in range(2):
            t0 = time.monotonic()
            links, errs = [], []

            def go(u):
                try:
                    links.append(Link(u, cache, default_connect_timeout(uris)))
                except Exception as e:
                    errs.append(e)
            ths = [threading.Thread(target=go, args=(u,)) for u in uris]
            [t.start() for t in ths]
            [t.join(60) for t in ths]
            times.append(time.monotonic() - t0)
            assert not errs and len(links) == 3
            for link in links:
                link.close()
        cold, warm = times
        assert cold > 3 * 1100 / 1000.0          # every TOC entry of three drones through one radio
        assert warm < 0.6 * cold, times


def test_radio_grouping_and_the_fleet_sized_connect_bound():
    assert radio_of("radio://0/80/2M/E7E7E7E701") == radio_of("radio://0/80/2M/E7E7E7E702")
    assert radio_of("radio://0/80/2M/E7E7E7E701") != radio_of("radio://1/80/2M/E7E7E7E702")
    assert radio_of("radio://0/80/2M/E7E7E7E701") != radio_of("radio://0/90/2M/E7E7E7E702")
    uris = [f"radio://0/80/2M/E7E7E7E7{i:02X}" for i in range(10)]
    assert default_connect_timeout(uris) == 90
    assert default_connect_timeout(uris[:5] + [f"radio://1/80/2M/E7E7E7E7{i:02X}" for i in range(5)]) == 50


# -- set-up from the fleet file -----------------------------------------------------
@pytest.mark.long
def test_fleet_params_apply_in_crazyswarm2_order_and_upload_is_byte_exact(plans, toc, tmp_path, arena_file):
    ff = write_fleet(tmp_path, free_udp_block(4), 4,
                     types={"cf21": {"battery": {"voltage_warning": 3.8, "voltage_critical": 3.7},
                                     "firmware_params": {"hlCommander": {"vtoff": 0.625}}}},
                     all_={"firmware_params": {"commander": {"enHighLevel": 1},
                                               "stabilizer": {"estimator": 2, "controller": 2},
                                               "hlCommander": {"vtoff": 0.5},
                                               "locSrv": {"extPosStdDev": "1e-3"}}},
                     robot_extra={"cf02": {"firmware_params": {"hlCommander": {"vtoff": 0.75}}}})
    fleet = Fleet.load(ff)
    pf = read_plan(plans(4))
    with EmulatedFleet.for_fleet(fleet, without_params=("commander.enHighLevel",)) as emu:
        rep, _ = upload(pf, fleet, arena=Arena.load(arena_file), toc_cache=toc, progress=False)
        assert rep.ok, rep.failures
        for n in fleet.names:
            d = emu[n]
            image = pf.polys[n].pack()
            assert bytes(d.memory[:len(image)]) == image
            assert d.trajectories[1] == {"offset": 0, "n_pieces": 2, "type": 0, "location": 1}
            sets = [(e.data["name"], e.data["value"]) for e in d.events if e.kind == "param_set"]
            vtoff = [v for k, v in sets if k == "hlCommander.vtoff"]
            assert vtoff == ([0.5, 0.625, 0.75] if n == "cf02" else [0.5, 0.625])          # all, type, robot
            assert d.params["hlCommander.vtoff"] == (0.75 if n == "cf02" else 0.625)
            assert [v for k, v in sets if k == "stabilizer.controller"] == [2]   # the plan's, from all
            assert d.params["stabilizer.controller"] == 2
            assert abs(d.params["locSrv.extPosStdDev"] - 1e-3) < 1e-9
            assert d.params["hlCommander.groupmask"] == FLIGHT_GROUP
            assert "takeoff" not in d.kinds()
            assert any("enHighLevel" in note and "deprecated" in note for note in rep.results[n].notes)
            # no value read that the flight did not ask for (stock: ~420): the controller and its gains
            assert d.param_reads == 1 + len(pf.controller["gains"])


@pytest.mark.long
def test_an_unknown_parameter_is_named_before_anything_is_written(plans, toc, tmp_path, arena_file, capsys):
    ff = write_fleet(tmp_path, free_udp_block(3), 3, all_={"firmware_params": {"kalman": {"noSuchThing": 1},
                                                                   "stabilizer": {"estimator": 2}}})
    fleet = Fleet.load(ff)
    with EmulatedFleet.for_fleet(fleet) as emu:
        assert run_upload(plans(3), ff, toc, arena_file, "--start") == 1
        for d in emu.drones.values():
            assert not {"param_set", "mem_write", "takeoff"} & set(d.kinds())
    err = capsys.readouterr().err
    assert "kalman.noSuchThing" in err and "no such parameter" in err and "cf01" in err and "cf03" in err


@pytest.mark.long
def test_bad_fleet_and_mocap_input_is_refused_before_anything_is_sent(plans, toc, tmp_path, arena_file, capsys):
    bad = write_fleet(tmp_path, free_udp_block(3), 3, types={"cf21": {"battery": {"voltage_warning": 3.8,
                                                                      "voltage_critical": "low"}}})
    with pytest.raises(ConfigError, match="voltage_critical"):
        Fleet.load(bad)
    assert run_upload(plans(3), bad, toc, arena_file) == 2
    inverted = write_fleet(tmp_path, free_udp_block(3), 3, types={"cf21": {"battery": {"voltage_warning": 3.6,
                                                                           "voltage_critical": 3.7}}})
    with pytest.raises(ConfigError, match="below voltage_warning"):
        Fleet.load(inverted)
    with pytest.raises(ConfigError, match="one of vicon"):
        MocapSystem.parse("kinect@1.2.3.4")
    mc = write_fleet(tmp_path, free_udp_block(3), 3, typ="cf21_mocap")
    with EmulatedFleet.for_fleet(Fleet.load(mc)) as emu:
        t0 = time.monotonic()
        rc = run_upload(plans(3), mc, toc, arena_file, "--start", "--mocap", "vicon@127.0.0.1")
        assert rc == 2 and time.monotonic() - t0 < 20
        assert all(d.received == 0 for d in emu.drones.values())
    assert "cannot be reached" in capsys.readouterr().err


def test_a_plan_made_for_another_fleet_is_named_and_nothing_is_sent(plans, toc, tmp_path, arena_file, capsys):
    ten = write_fleet(tmp_path, free_udp_block(10), 10)
    with EmulatedFleet.for_fleet(Fleet.load(ten)) as emu:
        assert run_upload(plans(4), ten, toc, arena_file, "--start") == 2
        assert all(d.received == 0 for d in emu.drones.values())
    err = capsys.readouterr().err
    for n in ("cf05", "cf06", "cf07", "cf08", "cf09", "cf10"):
        assert n in err
    assert "has no trajectory" in err
    moved = write_fleet(tmp_path, free_udp_block(4), 4, robot_extra={"cf02": {"initial_position": spot(2)},
                                                        "cf03": {"initial_position": spot(1)}})
    with pytest.raises(UploadError) as e:
        upload(read_plan(plans(4)), Fleet.load(moved), arena=Arena.load(arena_file), toc_cache=toc)
    assert set(e.value.failures) == {"cf02", "cf03"} and "0.50 m from its initial_position" in e.value.failures["cf02"]


# -- pre-flight checks ----------------------------------------------------------------
@pytest.mark.long
def test_preflight_names_every_drone_and_nobody_takes_off(plans, toc, tmp_path, arena_file, capsys):
    ff = write_fleet(tmp_path, free_udp_block(5), 5)
    fleet = Fleet.load(ff)
    faults = {"cf02": Faults(standing_offset=(0.5, 0.0, 0.0)),       # on cf03's spot
              "cf03": Faults(battery=3.6), "cf04": Faults(no_positioning=True), "cf05": Faults(tumbled=True)}
    arena = Arena.from_dict({**Arena.load(arena_file).to_dict(), "preflight": {"settle_timeout": 4.0}})
    with EmulatedFleet.for_fleet(fleet, faults) as emu:
        rep, _ = upload(read_plan(plans(5)), fleet, arena=arena, preflight=True, toc_cache=toc, progress=False)
        for d in emu.drones.values():
            assert not {"takeoff", "arming_request"} & set(d.kinds())
    f = rep.failures
    assert set(f) == {"cf02", "cf03", "cf04", "cf05"}, f
    assert "0.50 m from its initial_position" in f["cf02"] and "cf03's spot" in f["cf02"]
    assert "3.60 V" in f["cf03"] and "voltage_critical 3.7" in f["cf03"]
    assert "did not settle" in f["cf04"]
    assert "tumbled" in f["cf05"]
    assert rep.results["cf01"].ok


@pytest.mark.long
def test_low_battery_warning_is_reported_but_flies(plans, toc, tmp_path, arena_file):
    ff = write_fleet(tmp_path, free_udp_block(2), 2)
    fleet = Fleet.load(ff)
    with EmulatedFleet.for_fleet(fleet, {"cf01": Faults(battery=3.75)}):
        rep, _ = upload(read_plan(plans(2)), fleet, arena=Arena.load(arena_file), preflight=True, toc_cache=toc,
                        progress=False)
    assert rep.ok and any("voltage_warning 3.8" in w for w in rep.results["cf01"].warnings)


@pytest.mark.long
def test_motion_capture_positions_the_drones_through_extpos(plans, toc, tmp_path, arena_file):
    """The mock motion-capture system sees cf02 0.2 m off its spot: the extpose
    stream moves cf02's estimate there and the pre-flight names it; the others pass.
    cf03 is tracked without an orientation (NaN quaternion, as a single marker is):
    it gets positions alone (extpos), never a pose."""
    quat = ["1,0,0,0", "1,0,0,0", "nan,nan,nan,nan"]                   # w, x, y, z as the mock reads them
    bodies = ";".join(f"cf{i + 1:02d}({spot(i)[0] + (0.2 if i == 1 else 0)},{spot(i)[1]},0,{quat[i]})"
                      for i in range(3))
    ff = write_fleet(tmp_path, free_udp_block(3), 3, typ="cf21_mocap",
                     mocap={"type": "mock", "rigid_bodies": bodies, "frequency": 50})
    fleet = Fleet.load(ff)
    fwd = MocapForwarder(fleet.motion_capture, fleet.names)
    try:
        fwd.check()
        # the drones stand where the fleet file says (the mocap is what is wrong for cf02)
        with EmulatedFleet.for_fleet(fleet) as emu:
            assert all(d.positioning == "extpos" for d in emu.drones.values())
            rep, _ = upload(read_plan(plans(3)), fleet, arena=Arena.load(arena_file), preflight=True, toc_cache=toc,
                            progress=False, mocap=fwd)
            assert "extpose" in emu["cf01"].kinds(), (rep.failures, fwd.sent, fwd.frames, fwd.error)
            assert "extpos" in emu["cf03"].kinds() and "extpose" not in emu["cf03"].kinds()
            assert np.allclose(emu["cf02"].estimate[:2], [spot(1)[0] + 0.2, spot(1)[1]], atol=0.01)
        assert set(rep.failures) == {"cf02"} and "0.20 m from its initial_position" in rep.failures["cf02"]
        assert fwd.sent > 0
    finally:
        fwd.close()


@pytest.mark.long
def test_on_emulated_radios_motion_capture_goes_packed_on_each_radios_broadcast(plans, toc, tmp_path, arena_file):
    """Two emulated radios of two tracked drones: every frame goes out packed on each
    radio's broadcast (poses two a packet, a body without an orientation as a packed
    position), each drone reads its own item and none gets a packet of its own."""
    from drake_mfc.flight.lab.link import CflibBackend

    base = free_udp_block(4)
    quat = ["1,0,0,0", "1,0,0,0", "1,0,0,0", "nan,nan,nan,nan"]
    bodies = ";".join(f"cf{i + 1:02d}({spot(i)[0]},{spot(i)[1]},0,{quat[i]})" for i in range(4))
    ff = write_fleet(tmp_path, base, 4, typ="cf21_mocap", mocap={"type": "mock", "rigid_bodies": bodies,
                                                                 "frequency": 50},
                     robot_extra={f"cf{i + 1:02d}": {"uri": f"udp://127.0.0.{1 + i // 2}:{base + p}"}
                                  for i, p in enumerate((0, 1, 3, 2))})   # the second radio's first drone not its lowest
    fleet = Fleet.load(ff)
    fwd = MocapForwarder(fleet.motion_capture, fleet.names)
    try:
        fwd.check()
        with EmulatedFleet.for_fleet(fleet) as emu:
            rep, _ = upload(read_plan(plans(4)), fleet, arena=Arena.load(arena_file), preflight=True, toc_cache=toc,
                            progress=False, mocap=fwd, backend=CflibBackend(udp_broadcasts=True))
            kinds = {n: emu[n].kinds() for n in fleet.names}
        assert rep.ok, (rep.failures, fwd.error)
        assert all("extpose_packed" in kinds[n] for n in ("cf01", "cf02", "cf03")), kinds
        assert "extpos_packed" in kinds["cf04"] and "extpose_packed" not in kinds["cf04"]
        assert not any("extpose" in k or "extpos" in k for k in kinds.values())        # nothing one a link
        assert 0 < fwd.packets < fwd.sent                  # a full frame: 4 drones in 3 packets (2 poses; 1; 1)
    finally:
        fwd.close()


def test_the_emulated_lab_shows_its_motion_capture_the_bodies_not_the_estimates(tmp_path):
    """The emulated lab's motion capture: each drone's body where it stands (cf02
    0.2 m off its spot), not what its estimator believes; streamed from a radio's
    process to the lab and read by the forwarder like any system's frames; a
    source that fails is reported as the reader's end would be."""
    from drake_mfc.flight.twin.processes import PoseReceiver, stream_poses

    ff = write_fleet(tmp_path, free_udp_block(2), 2, typ="cf21_mocap")
    fleet = Fleet.load(ff)
    off = np.array(spot(1)) + [0.2, 0.0, 0.0]
    with EmulatedFleet.for_fleet(fleet, {"cf02": Faults(standing_offset=(0.2, 0.0, 0.0))}) as emu:
        poses = emu.true_poses()
        np.testing.assert_allclose(poses["cf02"][0], off)
        assert poses["cf02"][1] == [0.0, 0.0, 0.0, 1.0]
        assert np.linalg.norm(emu["cf02"].estimate - off) > 0.1          # the estimate is elsewhere: not shown
        rx, stop = PoseReceiver(), threading.Event()
        threading.Thread(target=stream_poses, args=(emu.true_poses, rx.addr, stop), daemon=True).start()
        fwd = MocapForwarder(MocapSystem("emulated"), fleet.names, source=rx.true_poses)
        try:
            fwd.check(timeout=3.0)
            np.testing.assert_allclose(fwd.poses["cf02"][0], off)
            np.testing.assert_allclose(fwd.poses["cf01"][0], spot(0))
        finally:
            fwd.close()
            stop.set()
            rx.close()

    def gone():
        raise OSError("the emulator stopped")

    fwd = MocapForwarder(MocapSystem("emulated"), ["cf01"], source=gone)
    try:
        with pytest.raises(DrakeMfcError, match="no frame within .*the emulator stopped"):
            fwd.check(timeout=1.0)
    finally:
        fwd.close()


@pytest.mark.long(20)
def test_upload_emulate_flies_a_motion_capture_fleet_on_two_radios_seen_where_it_flies(plans, tmp_path, arena_file,
                                                                                         capsys):
    """`upload --emulate --start` of drones positioned by motion capture, on two
    emulated radios (a process each): the emulated lab's motion capture sees them
    where they fly (a static system would hold their estimates on their spots and
    the flight would abort on take-off), packed on each radio's broadcast."""
    base = free_udp_block(4)
    ff = write_fleet(tmp_path, base, 4, typ="cf21_mocap",
                     robot_extra={f"cf{i + 1:02d}": {"uri": f"udp://127.0.0.{1 + i // 2}:{base + i}"} for i in range(4)})
    plan = tmp_path / "p4.mcap"
    plan.write_bytes(plans(4).read_bytes())
    capsys.readouterr()
    rc = main(["upload", str(plan), "--fleet", str(ff), "--toc-cache", str(tmp_path / "toc"), "--arena",
               str(arena_file), "--emulate", "--start"])
    out = capsys.readouterr()
    assert rc == 0, out.err[-2000:]
    assert "motion capture: the emulator's, where the drones are" in out.out
    assert "2 emulated radio(s)" in out.out and "flight done" in out.out
    for i in range(1, 5):
        line = next(x for x in out.out.splitlines() if x.strip().startswith(f"emulated cf0{i} "))
        assert "extpose_packed" in line and "start_trajectory" in line, line
        assert float(line.rsplit("[", 1)[1].split("]")[0].split(",")[2]) >= 0.0, line      # not through the floor


# -- the flight -----------------------------------------------------------------------
def events(d, kind):
    return [e for e in d.events if e.kind == kind]


@pytest.mark.long(16)
def test_flight_lands_after_the_plan_and_writes_the_flown_log(plans, toc, tmp_path, arena_file, capsys):
    plan = tmp_path / "p3.mcap"
    plan.write_bytes(plans(3).read_bytes())
    ff = write_fleet(tmp_path, free_udp_block(3), 3)
    pf = read_plan(plan)
    duration = max(p.duration for p in pf.polys.values())
    with EmulatedFleet.for_fleet(Fleet.load(ff)) as emu:
        assert run_upload(plan, ff, toc, arena_file, "--start") == 0
        for d in emu.drones.values():
            k = d.kinds()
            order = [k.index(x) for x in ("define_trajectory", "arming_request", "takeoff", "start_trajectory",
                                          "land", "stop")]
            assert order == sorted(order) and not d.errors
            t_takeoff, t_start = events(d, "takeoff")[0].t, events(d, "start_trajectory")[0].t
            t_land, t_stop = events(d, "land")[0].t, events(d, "stop")[0].t
            assert t_start - t_takeoff >= 1.0                      # the take-off's duration
            assert duration <= t_land - t_start < duration + 1.0   # land only after the plan has flown
            assert t_stop - t_land >= 1.0
            assert not d.armed and not d.flying
        starts = [events(d, "start_trajectory")[0].t for d in emu.drones.values()]
        assert max(starts) - min(starts) < 0.1
    out = capsys.readouterr().out
    assert "flight done" in out and "no fault" in out
    flown = plan.with_suffix(".flown.mcap")
    assert flown.exists() and flown.with_suffix(".png").exists()
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(flown, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        got = {}
        for schema, channel, message, msg in r.iter_decoded_messages(topics=[f"/cf0{i}/pose" for i in (1, 2, 3)]):
            assert schema.name == "geometry_msgs/msg/PoseStamped" and msg.header.frame_id == "world"
            got.setdefault(channel.topic, []).append((message.log_time * 1e-9, msg.pose.position.x,
                                                      msg.pose.position.y))
    assert set(got) == {f"/cf0{i}/pose" for i in (1, 2, 3)}        # (its other topics: tests/cli/test_json.py)
    for n in pf.names:
        rows = np.array(got[f"/{n}/pose"])
        assert rows[0, 0] < 0.2 and rows[-1, 0] > duration        # from the start through the landing
        assert len(rows) >= 10 * duration                         # at the log rate (20 Hz)
        m = rows[:, 0] <= duration
        want = pf.polys[n].evaluate(rows[m, 0])[:, :2]
        assert np.abs(rows[m, 1:] - want).max() < 0.1             # the flown pose follows the plan


@pytest.mark.long
@pytest.mark.parametrize("fault, cause", [({"cf02": Faults(link_lost_after=0.3)}, "lost the link"),
                                          ({"cf01": Faults(drift_after=0.2, drift_speed=1.5)}, "left its plan"),
                                          ({"cf03": Faults(refuse_arming=True)}, "refused to arm")])
def test_a_fault_lands_everyone_and_names_the_drone(plans, toc, tmp_path, arena_file, capsys, fault, cause):
    ff = write_fleet(tmp_path, free_udp_block(3), 3)
    (name,) = fault
    with EmulatedFleet.for_fleet(Fleet.load(ff), fault) as emu:
        t0 = time.monotonic()
        assert run_upload(plans(3), ff, toc, arena_file, "--start") == 1
        assert time.monotonic() - t0 < 60
        for n, d in emu.drones.items():
            if cause == "refused to arm":
                assert "takeoff" not in d.kinds()                  # nobody takes off
            elif n != name or cause != "lost the link":            # a silent drone hears nothing
                assert "land" in d.kinds() and "stop" in d.kinds()
                if True:
                    start, land = events(d, "start_trajectory")[0].t, events(d, "land")[0].t
                    assert land - start < 1.8                     # landed before the 2 s plan ended
    err = capsys.readouterr()
    assert f"{name}: {cause}" in err.err and "flight done" not in err.out


@pytest.mark.long
def test_resends_run_in_due_order_cancelled_ones_never_and_a_stuck_one_holds_up_only_itself():
    from drake_mfc.flight.lab.link import _Resends

    r = _Resends()
    r.STUCK_S = 0.2
    got = []
    r.call_later(0.10, lambda: got.append("b"))
    r.call_later(0.05, lambda: got.append("a"))
    r.call_later(0.07, lambda: got.append("cancelled")).cancel()
    time.sleep(0.3)
    assert got == ["a", "b"]
    gate = threading.Event()
    r.call_later(0.0, lambda: gate.wait(5))         # a resend stuck on a lock held elsewhere
    time.sleep(0.4)
    r.call_later(0.0, lambda: got.append("after"))
    time.sleep(0.2)
    assert got[-1] == "after"
    gate.set()


def test_packet_loss_is_applied_and_retried(plans, toc, tmp_path, arena_file, monkeypatch):
    """Lost packets are resent until the upload is byte-exact, with the links' resend
    timers on one shared thread: cflib's Timer a packet is never started."""
    import cflib.crazyflie

    def no_timer(*_a, **_k):
        raise AssertionError("cflib's per-packet resend Timer was started")

    monkeypatch.setattr(cflib.crazyflie, "Timer", no_timer)
    ff = write_fleet(tmp_path, free_udp_block(3), 3)
    fleet = Fleet.load(ff)
    pf = read_plan(plans(3))
    faults = {n: Faults(loss=0.05, seed=i) for i, n in enumerate(fleet.names)}
    with EmulatedFleet.for_fleet(fleet, faults) as emu:
        rep, _ = upload(pf, fleet, arena=Arena.load(arena_file), connect_timeout=30, retries=3, toc_cache=toc,
                        progress=False)
        assert rep.ok, rep.failures
        # packets were lost (a warm connect makes some 60 round trips a drone, reading no parameter values: at
        # 5% loss all three drones losing none has odds of about 1e-4; a cold one some 1,100) ...
        assert sum(emu[n].dropped for n in fleet.names) > 0
        for n in fleet.names:
            assert bytes(emu[n].memory[:264]) == pf.polys[n].pack()   # ... and resent until byte-exact


@pytest.mark.long(35)
def test_link_failures_are_named_and_nothing_takes_off(plans, toc, tmp_path, arena_file):
    ff = write_fleet(tmp_path, free_udp_block(4), 4)
    fleet = Fleet.load(ff)
    faults = {"cf02": Faults(silent_after=0), "cf03": Faults(memory_size=200), "cf04": Faults(corrupt_readback=True)}
    with EmulatedFleet.for_fleet(fleet, faults) as emu:
        # a bound a cold connect meets on a loaded machine (the suite runs in parallel): the silent drone
        # still fails it, twice
        rep, _ = upload(read_plan(plans(4)), fleet, arena=Arena.load(arena_file), connect_timeout=10, op_timeout=2,
                        retries=1, toc_cache=toc, progress=False)
        for d in emu.drones.values():
            assert not {"takeoff", "param_set"} & set(d.kinds()) or d.name != "cf02"
    f = rep.failures
    assert "cf02" in f and "connecting" in f["cf02"]
    # one unreachable drone stops everyone before anything is written
    assert rep.stage == "connect" and set(f) == {"cf02"}
    with EmulatedFleet.for_fleet(fleet, {k: v for k, v in faults.items() if k != "cf02"}):
        rep, _ = upload(read_plan(plans(4)), fleet, arena=Arena.load(arena_file), connect_timeout=10, op_timeout=2,
                        retries=1, toc_cache=toc, progress=False)
    f = rep.failures
    assert set(f) == {"cf03", "cf04"}
    assert "memory too small" in f["cf03"] and "264" in f["cf03"] and "200" in f["cf03"]
    assert "read-back mismatch at byte 100" in f["cf04"] and rep.results["cf04"].retries


# -- the broadcast start ----------------------------------------------------------------
class FakeRadio:
    def __init__(self):
        self.sent, self.address, self.channel, self.rate, self.closed = [], None, None, None, False

    def set_channel(self, c):
        self.channel = c

    def set_data_rate(self, r):
        self.rate = r

    def set_address(self, a):
        self.address = a

    def send_packet(self, data):
        self.sent.append(bytes(data))

    def close(self):
        self.closed = True


def test_a_shared_radio_starts_every_drone_with_one_broadcast():
    radio = FakeRadio()
    b = Broadcaster("radio://0/80/2M/E7E7E7E701", repeats=15, delay_ms=0, opener=lambda devid: radio)
    b.start_trajectory(1, FLIGHT_GROUP)
    b.close()
    assert radio.address == (0xFF, 0xE7, 0xE7, 0xE7, 0xE7) and radio.channel == 80 and radio.rate == 2
    assert len(radio.sent) == 15 and len(set(radio.sent)) == 1 and radio.closed
    pk = radio.sent[0]
    assert pk[0] == (8 << 4) | 0x0C                             # high-level commander port, channel 0
    cmd, mask, rel, ryaw, rev, tid, scale = struct.unpack("<BBBBBBf", pk[1:])
    assert (cmd, mask, rel, rev, tid, scale) == (13, FLIGHT_GROUP, 0, 0, 1, 1.0)
    radio_fleet = Fleet.from_dict({"robots": {f"cf{i}": {"uri": f"radio://0/80/2M/E7E7E7E70{i}",
                                                         "initial_position": [i, 0, 0]} for i in range(3)}})
    assert broadcast_radio(radio_fleet, radio_fleet.names) == "radio://0/80/2M/E7E7E7E700"
    split = Fleet.from_dict({"robots": {"a": {"uri": "radio://0/80/2M/E7E7E7E701", "initial_position": [0, 0, 0]},
                                        "b": {"uri": "radio://1/80/2M/E7E7E7E702", "initial_position": [1, 0, 0]}}})
    assert broadcast_radio(split, split.names) is None
    with pytest.raises(ConfigError, match="radio://"):
        Broadcaster("udp://127.0.0.1:1", 1, 0, opener=lambda d: radio)


def test_the_emulator_obeys_group_masks():
    d = EmulatedCrazyflie("g", free_udp_block(1))
    d.armed = True
    d.params["hlCommander.groupmask"] = FLIGHT_GROUP
    takeoff = struct.pack("<BBff?f", 7, 0x01, 1.0, 0.0, True, 1.0)
    assert d._hl(takeoff)[0][1:] == bytes([7, 0x01, 0, 0]) and "takeoff" not in d.kinds()   # not its group
    d._hl(struct.pack("<BBff?f", 7, FLIGHT_GROUP, 1.0, 0.0, True, 1.0))
    assert "takeoff" in d.kinds()
    d.close()


def test_the_emulator_disarms_after_its_preflight_timeout_only_before_a_flight():
    """The firmware's supervisor.prefltTimeout: armed and not flown within it -> disarmed;
    a drone that has flown since arming stays armed after it lands."""
    idle, flown = EmulatedCrazyflie("i", free_udp_block(1)), EmulatedCrazyflie("f", free_udp_block(1))
    try:
        for d in (idle, flown):
            d.params["supervisor.prefltTimeout"] = 300
            assert d._supervisor(1, bytes([0x01, 1]))[0][1:] == bytes([0x81, 1, 1])       # armed
        flown._hl(struct.pack("<BBff?f", 7, 0, 1.0, 0.0, True, 0.1))                    # take off
        for k in range(60):
            for d in (idle, flown):
                d._step(d.now(), 0.01)
            time.sleep(0.01)
        flown._hl(struct.pack("<BBff?f", 8, 0, 0.0, 0.0, True, 0.1))                    # land
        for k in range(30):
            flown._step(flown.now(), 0.01)
            time.sleep(0.01)
        flown._hl(struct.pack("<BB", 3, 0))                                            # stop: landed
        for k in range(10):
            flown._step(flown.now(), 0.01)
        assert not flown.flying
        assert not idle.armed and "disarmed" in idle.kinds()
        assert flown.armed and "disarmed" not in flown.kinds()
    finally:
        idle.close()
        flown.close()


@pytest.mark.long(6)
def test_the_stock_cflib_connect_reads_every_value_and_writes_the_same(plans, toc, tmp_path, arena_file):
    """CflibBackend(read_all_params=True), cflib's own connect, reads every
    parameter before writing; the default link writes the same parameters in the
    same order without those reads: it reads only what set-up asks for (the
    controller running and the gains the plan's check flew)."""
    from drake_mfc.flight.lab.link import CflibBackend

    fleet = Fleet.load(write_fleet(tmp_path, free_udp_block(2), 2))
    pf = read_plan(plans(2))
    writes = {}
    for stock in (True, False):
        with EmulatedFleet.for_fleet(fleet) as emu:
            rep, _ = upload(pf, fleet, arena=Arena.load(arena_file), toc_cache=toc, progress=False,
                            backend=CflibBackend(read_all_params=stock))
            assert rep.ok, rep.failures
            reads = [emu[n].param_reads for n in fleet.names]
            asked = 1 + len(pf.controller["gains"])                  # stabilizer.controller and ctrlMel.*
            assert all(r >= len(emu[n].param_toc) for r, n in zip(reads, fleet.names)) if stock else \
                reads == [asked, asked]
            writes[stock] = {n: [(e.data["name"], e.data["value"]) for e in emu[n].events if e.kind == "param_set"]
                             for n in fleet.names}
    assert writes[True] == writes[False] and all(writes[True].values())
