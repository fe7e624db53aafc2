"""The firmware in the loop (flight/twin/sitl.py): the airframe the firmware's controllers
assume, CrazySim's socket protocol (checked against a stand-in instance that speaks it), and,
where a build is given (``DRAKE_MFC_SITL_FIRMWARE=PATH/cf2``, ``bash scripts/build_sitl_firmware.sh``),
a lab flight on the firmware itself."""
import os
import socket
import struct
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from drake_mfc.flight.twin.sitl import (GRAVITY, MASS, THRUST_PER_PWM, Airframe, SitlFleet, imu_packet,
                                         pose_packet)

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = os.environ.get("DRAKE_MFC_SITL_FIRMWARE")


def test_the_airframe_hovers_where_the_firmwares_controllers_expect():
    """Mellinger's massThrust (132,000 units a newton) hovers a 27-g drone near 35,000 a motor;
    bugs: the thrust of one motor taken as the total's, grams for kilograms."""
    hover = MASS * GRAVITY / (4 * THRUST_PER_PWM)
    assert 34000 < hover < 36000
    a = Airframe((0.0, 0.0, 0.0))
    a.pwm[:] = hover
    a.f[:] = hover * THRUST_PER_PWM
    a.p[2] = a.floor = -10.0                     # in the air
    for _ in range(1000):
        f = a.step(0.001)
    assert abs(a.p[2] + 10.0) < 1e-3 and np.allclose(f, [0, 0, GRAVITY], atol=1e-6)


@pytest.mark.parametrize("motors,axis,sign", [((1, 1, 0, 0), 0, -1), ((0, 0, 1, 1), 0, 1),
                                              ((1, 0, 0, 1), 1, -1), ((0, 1, 1, 0), 1, 1),
                                              ((1, 0, 1, 0), 2, -1), ((0, 1, 0, 1), 2, 1)])
def test_the_motors_turn_the_body_as_a_crazyflies_do(motors, axis, sign):
    """M1 front right, M2 back right, M3 back left, M4 front left, M1 and M3 clockwise: more
    thrust on the right rolls it right (-x), in front pitches it up (-y), on M1 and M3 yaws it
    clockwise (-z). A mirrored layout flips the firmware's controller into a crash."""
    a = Airframe((0.0, 0.0, 5.0))
    a.floor = -10.0
    a.pwm[:] = 30000 + 5000 * np.asarray(motors, dtype=float)
    a.f[:] = a.pwm * THRUST_PER_PWM
    for _ in range(20):
        a.step(0.001)
    assert np.sign(a.w[axis]) == sign and abs(a.w[axis]) > 10 * np.abs(np.delete(a.w, axis)).max()


