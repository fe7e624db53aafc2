"""A snapshot of what a reshaping must not change: every command's ``--help`` and
what the README's main job writes (the default plan's pieces, checks, margins and
printed report, default seed), as one JSON document.

    python scripts/behaviour_snapshot.py --out /tmp/after.json
    PYTHONPATH=/path/to/old/checkout python scripts/behaviour_snapshot.py --out /tmp/before.json
    python scripts/behaviour_snapshot.py --compare /tmp/before.json /tmp/after.json

Run it from each checkout's root (``PYTHONPATH`` picks the package), then ``--compare``:
it prints each difference and exits 1 if there is one. Timings in the report
(the plan's and its closed-loop check's seconds) are blanked; everything else must match byte for byte.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MPLBACKEND": "Agg", "COLUMNS": "100"}
    return subprocess.run([sys.executable, "-m", "drake_mfc", *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=900)


def helps(cwd: Path) -> dict[str, str]:
    from drake_mfc.cli import COMMANDS

    out = {"drake-mfc": _run(["--help"], cwd).stdout}
    for c in COMMANDS:
        out[c] = _run([c, "--help"], cwd).stdout
    return out


def main_job_plan(cwd: Path) -> dict:
    """``drake-mfc plan`` on the built-in defaults, into a scratch folder."""
    try:
        from drake_mfc.flight.formats.planfile import read_plan
    except ImportError:                      # a checkout from before flight/ was split
        from drake_mfc.flight.planfile import read_plan

    with tempfile.TemporaryDirectory() as tmp:
        plan = Path(tmp) / "plan.mcap"
        r = _run(["plan", "--out", str(plan)], cwd)
        # the two wall-clock figures: the plan's time and the closed-loop check's
        report = re.sub(r"(swarm units\); |take-off to landing, )\d+(\.\d+)? s", r"\1<t> s",
                        r.stdout.replace(str(plan.with_suffix(".png")), "PLAN.png").replace(str(plan), "PLAN"))
        doc = {"returncode": r.returncode, "report": report}
        if r.returncode == 0:
            p = read_plan(plan)
            doc["metadata"] = {k: v for k, v in p.metadata.items() if k not in ("versions", "created")}
            margins = json.loads(doc["metadata"].get("margins", "{}"))
            if isinstance(margins.get("closed_loop"), dict):
                margins["closed_loop"]["seconds"] = "<t>"          # the check's wall time
            doc["metadata"]["margins"] = margins
            doc["images_sha256"] = {n: hashlib.sha256(p.images[n]).hexdigest() for n in p.names}
            doc["png_bytes"] = plan.with_suffix(".png").stat().st_size > 0
    return doc


def compare(a: dict, b: dict, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        diffs = [f"{path}/{k}: only in {'first' if k in a else 'second'}" for k in sorted(set(a) ^ set(b))]
        for k in sorted(set(a) & set(b)):
            diffs += compare(a[k], b[k], f"{path}/{k}")
        return diffs
    return [] if a == b else [f"{path}: {a!r:.300} != {b!r:.300}"]


def cli() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, help="write the snapshot here (JSON)")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"), help="compare two snapshots")
    ap.add_argument("--no-plan", action="store_true", help="only the --help texts (seconds instead of a minute)")
    a = ap.parse_args()
    if a.compare:
        diffs = compare(*(json.loads(p.read_text()) for p in a.compare))
        print("\n".join(diffs) if diffs else "identical")
        return 1 if diffs else 0
    if not a.out:
        ap.error("--out FILE or --compare BEFORE AFTER")
    doc = {"help": helps(Path.cwd())}
    if not a.no_plan:
        doc["plan"] = main_job_plan(Path.cwd())
    tmp = a.out.with_name(a.out.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True))
    tmp.replace(a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
