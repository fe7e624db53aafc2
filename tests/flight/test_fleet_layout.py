"""`drake-mfc fleet`: a crazyflies.yaml laid out for N drones on R radios, the arena
scaled to hold it, and the checks of an existing file (drake_mfc/flight/planning/layout.py)."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from drake_mfc.cli import main
from drake_mfc.core.errors import ConfigError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.lab.radio import radio_of
from drake_mfc.flight.planning.layout import (
    address,
    budget_spacing,
    check_fleet,
    fleet_document,
    layout,
    radio_blocks,
    scaled_arena,
    swarm_box_metres,
)

ROOT = Path(__file__).resolve().parents[2]
ARENA = Arena.load(ROOT / "flight/arena.yaml")


def fleet_of(robots: dict) -> Fleet:
    return Fleet.from_dict({"robots": {n: {"enabled": True, "type": "cf21", **r} for n, r in robots.items()}}, "t")


def test_the_budget_spacing_is_the_default_fleets():
    """0.3 m radius + 2 x 0.05 m tracking + 0.1 s x 1 m/s start: the shipped fleet's 0.5 m."""
    assert budget_spacing(ARENA) == 0.5
    P = Fleet.load(ROOT / "flight/crazyflies.yaml").initial_positions
    d = np.linalg.norm(P[:, None] - P[None], axis=-1) + np.eye(len(P)) * 9
    assert d.min() == pytest.approx(budget_spacing(ARENA))
    wider = ARENA.merged({"closed_loop": {"max_tracking_error": 0.1}})
    assert budget_spacing(wider) == 0.6


def test_a_hundred_drones_on_seven_radios():
    lay = layout(100, ARENA, radios=7)
    assert lay.names[0] == "cf001" and lay.names[-1] == "cf100" and len(set(lay.names)) == 100
    keys = [radio_of(u) for u in lay.uris]
    sizes = sorted({k: keys.count(k) for k in keys}.values())
    assert len(sizes) == 7 and sizes[-1] <= 15 and sizes[-1] - sizes[0] <= 1
    assert len({k[2] for k in keys}) == 7 and len({k[1] for k in keys}) == 7      # a channel and a dongle each
    addrs = [address(u) for u in lay.uris]
    assert len(set(addrs)) == 100 and addrs[0] == "E7E7E7E701" and addrs[99] == "E7E7E7E764"
    # blocks are contiguous: a radio's drones stand together
    assert all(keys[i] == keys[i - 1] or keys[i] not in keys[:i] for i in range(1, 100))
    P = lay.spots
    d = np.linalg.norm(P[:, None] - P[None], axis=-1) + np.eye(100) * 9
    assert d.min() == pytest.approx(0.5) and np.allclose(P[:, 2], 0.0)
    np.testing.assert_allclose(P[:, :2].mean(axis=0), [0.0, 0.0], atol=0.26)
    # 10 x 10 at 0.5 m reaches 2.25 m from the origin: the 4 x 4 box is mapped 1.25x larger
    assert lay.factor == pytest.approx(1.25)
    a = lay.arena
    assert a.metres_per_unit == pytest.approx(1.25) and a.seconds_per_unit == pytest.approx(0.625)
    assert a.swarm_speed(1.0) == pytest.approx(ARENA.swarm_speed(1.0))             # speeds as the arena allows
    lo, hi = swarm_box_metres(a)
    assert (P[:, :2] >= lo + 0.25 - 1e-9).all() and (P[:, :2] <= hi - 0.25 + 1e-9).all()
    assert check_fleet(Fleet.from_dict(fleet_document(lay), "t"), a) == []
    assert check_fleet(Fleet.from_dict(fleet_document(lay), "t"), ARENA) != []      # the unscaled arena is too small
    small = layout(10, ARENA, radios=1)
    assert small.factor == 1.0 and small.arena is ARENA


def test_radio_counts_and_rooms_are_refused_with_what_would_do():
    with pytest.raises(ConfigError, match=r"at least 7 for 100 drones at 15"):
        radio_blocks(100, 6)
    assert radio_blocks(100, 6, per_radio=17).count(0) == 17
    with pytest.raises(ConfigError, match="per_radio"):
        radio_blocks(10, 1, per_radio=0)
    with pytest.raises(ConfigError, match="radios"):
        radio_blocks(10, 14)
    spots = layout(100, ARENA, radios=7).spots
    with pytest.raises(ConfigError, match=r"floor.*at least 5\.75 x 5\.75 m"):
        scaled_arena(ARENA, spots, floor=(5.0, 8.0))
    assert scaled_arena(ARENA, spots, floor=(6.0, 6.0))[1] == pytest.approx(1.25)
    with pytest.raises(ConfigError, match="spacing"):
        layout(10, ARENA, spacing=0.2)


def test_emulated_fleets_get_one_loopback_host_a_radio():
    lay = layout(30, ARENA, radios=3, emulated=True, base_port=27000)
    assert lay.uris[0] == "udp://127.0.0.1:27000" and lay.uris[-1] == "udp://127.0.0.3:27029"
    assert len({radio_of(u) for u in lay.uris}) == 3