def test_the_sensor_packets_are_crazysims():
    pk = imu_packet((0.0, 0.0, 1.0), (90.0, 0.0, -90.0))
    assert pk[0] == 0x9C and pk[1] == 0
    assert struct.unpack("<6h", pk[2:]) == (0, 0, 2048, 1474, 0, -1474)
    pk = pose_packet((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    assert pk[0] == 0x6D and pk[1] == 8 and struct.unpack("<7f", pk[2:]) == (1, 2, 3, 0, 0, 0, 1)


STAND_IN = r'''#!{python}
"""A stand-in for cf2: CrazySim's hand-off, then motors out (CRTP_HEADER(9, 0) = 0x90) every
10 ms at 35,000 once the IMU flows, and every packet of the lab's echoed back (as a link echo)."""
import socket, struct, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
dest = ("127.0.0.1", int(sys.argv[1]))
s.settimeout(0.05)
while True:
    s.sendto(b"\xf3", dest)
    try:
        if s.recvfrom(64)[0] == b"\xf3":
            break
    except socket.timeout:
        pass
imu, t = 0, time.monotonic()
while True:
    try:
        data, _ = s.recvfrom(64)
    except socket.timeout:
        data = b""
    if data[:2] == bytes([0x9C, 0]):
        imu += 1
    elif data and data[0] >> 4 not in (6, 9):         # the lab's, not the simulator's pose
        s.sendto(data, dest)
    if imu and time.monotonic() - t > 0.01:
        s.sendto(bytes([0x90]) + struct.pack("<4H", 35000, 35000, 35000, 35001), dest)
        t = time.monotonic()
'''


def _one_drone_fleet(tmp_path):
    from conftest import free_udp_block

    from drake_mfc.flight.config import Fleet

    d = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    name, robot = next(iter(d["robots"].items()))
    robot["uri"] = f"udp://127.0.0.1:{free_udp_block(1)}"
    d["robots"] = {name: robot}
    f = tmp_path / "fleet1.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    return Fleet.load(f)


def test_the_simulator_speaks_crazysims_socket_protocol(tmp_path):
    """The hand-off answered, the IMU sent, the motors read from 0x90 packets (bug: taking only
    0x9C, the header with the link bits, left the motors at zero), the lab's packets relayed both
    ways; the pose is where the airframe is."""
    fake = tmp_path / "cf2"
    fake.write_text(STAND_IN.replace("{python}", sys.executable))
    fake.chmod(0o755)
    fleet = _one_drone_fleet(tmp_path)
    name, uri = fleet.names[0], fleet.robots[0].uri
    port = int(uri.rsplit(":", 1)[1])
    with SitlFleet(fleet, fake, realtime=False, connect_timeout=10) as sitl:
        lab = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        lab.settimeout(2.0)
        lab.sendto(b"\xfd\x01\x02\x03", ("127.0.0.1", port))
        assert lab.recvfrom(64)[0] == b"\xfd\x01\x02\x03"
        t_end = time.monotonic() + 5
        while sitl.drones[name].motor_packets == 0 and time.monotonic() < t_end:
            time.sleep(0.02)
        d = sitl.drones[name]
        assert d.motor_packets > 0 and list(d.body.pwm) == [35000, 35000, 35000, 35001]
        assert d.imu_sent > 0 and 0.5 < sitl.physics_rate() < 1.2
        assert sitl.true_poses()[name][0] == pytest.approx(list(fleet.robots[0].initial_position), abs=0.05)
        lab.close()


def test_a_firmware_path_that_is_not_a_build_is_refused(tmp_path):
    from drake_mfc.core.errors import ConfigError

    with pytest.raises(ConfigError, match="build_sitl_firmware"):
        SitlFleet(_one_drone_fleet(tmp_path), tmp_path / "nothing")


@pytest.mark.skipif(not FIRMWARE, reason="no firmware build given (DRAKE_MFC_SITL_FIRMWARE=PATH/cf2)")
@pytest.mark.long(60)
def test_the_firmware_itself_flies_a_plan_and_lands(tmp_path):
    from drake_mfc.flight.config import Arena, Fleet
    from drake_mfc.flight.formats.planfile import read_plan, write_plan
    from drake_mfc.flight.lab.link import CflibBackend
    from drake_mfc.flight.lab.phases import fly_plan
    from drake_mfc.flight.lab.upload import upload
    from drake_mfc.flight.planning.plan import make_plan
    from drake_mfc.scenario import Scenario

    from conftest import free_udp_block

    d = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    d["robots"] = dict(list(d["robots"].items())[:2])
    base = free_udp_block(2)
    for k, r in enumerate(d["robots"].values()):
        r["uri"] = f"udp://127.0.0.1:{base + k}"
    for t in d["robot_types"].values():
        t["battery"] = {"monitored": False}
    (tmp_path / "f.yaml").write_text(yaml.safe_dump(d, sort_keys=False))
    fleet = Fleet.load(tmp_path / "f.yaml")
    arena = Arena.load(ROOT / "flight/arena.yaml")
    write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), arena, fleet, epochs=4),
               tmp_path / "p.mcap")
    plan = read_plan(tmp_path / "p.mcap")
    with SitlFleet(fleet, FIRMWARE):
        rep, links = upload(plan, fleet, arena=arena, preflight=True, keep_links=True, progress=False,
                            backend=CflibBackend(), toc_cache=tmp_path / "toc")
        assert rep.ok, rep.failures
        assert all(r.protocol == 7 for r in rep.results.values())
        fl = fly_plan(plan, links, fleet, arena, backend=CflibBackend(), log=lambda m: None)
    assert fl.ok and fl.landed is True, fl.faults
