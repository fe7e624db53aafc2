"""``--json`` on plan, check, upload and evaluate (issue 34, section 4): one JSON
document on stdout and nothing else there, the report on stderr, exit codes kept;
an error (exit 2) still ends in a document with ``ok: false``."""
import json
from pathlib import Path

import pytest
import yaml
from conftest import free_udp_block

from drake_mfc.cli import main

ROOT = Path(__file__).resolve().parents[2]
MG = str(ROOT / "diagrams/moving_gaussian_flight.yaml")


def doc_of(capsys) -> dict:
    out = capsys.readouterr().out
    d = json.loads(out)                      # the whole of stdout is one document
    assert d["schema"].startswith("drake-mfc.") and d["schema"].endswith("/1")
    return d


def test_evaluate_json_has_the_metrics_and_the_score(tmp_path, capsys):
    rc = main(["evaluate", str(ROOT / "diagrams/aggregation.yaml"), "--episodes", "2", "--agents", "20", "--quiet",
               "--score", "--json", "--out", str(tmp_path / "ev")])
    d = doc_of(capsys)
    assert rc == 0 and d["ok"] and d["schema"] == "drake-mfc.evaluate/1"
    assert d["metrics"] == json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert 0.5 < d["score"]["value"] < 1.2 and "N = 300" in d["score"]["how"]
    rc = main(["evaluate", str(ROOT / "diagrams/aggregation.yaml"), "--policy", "policies/formation", "--json",
               "--quiet", "--out", str(tmp_path / "x")])
    d = doc_of(capsys)
    assert rc == 2 and d["ok"] is False and "formation" in d["error"]


def test_evaluate_prints_trainings_score(capsys, tmp_path):
    """The same number training logs for the policy (its Scorer, N = 300, 20 episodes)."""
    from drake_mfc.learn.score import EVAL_EPISODES, Scorer
    from drake_mfc.env.resolve import resolve_controller
    from drake_mfc.scenario import Scenario

    s = Scenario.load(ROOT / "diagrams/aggregation.yaml")
    _, want = Scorer(s, EVAL_EPISODES).controller_score(lambda env: resolve_controller(s.policy, env))
    assert main(["evaluate", str(ROOT / "diagrams/aggregation.yaml"), "--episodes", "1", "--agents", "10", "--quiet",
                 "--score", "--out", str(tmp_path / "ev")]) == 0
    assert f"score {want:.3f} of the oracle" in capsys.readouterr().out


@pytest.mark.long(12)
def test_plan_and_check_json_have_every_check_with_its_margin(tmp_path, capsys):
    out = tmp_path / "p.mcap"
    rc = main(["plan", MG, "--epochs", "6", "--json", "--quiet", "--out", str(out)])
    d = doc_of(capsys)
    assert rc == 0 and d["ok"] and d["plan"] == str(out) and len(d["drones"]) == 10
    m = d["margins"]
    for name in ("memory", "fit_error", "speed", "acceleration", "jerk", "bounds", "separation", "tracking", "motors",
                 "tilt", "flown_separation", "separation_budget"):
        assert set(m[name]) == {"value", "limit", "where", "t", "ok"} and m[name]["ok"], name
    assert m["budget"]["remaining_m"] >= m["budget"]["required_m"] and len(m["closed_loop"]["drones"]) == 10
    rc = main(["check", str(out), "--json"])
    c = doc_of(capsys)
    assert rc == 0 and c["ok"] and c["margins"]["separation"] == m["separation"]
    # refused: exit 2, and the document still has the margins and names the failure
    tight = tmp_path / "arena.yaml"
    tight.write_text(yaml.safe_dump({"j_max": 1.0}))
    rc = main(["plan", MG, "--epochs", "6", "--json", "--quiet", "--no-check", "--arena", str(tight),
               "--out", str(tmp_path / "q.mcap")])
    f = doc_of(capsys)
    assert rc == 2 and f["ok"] is False and "check" in f["error"] and f["report"]
    assert f["margins"]["jerk"]["ok"] is False and f["margins"]["jerk"]["limit"] == 1.0
    assert not (tmp_path / "q.mcap").exists()


