"""Plan files: MCAP (ROS 2 CDR) written atomically, read back with CRC checks.

Per drone ``<name>`` (the fleet's robot name):

- ``/<name>/pose``: ``geometry_msgs/msg/PoseStamped`` in arena metres, frame
  ``world``, at ``POSE_RATE`` Hz, evaluated from the pieces the drone flies;
- ``/<name>/path``: one ``nav_msgs/msg/Path`` (log time 0) with the whole path at 10 Hz;
- ``/<name>/trajectory``: ``crazyflie_interfaces/msg/TrajectoryPolynomialPiece``
  (Crazyswarm2), one message per piece, log time = the piece's start;
- attachment ``<name>.csv``: the pieces in Crazyswarm's ``uav_trajectories`` CSV;
- attachment ``<name>.traj`` (compressed plans): the trajectory-memory image
  in the firmware's compressed format, byte for byte what is uploaded (the
  pieces above are what the firmware rebuilds from it).

Metadata ``drake_mfc_plan``: scenario (YAML), seed, epochs, arena and fleet
(YAML), versions, the checks' margins (JSON), the robots in order and a
SHA-256 of each drone's trajectory-memory image, ``trajectory_format``
(``poly4d`` or ``compressed``) and why. Log times are integer
nanoseconds from the plan's start.
"""
from __future__ import annotations

import hashlib
import io
import json
import struct
import zlib
from dataclasses import dataclass, field
from importlib import metadata as _md
from pathlib import Path

import numpy as np
import yaml

from ...core.errors import DrakeMfcError
from ...common.io import atomic_open
from ...common.ros_msgs import (EVENTS, encode_pose_stamped, FLOAT32, FLOAT32_DEF, PATH, PATH_DEF, POSE_STAMPED, POSE_STAMPED_DEF, STRING,
                         STRING_DEF, TRAJECTORY_PIECE, TRAJECTORY_PIECE_DEF, duration_msg, path_msg, pose_stamped)
from ..planning.plan import Plan
from ..planning.poly import NCOEF, PiecewisePoly

FRAME = "world"
POSE_RATE = 20.0
PATH_RATE = 10.0
META = "drake_mfc_plan"


class PlanFileError(DrakeMfcError, ValueError):
    """A plan file is missing, corrupt, truncated or not a drake-mfc plan."""


def _versions() -> dict:
    out = {}
    for pkg in ("drake-mfc", "drake", "cflib", "mcap", "mcap-ros2-support", "numpy", "torch"):
        try:
            out[pkg] = _md.version(pkg)
        except _md.PackageNotFoundError:
            out[pkg] = None
    return out


def _sha(image: bytes) -> str:
    return hashlib.sha256(image).hexdigest()


