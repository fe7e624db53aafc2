"""Exports of a simulated rollout: per-agent trajectories as MCAP (ROS 2 CDR)
and a self-contained Meshcat replay page."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from ..common.io import atomic_open
from ..common.ros_msgs import POSE_STAMPED, POSE_STAMPED_DEF, pose_stamped
from ..scenario import Scenario

FRAME = "world"


def agent_names(n: int) -> list[str]:
    """``agent_000`` .. (zero-padded to the width of n - 1, at least 3 digits)."""
    w = max(3, len(str(n - 1)))
    return [f"agent_{i:0{w}d}" for i in range(n)]


def write_trajectories_mcap(path: str | Path, positions: np.ndarray, scenario: Scenario, seed: int,
                            epoch_s: float | None = None) -> None:
    """Every agent's position at every epoch as ``geometry_msgs/msg/PoseStamped``
    on ``/<agent>/pose`` (z = 0 for 2-D swarms), log and header times in ns from
    the start (epoch k at ``k * epoch_s`` seconds, default the scenario's Delta t);
    the scenario (YAML) and seed are MCAP metadata ``drake_mfc``."""
    from mcap_ros2.writer import Writer

    epoch_s = scenario.avoidance.dt if epoch_s is None else float(epoch_s)
    T1, N, D = positions.shape
    names = agent_names(N)
    with atomic_open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef(POSE_STAMPED, POSE_STAMPED_DEF)
        w.add_metadata("drake_mfc", {"scenario": yaml.safe_dump(scenario.to_dict(), sort_keys=False),
                                     "scenario_name": scenario.name or scenario.task, "seed": str(int(seed)),
                                     "epoch_s": repr(epoch_s), "frame_id": FRAME})
        for k in range(T1):
            ns = int(round(k * epoch_s * 1e9))
            for i, name in enumerate(names):
                p = positions[k, i]
                z = float(p[2]) if D > 2 else 0.0
                w.write_message(f"/{name}/pose", schema, pose_stamped(ns, FRAME, p[0], p[1], z),
                                log_time=ns, publish_time=ns, sequence=k)
        w.finish()


def read_trajectories_mcap(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``({agent: [T+1, 3] positions}, metadata)`` of a trajectories file (for checks and tools)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    meta: dict[str, str] = {}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for m in r.iter_metadata():
            if m.name == "drake_mfc":
                meta = dict(m.metadata)
        for schema, channel, message, msg in r.iter_decoded_messages():
            p = msg.pose.position
            out.setdefault(channel.topic.strip("/").split("/")[0], []).append((message.log_time, p.x, p.y, p.z))
    return {k: np.array([v[1:] for v in sorted(rows)]) for k, rows in out.items()}, meta


def meshcat_html(positions: np.ndarray, scenario: Scenario, epochs_per_s: float = 4.0) -> str:
    """A self-contained Meshcat replay page (Drake's ``Meshcat.StaticHtml()``):
    one sphere per agent over the box X, animated one frame per epoch
    (``epochs_per_s`` epochs per second of replay). The page carries its own
    scripts, so it opens without a network."""
    from pydrake.geometry import Box, Meshcat, MeshcatParams, Rgba, Sphere
    from pydrake.math import RigidTransform

    import logging

    T1, N, D = positions.shape
    drake_log = logging.getLogger("drake")
    level = drake_log.level
    drake_log.setLevel(logging.WARNING)          # no "Meshcat listening ..." line: nobody is served
    try:
        mc = Meshcat(MeshcatParams(host="localhost"))
    finally:
        drake_log.setLevel(level)
    lo, hi = np.array(scenario.space.low, float), np.array(scenario.space.high, float)
    size, centre = hi - lo, (hi + lo) / 2
    if D == 2:
        mc.SetObject("/arena", Box(size[0], size[1], 0.01), Rgba(0.85, 0.85, 0.88, 0.6))
        mc.SetTransform("/arena", RigidTransform([centre[0], centre[1], -0.005]))
    else:
        mc.SetObject("/arena", Box(*size), Rgba(0.85, 0.85, 0.88, 0.15))
        mc.SetTransform("/arena", RigidTransform(centre))
    mc.SetCameraPose([centre[0], centre[1] - 0.9 * size[1], 1.3 * size.max()], [centre[0], centre[1], 0.0])
    radius = float(np.clip(0.3 * size.min() / np.sqrt(max(N, 1)), 0.01, 0.06))
    names = agent_names(N)
    for name in names:
        mc.SetObject(f"/swarm/{name}", Sphere(radius), Rgba(0.12, 0.38, 0.85, 1.0))
    mc.StartRecording(frames_per_second=epochs_per_s, set_visualizations_while_recording=False)
    for k in range(T1):
        t = k / epochs_per_s
        for i, name in enumerate(names):
            p = positions[k, i]
            xyz = [float(p[0]), float(p[1]), float(p[2]) if D > 2 else radius]
            mc.SetTransform(f"/swarm/{name}", RigidTransform(xyz), t)
    mc.StopRecording()
    mc.PublishRecording()
    return mc.StaticHtml()