def _short_flight(tmp_path, capsys):
    """The default fleet on free loopback ports and a 4-epoch plan for it: (fleet dict, fleet file, plan file)."""
    base = free_udp_block(10)
    doc = yaml.safe_load((ROOT / "flight/crazyflies.yaml").read_text())
    for i, n in enumerate(sorted(doc["robots"])):
        doc["robots"][n]["uri"] = f"udp://127.0.0.1:{base + i}"
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump(doc))
    plan = tmp_path / "p.mcap"
    assert main(["plan", MG, "--epochs", "4", "--no-check", "--quiet", "--fleet", str(fleet), "--out", str(plan)]) == 0
    capsys.readouterr()
    return doc, fleet, plan


@pytest.mark.long(25)
def test_upload_json_has_each_drones_upload_and_flight(tmp_path, capsys):
    doc, fleet, plan = _short_flight(tmp_path, capsys)
    rc = main(["upload", str(plan), "--fleet", str(fleet), "--emulate", "--start", "--json", "--quiet",
               "--toc-cache", str(tmp_path / "toc")])
    d = doc_of(capsys)
    assert rc == 0 and d["ok"] and d["emulated"] and d["failures"] == {}
    assert set(d["drones"]) == set(doc["robots"]) and all(r["ok"] and r["pieces"] > 0 for r in d["drones"].values())
    fl = d["flight"]
    assert fl["ok"] and fl["landed"] and fl["faults"] == {} and fl["flown"].endswith(".flown.mcap")
    assert all(v is not None and v < 0.1 for v in fl["tracking_error_max_m"].values())
    # the flown log holds what the live view publishes: poses, batteries, planned paths, the flight's events
    from mcap_ros2.decoder import DecoderFactory
    from mcap.reader import make_reader

    seen: dict = {}
    with open(fl["flown"], "rb") as f:
        for _s, ch, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            seen.setdefault(ch.topic, []).append(msg)
    assert set(seen) == {f"/{n}/{k}" for n in doc["robots"] for k in ("pose", "battery", "path")} | {"/flight/events"}
    assert any(m.data.startswith("armed") for m in seen["/flight/events"])
    assert all(3.0 < m.data < 4.3 for n in doc["robots"] for m in seen[f"/{n}/battery"])
    assert len(seen["/cf01/battery"]) == len(seen["/cf01/pose"]) > 10


@pytest.mark.long(40)
def test_upload_rehearse_runs_the_sequence_motors_off_and_says_what_it_skipped(tmp_path, capsys):
    """``upload --emulate --start --rehearse`` over stock cflib: the override is
    undone on each drone, the log is PLAN.rehearsal.mcap (the flown log is not
    touched), and the JSON says tracking was not checked (with a live view on
    any free port, whose address it gives); --rehearse or --live without
    --start is refused. (What the drones do: tests/flight/test_rehearsal.py.)"""
    from mcap.reader import make_reader

    doc, fleet, plan = _short_flight(tmp_path, capsys)
    assert main(["upload", str(plan), "--fleet", str(fleet), "--rehearse"]) == 2
    assert "--rehearse" in capsys.readouterr().err
    assert main(["upload", str(plan), "--fleet", str(fleet), "--live"]) == 2
    assert "--live" in capsys.readouterr().err
    rc = main(["upload", str(plan), "--fleet", str(fleet), "--emulate", "--start", "--rehearse", "--json", "--quiet",
               "--toc-cache", str(tmp_path / "toc"), "--live", "0"])
    d = doc_of(capsys)
    assert rc == 0 and d["ok"], d
    # the live view ran beside it (any free port): its address, and what it published with nobody watching
    assert d["live"]["url"].startswith("ws://127.0.0.1:") and d["live"]["messages_sent"] > 0
    fl = d["flight"]
    reh = fl["rehearsal"]
    assert fl["ok"] and fl["faults"] == {} and fl["flown"].endswith(".rehearsal.mcap")
    assert reh["motors_held_off"] and not reh["tracking_checked"] and not reh["trajectory_shortened"]
    assert sorted(reh["override_undone"]) == sorted(doc["robots"]) and reh["override_not_undone"] == {}
    assert all(v is None for v in fl["tracking_error_max_m"].values())
    assert not (tmp_path / "p.flown.mcap").exists()
    meta = {m.name: m.metadata for m in make_reader(open(fl["flown"], "rb")).iter_metadata()}
    assert json.loads(meta["drake_mfc_flown"]["rehearsal"])["motors_held_off"] is True