def _ros2_writer(f):
    """mcap-ros2-support's Writer, with the data-section CRC on (its constructor
    leaves it off), so a reader can check every byte of the file."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter
    from mcap_ros2.writer import Writer, _library_identifier

    class _Writer(Writer):
        def __init__(self, output):
            self._writer = McapWriter(output=output, chunk_size=1024 * 1024, compression=CompressionType.ZSTD,
                                      enable_crcs=True, enable_data_crcs=True)
            self._encoders = {}
            self._channel_ids = {}
            self._writer.start(profile="ros2", library=_library_identifier())
            self._finished = False

        def register_msgdef(self, datatype_name, msgdef_text):
            schema = super().register_msgdef(datatype_name, msgdef_text)
            if datatype_name == POSE_STAMPED:                 # the same bytes, 15x faster (ros_msgs)
                self._encoders[schema.id] = encode_pose_stamped
            return schema

    return _Writer(f)


def check_crcs(data: bytes, name: str = "plan") -> None:
    """The MCAP's magic, footer and data-section CRC (every byte before the
    summary); raises :class:`PlanFileError` on a truncated or altered file."""
    magic = b"\x89MCAP0\r\n"
    if len(data) < 2 * len(magic) + 29 + 13 or not data.startswith(magic) or not data.endswith(magic):
        raise PlanFileError(f"{name}: truncated or not an MCAP file (magic bytes missing)")
    op, length, summary_start, _, _ = struct.unpack("<BQQQI", data[-len(magic) - 29:-len(magic)])
    if op != 0x02 or length != 20 or not 0 < summary_start < len(data):
        raise PlanFileError(f"{name}: corrupt MCAP footer")
    de = summary_start - 13
    if de < 0 or data[de] != 0x0F:
        raise PlanFileError(f"{name}: corrupt MCAP (no data-end record before the summary)")
    (crc,) = struct.unpack("<I", data[de + 9:de + 13])
    if crc and zlib.crc32(data[:de]) != crc:
        raise PlanFileError(f"{name}: corrupt plan file (data-section CRC mismatch)")


def write_plan(plan: Plan, path: str | Path) -> None:
    """Write the plan's MCAP atomically (a temporary file renamed into place)."""

    metadata = {
        "scenario": yaml.safe_dump(plan.scenario.to_dict(), sort_keys=False),
        "scenario_name": plan.scenario.name or plan.scenario.task, "seed": str(plan.seed),
        "epochs": str(plan.epochs), "duration_s": repr(plan.duration),
        "arena": yaml.safe_dump(plan.arena.to_dict(), sort_keys=False),
        "arena_file": plan.arena.source, "fleet": yaml.safe_dump(plan.fleet.to_dict(), sort_keys=False),
        "fleet_file": plan.fleet.source, "robots": json.dumps(plan.names),
        "versions": json.dumps(_versions()), "margins": json.dumps(plan.margins),
        "episode_return": repr(plan.episode_return), "frame_id": FRAME,
        "pieces_sha256": json.dumps({n: _sha(im) for n, im in zip(plan.names, plan.images)}),
        "trajectory_format": plan.trajectory_format, "format_reason": plan.format_reason,
        "controller": json.dumps(plan.controller),
    }
    with atomic_open(path, "wb") as f:
        w = _ros2_writer(f)
        s_pose = w.register_msgdef(POSE_STAMPED, POSE_STAMPED_DEF)
        s_path = w.register_msgdef(PATH, PATH_DEF)
        s_traj = w.register_msgdef(TRAJECTORY_PIECE, TRAJECTORY_PIECE_DEF)
        w.add_metadata(META, metadata)
        dur = plan.duration
        tp = np.linspace(0.0, dur, int(np.ceil(dur * POSE_RATE)) + 1)
        for name, poly in zip(plan.names, plan.polys):
            w.write_message(f"/{name}/path", s_path, path_msg(0, FRAME, planned_path(poly, dur)),
                            log_time=0, publish_time=0)
            for k, (start, d) in enumerate(zip(poly.starts, poly.durations)):
                ns = int(round(start * 1e9))
                c = poly.coeffs[k]
                w.write_message(f"/{name}/trajectory", s_traj,
                                {"poly_x": [float(v) for v in c[0]], "poly_y": [float(v) for v in c[1]],
                                 "poly_z": [float(v) for v in c[2]], "poly_yaw": [float(v) for v in c[3]],
                                 "duration": duration_msg(d)}, log_time=ns, publish_time=ns, sequence=k)
            for k, (t, p) in enumerate(zip(tp, poly.evaluate(tp)[:, :3])):
                ns = int(round(t * 1e9))
                w.write_message(f"/{name}/pose", s_pose, pose_stamped(ns, FRAME, *p), log_time=ns,
                                publish_time=ns, sequence=k)
        for name, poly, image in zip(plan.names, plan.polys, plan.images):
            w.add_attachment(0, 0, f"{name}.csv", "text/csv", poly.to_csv().encode())
            if plan.trajectory_format == "compressed":
                w.add_attachment(0, 0, f"{name}.traj", "application/octet-stream", image)
        w.finish()