def test_check_names_every_problem():
    f = fleet_of({
        "a": {"uri": "radio://0/80/2M/E7E7E7E701", "initial_position": [0.0, 0.0, 0.0]},
        "b": {"uri": "radio://1/90/2M/E7E7E7E701", "initial_position": [1.0, 0.0, 0.0]},      # a's address
        "c": {"uri": "radio://2/80/2M/E7E7E7E703", "initial_position": [0.1, 0.1, 0.0]},      # a's channel; too close
        "d": {"uri": "radio://0/80/2M/E7E7E7E704", "initial_position": [5.0, 0.0, 0.0]},      # outside
        "e": {"uri": "radio://1/90/2M/E7E7E7E705", "initial_position": [2.1, -1.0, 0.0]},     # outside the box
    })
    out = check_fleet(f, ARENA, per_radio=1)
    text = "\n".join(out)
    assert "b: address E7E7E7E701 is a's too" in text
    assert "radio 0/80/2M: 2 drones (a .. d), over the 1" in text and "radio 1/90/2M: 2 drones" in text
    assert "channel 80 (2M): dongles 0, 2 share it" in text
    assert "a-c: standing 0.141 m apart" in text
    assert "d: initial_position [5.0, 0.0, 0.0] is outside the arena's bounds" in text
    assert "e: initial_position [2.1, -1.0, 0.0] is outside the swarm's box" in text
    assert len(out) == 7
    assert check_fleet(f, ARENA, per_radio=2) == out[:1] + out[3:]
    ok = fleet_of({"a": {"uri": "radio://0/80/2M/E7E7E7E701", "initial_position": [0.0, 0.0, 0.0]},
                   "b": {"uri": "radio://0/80/2M/E7E7E7E702", "initial_position": [0.5, 0.0, 0.0]}})
    assert check_fleet(ok, ARENA) == []


def test_check_names_motion_capture_drones_of_a_radio_whose_addresses_end_alike():
    """The firmware takes a packed motion-capture item by its address's last byte:
    two tracked drones of one radio ending alike would each fly on the other's pose."""
    def two(uri_b, enabled=True):
        types = {"robot_types": {"cf21": {"motion_capture": {"enabled": enabled, "marker": "default"}}}}
        robots = {"a": {"uri": "radio://0/80/2M/E7E7E7E70A", "initial_position": [0.0, 0.0, 0.0]},
                  "b": {"uri": uri_b, "initial_position": [0.5, 0.0, 0.0]}}
        return Fleet.from_dict({**types, "robots": {n: {"enabled": True, "type": "cf21", **r}
                                                    for n, r in robots.items()}}, "t")

    out = check_fleet(two("radio://0/80/2M/E7E7E7E80A"), ARENA)
    assert out == ["a, b: addresses ending in the same byte 0x0A on radio 0/80/2M: the firmware takes packed motion "
                   "capture by that byte, so each would fly on the other's pose (give each its own last byte)"]
    assert check_fleet(two("radio://1/90/2M/E7E7E7E80A"), ARENA) == []          # another radio: never on its air
    assert check_fleet(two("radio://0/80/2M/E7E7E7E80B"), ARENA) == []
    assert check_fleet(two("radio://0/80/2M/E7E7E7E80A", enabled=False), ARENA) == []   # no motion capture


def test_cli_writes_checks_and_keeps_the_template(tmp_path, capsys):
    template = {"robots": {"x": {"enabled": True, "uri": "radio://0/80/2M/E7E7E7E7E7",
                                 "initial_position": [0, 0, 0], "type": "cf21_mocap"}},
                "robot_types": {"cf21_mocap": {"motion_capture": {"enabled": True}}},
                "all": {"firmware_params": {"commander": {"enHighLevel": 1}}}}
    (tmp_path / "t.yaml").write_text(yaml.safe_dump(template))
    out, ar = tmp_path / "f.yaml", tmp_path / "a.yaml"
    assert main(["fleet", "30", "--radios", "3", "--template", str(tmp_path / "t.yaml"), "--out", str(out),
                 "--arena", str(ROOT / "flight/arena.yaml")]) == 0
    f = Fleet.load(out)
    assert len(f) == 30 and {f.robot(n).type for n in f.names} == {"cf21_mocap"} and f.uses_mocap("cf01")
    raw = yaml.safe_load(out.read_text())
    assert raw["all"] == template["all"] and list(raw)[0] == "robots"
    assert "radio://0/80/2M x 10, radio://1/90/2M x 10, radio://2/100/2M x 10" in capsys.readouterr().out
    assert main(["fleet", "--check", str(out), "--arena", str(ROOT / "flight/arena.yaml")]) == 0
    # 100 drones need the scaled arena: refused without --arena-out, nothing written
    big = tmp_path / "big.yaml"
    assert main(["fleet", "100", "--radios", "7", "--out", str(big), "--arena", str(ROOT / "flight/arena.yaml")]) == 2
    assert not big.exists() and "--arena-out" in capsys.readouterr().err
    assert main(["fleet", "100", "--radios", "7", "--out", str(big), "--arena", str(ROOT / "flight/arena.yaml"),
                 "--arena-out", str(ar)]) == 0
    scaled = Arena.load(ar)
    assert scaled.metres_per_unit == pytest.approx(1.25) and scaled.bounds.high[0] == pytest.approx(2.875)
    assert main(["fleet", "--check", str(big), "--arena", str(ar)]) == 0
    assert main(["fleet", "--check", str(big), "--arena", str(ROOT / "flight/arena.yaml")]) == 1
    assert "outside the swarm's box" in capsys.readouterr().out
    assert main(["fleet", "100", "--radios", "6", "--out", str(tmp_path / "x.yaml")]) == 2
    assert "at least 7" in capsys.readouterr().err and not (tmp_path / "x.yaml").exists()
