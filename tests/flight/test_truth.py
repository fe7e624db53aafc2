"""What the tool says is what happened: the controller that flies is the one the
plan was checked for, the firmware's tables decide what is watched, and the
reports (text, ``--json``, the flown log) say the same true thing. On the
twin (in process, simulated clock) and the emulator over cflib's UDP driver."""
import contextlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import read_plan, write_plan
from drake_mfc.flight.lab.phases import fly_plan
from drake_mfc.flight.lab.upload import upload
from drake_mfc.flight.planning.firmware import PLAN_CONTROLLER, controller_record
from drake_mfc.flight.planning.plan import make_plan
from drake_mfc.flight.twin.backend import TwinBackend
from drake_mfc.flight.twin.emulator import Faults
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
FLEET_FILE = ROOT / "flight/crazyflies.yaml"
ARENA = Arena.load(ROOT / "flight/arena.yaml")
FAST = ARENA.merged({"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}, "closed_loop": {"enabled": False}})


def small_fleet(tmp_path, n=3, *, all_params=None, type_extra=None, robot_extra=None) -> Fleet:
    """The default fleet file's first ``n`` robots, its ``all`` section's parameters
    replaced by ``all_params`` where given."""
    d = yaml.safe_load(FLEET_FILE.read_text())
    d["robots"] = dict(list(d["robots"].items())[:n])
    if all_params is not None:
        d["all"]["firmware_params"] = all_params
    for k, v in (type_extra or {}).items():
        d["robot_types"]["cf21"][k] = v
    for name, extra in (robot_extra or {}).items():
        d["robots"][name].update(extra)
    f = tmp_path / "fleet.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    return Fleet.load(f)


@pytest.fixture(scope="module")
def plan3(tmp_path_factory):
    folder = tmp_path_factory.mktemp("truth")
    d = yaml.safe_load(FLEET_FILE.read_text())
    d["robots"] = dict(list(d["robots"].items())[:3])
    (folder / "fleet.yaml").write_text(yaml.safe_dump(d, sort_keys=False))
    p = folder / "p3.mcap"
    write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), FAST,
                         Fleet.load(folder / "fleet.yaml"), epochs=4), p)
    return read_plan(p)