def write_flown(plan_meta: dict, names: list[str], samples: dict, path, metadata: dict, polys: dict | None = None,
                events: list[str] = ()) -> None:
    """The flown log as an MCAP beside the plan: per drone ``/<name>/pose``
    (``geometry_msgs/msg/PoseStamped``, the plan's schema, frame and time base:
    nanoseconds from that drone's trajectory start; samples before it, during
    take-off, are left out) and ``/<name>/battery`` (``std_msgs/msg/Float32``,
    V, the same instants), with ``polys`` its planned ``/<name>/path``
    (``nav_msgs/msg/Path``, as in the plan) and ``events`` on ``/flight/events``
    (``std_msgs/msg/String``: the sequence's steps and faults, at time 0);
    metadata ``drake_mfc_flown`` with the plan's scenario and seed, the start
    and every fault. The live view (:mod:`..lab.live`) publishes the same topics."""
    with atomic_open(path, "wb") as f:
        w = _ros2_writer(f)
        s_pose = w.register_msgdef(POSE_STAMPED, POSE_STAMPED_DEF)
        s_bat = w.register_msgdef(FLOAT32, FLOAT32_DEF)
        w.add_metadata("drake_mfc_flown", {"scenario_name": plan_meta.get("scenario_name", ""),
                                            "seed": plan_meta.get("seed", ""), "robots": json.dumps(names),
                                            "frame_id": FRAME, **{k: str(v) for k, v in metadata.items()}})
        if events:
            s_str = w.register_msgdef(STRING, STRING_DEF)
            for k, text in enumerate(events):
                w.write_message(EVENTS, s_str, {"data": str(text)}, log_time=0, publish_time=0, sequence=k)
        if polys:
            s_path = w.register_msgdef(PATH, PATH_DEF)
            for name in names:
                if name in polys:
                    w.write_message(f"/{name}/path", s_path, path_msg(0, FRAME, planned_path(polys[name])),
                                    log_time=0, publish_time=0)
        for name in names:
            s = samples.get(name)
            if s is None:
                continue
            k = 0
            for row in s:
                if row[0] < 0:
                    continue
                ns = int(round(row[0] * 1e9))
                w.write_message(f"/{name}/pose", s_pose, pose_stamped(ns, FRAME, *row[1:4]), log_time=ns,
                                publish_time=ns, sequence=k)
                w.write_message(f"/{name}/battery", s_bat, {"data": float(row[4])}, log_time=ns, publish_time=ns,
                                sequence=k)
                k += 1
        w.finish()


def planned_path(poly, duration: float | None = None) -> list[tuple]:
    """``(t_ns, x, y, z)`` of a drone's planned path at the plan file's path rate, over
    ``duration`` (default: the pieces')."""
    duration = poly.duration if duration is None else duration
    t = np.linspace(0.0, duration, int(np.ceil(duration * PATH_RATE)) + 1)
    return [(int(round(s * 1e9)), *p) for s, p in zip(t, poly.evaluate(t)[:, :3])]


@dataclass
class PlanFile:
    """What ``upload`` needs from a plan: the robots in order, their pieces, metadata."""

    names: list[str]
    polys: dict[str, PiecewisePoly]
    metadata: dict[str, str]
    poses: dict[str, np.ndarray]          # [K, 4]: t (s), x, y, z
    images: dict[str, bytes] = field(default_factory=dict)   # the trajectory-memory image per drone
    trajectory_format: str = "poly4d"

    @property
    def margins(self) -> dict:
        return json.loads(self.metadata.get("margins", "{}"))

    @property
    def controller(self) -> dict | None:
        """The on-board controller the plan was checked for (``stabilizer.controller``, its name, the
        gains its check flew), or None for a plan written before plans recorded it."""
        raw = self.metadata.get("controller")
        return json.loads(raw) if raw else None


