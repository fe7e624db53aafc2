"""A plan for a Crazyswarm2 lab: its own server uploads and flies it.

``drake-mfc export PLAN.mcap --crazyswarm2 DIR`` writes

- ``<name>.csv`` per drone: the pieces in the ``uav_trajectories`` CSV that
  ``crazyflie_py.uav_trajectory.Trajectory.loadcsv`` reads (a header row, then
  ``duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7`` a piece);
- ``crazyflies.yaml``: the lab's fleet file cut to exactly the robots in the
  plan (``robots`` with ``enabled``, ``uri``, ``initial_position``, ``type``;
  the ``robot_types`` they use; ``all``), Crazyswarm2's defaults where the
  plan's recorded fleet has none;
- ``fly_plan.py``: take off, upload every trajectory, start them with one
  ``allcfs.startTrajectory`` (Crazyswarm2 broadcasts it), land; run it as
  Crazyswarm2's own examples are run, with its server up.

Crazyswarm2's server uploads Poly4D pieces (31 fit the memory), so a plan
with more pieces is refused here with what to change. The folder is built
under a temporary name and renamed into place: an error leaves nothing.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import yaml

from ...core.errors import DrakeMfcError
from ..timeline import HOVER_BEFORE_LAND, HOVER_BEFORE_START
from ..config import PIECE_BYTES, TRAJECTORY_MEMORY

#: Crazyswarm2's crazyflie/config/crazyflies.yaml defaults, for a plan whose recorded fleet has no types or ``all``
DEFAULT_TYPE = {"motion_capture": {"enabled": True, "marker": "default_single_marker", "dynamics": "default"},
                "big_quad": False, "battery": {"voltage_warning": 3.8, "voltage_critical": 3.7}}
DEFAULT_ALL = {"firmware_logging": {"enabled": False},
               "firmware_params": {"commander": {"enHighLevel": 1}, "stabilizer": {"estimator": 2, "controller": 1},
                                   "locSrv": {"extPosStdDev": 1e-3, "extQuatStdDev": 0.05}},
               "broadcasts": {"num_repeats": 15, "delay_between_repeats_ms": 1}}
TRAJECTORY_ID = 1

SCRIPT = '''#!/usr/bin/env python3
"""Fly {plan} with Crazyswarm2 (written by drake-mfc export).

Start Crazyswarm2's server with the crazyflies.yaml beside this file:

    ros2 launch crazyflie launch.py crazyflies_yaml_file:={yaml_path}

then run this script. It uploads each drone's trajectory ({pieces} Poly4D pieces,
{duration:.1f} s), takes off to {height:g} m in {takeoff:g} s, starts every
trajectory with one broadcast, and lands when they end. Every drone must stand
on its initial_position in crazyflies.yaml: the trajectories are absolute.
"""
from pathlib import Path

from crazyflie_py import Crazyswarm
from crazyflie_py.uav_trajectory import Trajectory

HERE = Path(__file__).resolve().parent
ROBOTS = {robots!r}
TRAJECTORY_ID = {tid}
TAKEOFF_HEIGHT = {height!r}
TAKEOFF_DURATION = {takeoff!r}
HOVER_BEFORE_START = {hover_start!r}
HOVER_BEFORE_LAND = {hover_land!r}
LANDING_HEIGHT = {land_height!r}
LANDING_DURATION = {land!r}


def main():
    swarm = Crazyswarm()
    time_helper = swarm.timeHelper
    allcfs = swarm.allcfs
    missing = [n for n in ROBOTS if n not in allcfs.crazyfliesByName]
    if missing:
        raise SystemExit(f"not in the server's fleet: {{', '.join(missing)}} (launch it with this folder's "
                         "crazyflies.yaml)")
    duration = 0.0
    for name in ROBOTS:
        traj = Trajectory()
        traj.loadcsv(str(HERE / f"{{name}}.csv"))
        allcfs.crazyfliesByName[name].uploadTrajectory(TRAJECTORY_ID, 0, traj)
        duration = max(duration, float(traj.duration))
    allcfs.takeoff(targetHeight=TAKEOFF_HEIGHT, duration=TAKEOFF_DURATION)
    time_helper.sleep(TAKEOFF_DURATION + HOVER_BEFORE_START)
    allcfs.startTrajectory(TRAJECTORY_ID, timescale=1.0, reverse=False, relative=False)
    time_helper.sleep(duration + HOVER_BEFORE_LAND)
    allcfs.land(targetHeight=LANDING_HEIGHT, duration=LANDING_DURATION)
    time_helper.sleep(LANDING_DURATION + 1.0)


if __name__ == "__main__":
    main()
'''


def fleet_yaml(raw: dict, names: list[str]) -> dict:
    """A Crazyswarm2 fleet file of exactly ``names`` (enabled, in plan order), the
    ``robot_types`` they use and ``all``, from the lab's file ``raw``."""
    robots = raw.get("robots") or {}
    missing = [n for n in names if n not in robots]
    if missing:
        raise DrakeMfcError(f"the fleet file has no robot {', '.join(missing)} of the plan")
    out_robots = {}
    for n in names:
        r = dict(robots[n])
        r["enabled"] = True
        out_robots[n] = r
    types_raw = raw.get("robot_types") or {}
    used = sorted({str(r.get("type", "")) for r in out_robots.values()})
    types = {t: types_raw.get(t, DEFAULT_TYPE) for t in used}
    return {"fileversion": raw.get("fileversion", 3), "robots": out_robots, "robot_types": types,
            "all": raw.get("all") or DEFAULT_ALL}