def _upload(plan, fleet, faults=None, **kw):
    b = TwinBackend(fleet, faults or {}, **kw)
    rep, links = upload(plan, fleet, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    return b, rep, links


# -- the controller is part of the plan --------------------------------------------
def test_the_plan_records_the_controller_its_checks_modelled(plan3):
    c = plan3.controller
    assert c == controller_record()
    assert c["stabilizer.controller"] == PLAN_CONTROLLER == 2 and c["name"] == "Mellinger"
    assert c["gains"]["ctrlMel.kd_omega_rp"] == 200.0 and c["gains"]["ctrlMel.kp_xy"] == 0.4
    assert "ctrlMel.mass" not in c["gains"]          # a property of the drone, recorded apart
    assert c["mass_kg"] > 0


def test_a_fleet_file_silent_on_the_controller_gets_the_plans(plan3, tmp_path):
    """The emulated firmware runs PID (1) until told otherwise, as the real one does;
    set-up writes the plan's controller where the fleet file does not say."""
    fleet = small_fleet(tmp_path, all_params={"stabilizer": {"estimator": 2}})
    b, rep, links = _upload(plan3, fleet)
    assert rep.ok, rep.failures
    for n in fleet.names:
        assert b[n].params["stabilizer.controller"] == 2
        assert any("stabilizer.controller set to the plan's 2 (Mellinger)" in x for x in rep.results[n].notes)
    fl = fly_plan(plan3, links, fleet, FAST, backend=b, log=lambda m: None)
    assert fl.ok


def test_a_fleet_file_that_picks_another_controller_is_refused_before_anything_is_written(plan3, tmp_path):
    fleet = small_fleet(tmp_path, robot_extra={"cf02": {"firmware_params": {"stabilizer": {"controller": 1}}}})
    b, rep, links = _upload(plan3, fleet)
    assert not rep.ok and rep.stage == "connect" and not links
    why = rep.results["cf02"].failure
    assert "robots.cf02.firmware_params stabilizer.controller = 1 (PID)" in why
    assert "checked for 2 (Mellinger)" in why and "set stabilizer.controller: 2" in why
    assert rep.results["cf01"].ok is False and not rep.results["cf01"].failure     # nothing written anywhere
    assert not any(e.kind == "param_set" for n in fleet.names for e in b[n].events)


def test_a_drone_running_another_controller_is_refused_naming_both(plan3, tmp_path):
    """A firmware that keeps PID whatever it is told: set-up reads the controller
    back after the writes and refuses the drone, so no drone takes off."""
    fleet = small_fleet(tmp_path)
    b, rep, links = _upload(plan3, fleet, {"cf03": Faults(controller_fixed=1)})
    assert not rep.ok and not links
    why = rep.results["cf03"].failure
    assert "runs controller 1 (PID)" in why and "checked for 2 (Mellinger)" in why
    assert rep.results["cf01"].ok and rep.results["cf02"].ok
    assert not any(k == "takeoff" for n in fleet.names for k in b[n].kinds())


def test_gains_other_than_the_checked_ones_are_refused(plan3, tmp_path):
    """A gain kept in the drone's persistent storage is read back; one set in the
    fleet file is refused before anything is written."""
    fleet = small_fleet(tmp_path)
    b = TwinBackend(fleet, {})
    b["cf01"].params["ctrlMel.kp_xy"] = 0.55                  # persisted from an earlier tuning
    rep, links = upload(plan3, fleet, arena=FAST, preflight=True, keep_links=True, progress=False, backend=b)
    assert not rep.ok
    assert "ctrlMel.kp_xy = 0.55 (the plan's check flew 0.4)" in rep.results["cf01"].failure
    fleet = small_fleet(tmp_path, type_extra={"firmware_params": {"ctrlMel": {"kd_omega_rp": 150}}})
    b, rep, links = _upload(plan3, fleet)
    assert not rep.ok and rep.stage == "connect"
    assert "ctrlMel.kd_omega_rp = 150, but the plan's check flew Mellinger with ctrlMel.kd_omega_rp = 200" in \
        rep.results["cf01"].failure


def test_the_emulated_firmware_selects_controllers_as_stabilizer_c_does():
    from drake_mfc.flight.twin.emulator import EmulatedCrazyflie

    d = EmulatedCrazyflie("x", None)
    assert d.params["stabilizer.controller"] == 1                  # the default build runs PID
    for wanted, running in ((2, 2), (0, 1), (5, 5), (9, 5), (3, 3)):
        d._select_controller(wanted)
        assert d.params["stabilizer.controller"] == running, wanted
    with pytest.raises(Exception, match="controller_fixed"):
        Faults(controller_fixed=7)


# -- reports are true -----------------------------------------------------------------
def _cli_fleet(tmp_path, n=3) -> Path:
    from conftest import free_udp_block

    base = free_udp_block(n)
    d = yaml.safe_load(FLEET_FILE.read_text())
    d["robots"] = {k: dict(v, uri=f"udp://127.0.0.1:{base + i}") for i, (k, v) in enumerate(list(d["robots"].items())[:n])}
    f = tmp_path / "fleet.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    return f


def _plan(fleet, out: Path, epochs: int) -> Path:
    """A short plan of the flight scenario for ``fleet`` (no closed-loop check)."""
    from drake_mfc.cli import main

    assert main(["plan", str(ROOT / "diagrams/moving_gaussian_flight.yaml"), "--epochs", str(epochs), "--no-check",
                 "--quiet", "--fleet", str(fleet), "--out", str(out)]) == 0
    return out


@contextlib.contextmanager
def _emulator(fleet, *options):
    """``drake-mfc emulate --fleet FLEET OPTIONS`` in a process of its own, serving once it says so; killed after."""
    emu = subprocess.Popen([sys.executable, "-m", "drake_mfc", "emulate", "--fleet", str(fleet), *options],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        for line in emu.stdout:
            if "Ctrl-C to stop" in line:
                break
        yield emu
    finally:
        emu.kill()
        emu.wait(5)


def _json(capsys) -> dict:
    import json

    return json.loads(capsys.readouterr().out)


@pytest.mark.long(30)
def test_kill_9_of_the_emulator_in_flight_gives_landed_unknown_for_every_drone(tmp_path, capsys, monkeypatch):
    """Every link lost mid-flight: the drones were told to land, but nobody saw them
    land: ``landed`` is "unknown" for each, with the reason, in the JSON as in the text;
    ``stage`` is the last stage reached, ``outcome`` aborted."""
    import os
    import signal

    from drake_mfc.cli import main
    from drake_mfc.flight.lab import phases as fly_module

    fleet = _cli_fleet(tmp_path)
    plan = _plan(fleet, tmp_path / "p.mcap", 8)
    capsys.readouterr()
    with _emulator(fleet) as emu:
        started = fly_module.start

        def start_then_kill(f):
            started(f)
            os.kill(emu.pid, signal.SIGKILL)               # the firmware's host gone mid-flight

        monkeypatch.setattr(fly_module, "start", start_then_kill)
        rc = main(["upload", str(plan), "--fleet", str(fleet), "--start", "--json", "--quiet",
                   "--toc-cache", str(tmp_path / "toc")])
    out = capsys.readouterr()
    import json

    d = json.loads(out.out)
    assert rc == 1 and d["ok"] is False
    assert d["stage"] == "trajectory" and d["outcome"] == "aborted"
    fl = d["flight"]
    assert fl["landed"] == "unknown" and fl["told_to_land"] is True and fl["stage"] == "trajectory"
    for n, r in d["drones"].items():
        assert r["landed"] == "unknown", n
        assert "not seen after the landing" in r["landed_why"] and "lost" in r["landed_why"], n
    assert "not seen landed" in out.err or "not seen landed" in out.out


@pytest.mark.long(20)
def test_json_stage_is_the_last_stage_reached(tmp_path, capsys):
    """A finished flight ends at "stopped"/"done" with every drone seen landed; an upload
    refused at connect says "connect"; a refused pre-flight says "preflight"."""
    from drake_mfc.cli import main

    fleet = _cli_fleet(tmp_path)
    plan = tmp_path / "p.mcap"
    assert main(["plan", str(ROOT / "diagrams/moving_gaussian_flight.yaml"), "--epochs", "4", "--no-check",
                 "--quiet", "--fleet", str(fleet), "--out", str(plan)]) == 0
    capsys.readouterr()
    common = ["--fleet", str(fleet), "--json", "--quiet", "--toc-cache", str(tmp_path / "toc"), "--emulate"]
    assert main(["upload", str(plan), "--start", *common]) == 0
    d = _json(capsys)
    assert d["stage"] == "stopped" and d["outcome"] == "done" and d["flight"]["landed"] is True
    assert all(r["landed"] is True and r["landed_why"] == "" for r in d["drones"].values())
    assert main(["upload", str(plan), *common]) == 0
    d = _json(capsys)
    assert d["stage"] == "setup" and "flight" not in d


# -- what the firmware has decides what is checked ------------------------------------
def test_firmware_without_power_management_is_refused_unless_the_fleet_file_says_so(plan3, tmp_path):
    """Software in the loop has no pm log group: set-up names the missing variable
    and the fleet file's way to say there is no battery; with it, the drone flies
    with its battery unwatched and the report says so."""
    fleet = small_fleet(tmp_path)
    b, rep, links = _upload(plan3, fleet, without_logs=("pm",))
    assert not rep.ok and rep.stage == "connect"
    why = rep.results["cf01"].failure
    assert "no log variable pm.vbat" in why and "robot_types.cf21.battery.monitored: false" in why
    fleet = small_fleet(tmp_path, type_extra={"battery": {"monitored": False}})
    b, rep, links = _upload(plan3, fleet, without_logs=("pm",))
    assert rep.ok, rep.failures
    for n in fleet.names:
        r = rep.results[n]
        assert r.vbat is None and not r.battery_watched
        assert any("battery not watched" in x for x in r.notes)
    fl = fly_plan(plan3, links, fleet, FAST, backend=b, log=lambda m: None)
    assert fl.ok and all(len(s) and np.isnan(s[:, 4]).all() for s in fl.samples.values())
    # a firmware that has it is still watched, whatever the fleet file says
    b, rep, links = _upload(plan3, fleet)
    assert rep.ok and all(r.battery_watched and r.vbat > 3.7 for r in rep.results.values())


def test_battery_monitored_must_be_a_boolean(tmp_path):
    from drake_mfc.core.errors import ConfigError

    with pytest.raises(ConfigError, match="battery.monitored"):
        small_fleet(tmp_path, type_extra={"battery": {"monitored": "no"}})


def test_old_protocol_firmware_arms_over_the_platform_port_and_flies(plan3, tmp_path):
    """CRTP protocol 7 (no supervisor port): arming goes as cflib sends it to such
    firmware, unanswered; the supervisor's state confirms it and the flight flies."""
    fleet = small_fleet(tmp_path)
    b, rep, links = _upload(plan3, fleet, protocol_version=7)
    assert rep.ok, rep.failures
    assert all(r.protocol == 7 for r in rep.results.values())
    assert fly_plan(plan3, links, fleet, FAST, backend=b, log=lambda m: None).ok
    assert all(any(e.kind == "arming_request" and e.data["success"] for e in b[n].events) for n in fleet.names)


@pytest.mark.long(20)
def test_old_protocol_is_named_once_in_the_tools_words_over_cflib(tmp_path, capsys):
    """Over stock cflib, against the emulator speaking protocol 7 without power
    management: no cflib warning text reaches the console; one note names the
    protocol; the JSON says the battery was not watched."""
    import warnings

    from drake_mfc.cli import main

    d = yaml.safe_load(_cli_fleet(tmp_path).read_text())
    d["robot_types"]["cf21"]["battery"] = {"monitored": False}
    fleet = tmp_path / "fleet_sitl.yaml"
    fleet.write_text(yaml.safe_dump(d, sort_keys=False))
    plan = _plan(fleet, tmp_path / "p.mcap", 4)
    capsys.readouterr()
    with _emulator(fleet, "--no-pm", "--protocol-version", "7"), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        rc = main(["upload", str(plan), "--fleet", str(fleet), "--start", "--json", "--quiet",
                   "--toc-cache", str(tmp_path / "toc")])
    out = capsys.readouterr()
    doc = __import__("json").loads(out.out)
    assert rc == 0 and doc["ok"], out.err
    assert not any("Update your Crazyflie firmware" in str(w.message) for w in caught)
    assert "Update your Crazyflie firmware" not in out.err
    assert out.err.count("speak CRTP protocol 7, older than 12") == 1
    assert all(r["protocol_version"] == 7 and r["battery_watched"] is False for r in doc["drones"].values())
    assert all(v is None for v in doc["flight"]["vbat_min_v"].values())


# -- the host's time is not the drones' -------------------------------------------------
@pytest.mark.long(40)
def test_a_host_stall_is_reported_as_such_and_blames_no_drone(tmp_path, capsys, monkeypatch):
    """The lab's process paused for 1.5 s (SIGSTOP/SIGCONT) mid-trajectory, with
    the emulated drones in a process of their own flying on: the watcher reports a
    host stall, no drone is blamed, the flight goes on, and the flown log (every
    sample at the drone's own time stamp) shows no tracking spike."""
    import json
    import os

    from drake_mfc.cli import main
    from drake_mfc.flight.lab import phases as fly_module

    fleet = _cli_fleet(tmp_path)
    plan = _plan(fleet, tmp_path / "p.mcap", 12)
    capsys.readouterr()
    pauser = []
    with _emulator(fleet):
        started = fly_module.start

        def start_then_stall(f):
            started(f)
            pauser.append(subprocess.Popen(["sh", "-c", f"sleep 1; kill -STOP {os.getpid()}; sleep 1.5; "
                                                        f"kill -CONT {os.getpid()}"]))

        monkeypatch.setattr(fly_module, "start", start_then_stall)
        try:
            rc = main(["upload", str(plan), "--fleet", str(fleet), "--start", "--json", "--quiet",
                       "--toc-cache", str(tmp_path / "toc")])
        finally:
            for p in pauser:
                p.wait(10)
            os.kill(os.getpid(), __import__("signal").SIGCONT)      # never leave this process stopped
    out = capsys.readouterr()
    d = json.loads(out.out)
    fl = d["flight"]
    assert rc == 0 and d["ok"] and fl["faults"] == {}, out.err
    assert len(fl["host_stalls"]) == 1 and 1.3 < fl["host_stalls"][0]["s"] < 3.0
    assert fl["host_stalls"][0]["phase"] == "trajectory"
    assert "host stall: the watcher ran" in out.err and "no drone is judged" in out.err
    # a sample read 1.5 s late at 0.1-0.3 m/s would have shown as 0.15-0.45 m off the plan by its arrival
    assert all(v < 0.03 for v in fl["tracking_error_max_m"].values()), fl["tracking_error_max_m"]
    assert fl["landed"] is True


# -- plans pass at the defaults ------------------------------------------------------------
@pytest.mark.long(60)
@pytest.mark.parametrize("n", [30, 50])
def test_fleet_n_then_plan_at_the_defaults_passes(tmp_path, capsys, n):
    """The fleet 'drake-mfc fleet' lays out, emulated (one start packet a link: the
    budget's largest start allowance), then 'drake-mfc plan' with no option but the
    files: the default repulsion does not close the budget, so plan raises it
    itself, says so, and writes a plan whose every check passes."""
    import json

    from drake_mfc.cli import main

    fleet, arena = tmp_path / "fleet.yaml", tmp_path / "arena.yaml"
    assert main(["fleet", str(n), "--radios", str(-(-n // 15)), "--emulated", "--out", str(fleet),
                 "--arena-out", str(arena)]) == 0
    capsys.readouterr()
    out = tmp_path / "p.mcap"
    rc = main(["plan", "--fleet", str(fleet), "--arena", str(arena), "--out", str(out), "--json"])
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    assert rc == 0 and d["ok"] and out.is_file() and out.with_suffix(".png").is_file(), cap.err
    assert all(m["ok"] for k, m in d["margins"].items() if isinstance(m, dict) and "ok" in m)
    search = d["c_rep_search"]
    assert search[0] == {"c_rep": 0.03, "outcome": "separation fails"} and search[-1]["outcome"] == "passes"
    assert d["c_rep"] > 0.03 and d["c_rep"] == search[-1]["c_rep"]
    full = [s for s in search if "pieces only" not in s["outcome"]]
    assert len(full) == 2                                   # about two plans' time: two full plans
    assert f"c_rep = {d['c_rep']:.4g} chosen: the default 0.03 does not close the separation budget" in cap.err
    # a repulsion given is flown as given, or refused with what to change
    rc = main(["plan", "--fleet", str(fleet), "--arena", str(arena), "--out", str(tmp_path / "q.mcap"),
               "--c-rep", "0.03", "--no-check"])
    err = capsys.readouterr().err
    assert rc == 2 and "separation budget is short by" in err and "leave --c-rep out" in err


def test_telemetry_is_timed_by_the_drones_stamps():
    """A sample read late keeps the time its drone measured it at; the offset is the
    least-delayed sample's; the 24-bit millisecond stamp unwraps."""
    from drake_mfc.flight.lab.radio import STAMP_WRAP_MS, Telemetry

    class Clock:
        t = 100.0

        def monotonic(self):
            return self.t

    clock = Clock()
    tel = Telemetry(["x"], clock)
    tel.recording = True
    for host, stamp in ((100.0, 5000), (100.06, 5050), (101.6, 5100), (101.61, 5150)):   # a 1.5-s host stall
        clock.t = host
        tel.on_data(stamp, {"x": stamp}, None)
    assert tel.offset == pytest.approx(95.0)                       # 100.0 - 5.000 s: the least delayed
    assert [round(t, 3) for t, _ in tel.timed_history()] == [100.0, 100.05, 100.1, 100.15]
    assert tel.t_latest == pytest.approx(100.15) and tel.t_arrival == pytest.approx(101.61)
    clock.t = 101.7
    assert tel.age() == pytest.approx(1.55)                        # since it was measured, not since it came
    # the firmware's stamp wraps at 2^24 ms (4.66 h): time goes on
    w = Telemetry(["x"], clock)
    w.recording = True
    for host, stamp in ((0.0, STAMP_WRAP_MS - 20), (0.02, STAMP_WRAP_MS - 1), (0.05, 10)):
        clock.t = host
        w.on_data(stamp, {"x": 0}, None)
    t = [x for x, _ in w.timed_history()]
    assert t[2] - t[1] == pytest.approx(0.011) and t[1] > t[0]