def read_plan(path: str | Path, with_poses: bool = True) -> PlanFile:
    """Read a plan with CRC checks; a corrupt, truncated or foreign file raises
    :class:`PlanFileError` naming the file and what is wrong."""
    import zstandard
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    p = Path(path)
    if not p.is_file():
        raise PlanFileError(f"{p}: no such plan file (make one with 'drake-mfc plan')")
    data = p.read_bytes()
    check_crcs(data, str(p))
    try:
        with io.BytesIO(data) as f:
            r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            meta = {}
            for m in r.iter_metadata():
                if m.name == META:
                    meta = dict(m.metadata)
            if not meta:
                raise PlanFileError(f"{p}: not a drake-mfc plan (no '{META}' metadata)")
            pieces: dict[str, list] = {}
            poses: dict[str, list] = {}
            # every message is read (and its chunk's CRC checked), not only the ones upload needs
            for schema, channel, message, msg in r.iter_decoded_messages():
                name, kind = channel.topic.strip("/").split("/")
                if kind == "path":
                    continue
                if kind == "trajectory":
                    d = msg.duration.sec + msg.duration.nanosec * 1e-9
                    pieces.setdefault(name, []).append(
                        (message.sequence, d, [list(msg.poly_x), list(msg.poly_y), list(msg.poly_z),
                                               list(msg.poly_yaw)]))
                elif with_poses:
                    q = msg.pose.position
                    poses.setdefault(name, []).append((message.log_time * 1e-9, q.x, q.y, q.z))
            attachments = {a.name: a.data for a in r.iter_attachments()}
    except PlanFileError:
        raise
    except (McapError, ValueError, struct.error, zstandard.ZstdError, KeyError, EOFError, OSError) as e:
        raise PlanFileError(f"{p}: corrupt or truncated plan file ({type(e).__name__}: {e})") from None
    names = json.loads(meta["robots"])
    sha = json.loads(meta.get("pieces_sha256", "{}"))
    fmt = meta.get("trajectory_format", "poly4d")
    if fmt not in ("poly4d", "compressed"):
        raise PlanFileError(f"{p}: unknown trajectory_format {fmt!r} (poly4d or compressed)")
    polys, images = {}, {}
    for n in names:
        rows = sorted(pieces.get(n, []))
        if not rows:
            raise PlanFileError(f"{p}: no /{n}/trajectory pieces")
        if any(len(c) != NCOEF for _, _, cs in rows for c in cs):
            raise PlanFileError(f"{p}: /{n}/trajectory: every polynomial needs {NCOEF} coefficients")
        poly = PiecewisePoly(np.array([d for _, d, _ in rows], dtype=np.float32),
                             np.array([cs for _, _, cs in rows], dtype=np.float32))
        poly = poly.as_float32()
        if fmt == "compressed":
            from ..planning.compressed import CompressedError, decode
            image = attachments.get(f"{n}.traj")
            if image is None:
                raise PlanFileError(f"{p}: compressed plan without the {n}.traj attachment")
            try:
                flown = decode(image)
            except CompressedError as e:
                raise PlanFileError(f"{p}: {n}.traj: {e}") from None
            if flown.pack() != poly.pack():
                raise PlanFileError(f"{p}: {n}.traj and /{n}/trajectory disagree (the pieces are not what the "
                                    "firmware rebuilds from the image)")
        else:
            image = poly.pack()
        if n not in sha:
            raise PlanFileError(f"{p}: no SHA-256 recorded for {n}'s trajectory")
        if _sha(image) != sha[n]:
            raise PlanFileError(f"{p}: {n}'s trajectory does not match its recorded SHA-256 (the file was altered)")
        images[n] = image
        csv = attachments.get(f"{n}.csv")
        if csv is not None and PiecewisePoly.from_csv(csv.decode()).as_float32().pack() != poly.pack():
            raise PlanFileError(f"{p}: {n}.csv attachment and /{n}/trajectory disagree")
        polys[n] = poly
    return PlanFile(names, polys, meta, {k: np.array(sorted(v)) for k, v in poses.items()}, images, fmt)