def export_crazyswarm2(pf, raw_fleet: dict, arena, out: Path, plan_path: str = "PLAN.mcap") -> list[Path]:
    """Write the Crazyswarm2 folder ``out`` for plan file ``pf``; returns the files."""
    out = Path(out)
    if out.exists():
        raise DrakeMfcError(f"--crazyswarm2 {out}: the folder exists; give a new one (nothing was written)")
    if not out.parent.is_dir():
        raise DrakeMfcError(f"--crazyswarm2 {out}: the parent folder {out.parent} does not exist")
    cap = TRAJECTORY_MEMORY // PIECE_BYTES
    n = max(pf.polys[k].n_pieces for k in pf.names)
    if n > cap:
        raise DrakeMfcError(
            f"{plan_path} has {n} pieces per drone; Crazyswarm2's server uploads Poly4D pieces, of which the "
            f"memory holds {cap}. Plan at most {cap * arena.epochs_per_piece} epochs (--epochs), or raise "
            f"epochs_per_piece in the arena file, for a Crazyswarm2 lab; 'drake-mfc upload' flies this plan "
            f"in the compressed format (nothing was written)")
    fleet = fleet_yaml(raw_fleet, pf.names)
    duration = max(pf.polys[k].duration for k in pf.names)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        files = []
        for name in pf.names:
            p = tmp / f"{name}.csv"
            p.write_text(pf.polys[name].to_csv())
            files.append(p)
        (tmp / "crazyflies.yaml").write_text(
            f"# Crazyswarm2 fleet for {plan_path}: exactly its {len(pf.names)} robots (drake-mfc export)\n"
            + yaml.safe_dump(fleet, sort_keys=False))
        files.append(tmp / "crazyflies.yaml")
        script = SCRIPT.format(plan=plan_path, yaml_path=str((out / "crazyflies.yaml").resolve()), pieces=n,
                               duration=duration, height=float(arena.takeoff.height),
                               takeoff=float(arena.takeoff.duration), robots=list(pf.names), tid=TRAJECTORY_ID,
                               hover_start=HOVER_BEFORE_START, hover_land=HOVER_BEFORE_LAND,
                               land_height=float(arena.landing.height),
                               land=float(arena.landing.duration))
        (tmp / "fly_plan.py").write_text(script)
        os.chmod(tmp / "fly_plan.py", 0o755)
        files.append(tmp / "fly_plan.py")
        os.chmod(tmp, 0o755)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out / p.name for p in files]


__all__ = ["export_crazyswarm2", "fleet_yaml"]
