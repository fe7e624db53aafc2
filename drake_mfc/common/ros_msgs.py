"""ROS 2 message definitions (concatenated, as rosbag2 stores them) for the MCAP
files drake-mfc writes; the schema name is the ROS type ``pkg/msg/Type``."""
from __future__ import annotations

import struct

SEP = "=" * 80

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_POSE = "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"


def _concat(top: str, deps: list[tuple[str, str]]) -> str:
    parts = [top.rstrip("\n")]
    for name, text in deps:
        parts.append(f"{SEP}\nMSG: {name}\n{text.rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_STAMPED_DEF = _concat("std_msgs/Header header\ngeometry_msgs/Pose pose\n", [
    ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME), ("geometry_msgs/Pose", _POSE),
    ("geometry_msgs/Point", _POINT), ("geometry_msgs/Quaternion", _QUAT)])

PATH = "nav_msgs/msg/Path"
PATH_DEF = _concat("std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n", [
    ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
    ("geometry_msgs/PoseStamped", "std_msgs/Header header\ngeometry_msgs/Pose pose\n"),
    ("geometry_msgs/Pose", _POSE), ("geometry_msgs/Point", _POINT), ("geometry_msgs/Quaternion", _QUAT)])


FLOAT32, FLOAT32_DEF = "std_msgs/msg/Float32", "float32 data\n"
STRING, STRING_DEF = "std_msgs/msg/String", "string data\n"
#: the flight's steps and faults (the flown log and the live view)
EVENTS = "/flight/events"

TRAJECTORY_PIECE = "crazyflie_interfaces/msg/TrajectoryPolynomialPiece"
TRAJECTORY_PIECE_DEF = _concat(
    "float32[] poly_x\nfloat32[] poly_y\nfloat32[] poly_z\nfloat32[] poly_yaw\n"
    "builtin_interfaces/Duration duration\n",
    [("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n")])


def stamp(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def pose_stamped(ns: int, frame: str, x: float, y: float, z: float) -> dict:
    return {"header": {"stamp": stamp(ns), "frame_id": frame},
            "pose": {"position": {"x": float(x), "y": float(y), "z": float(z)},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


def encode_pose_stamped(msg: dict) -> bytes:
    """``geometry_msgs/msg/PoseStamped`` as CDR (little endian, the bytes
    mcap-ros2-support's dynamic encoder writes, pinned equal by the tests) at a
    fraction of its cost: a 100-drone plan file writes 157,200 of them."""
    h, p = msg["header"], msg["pose"]
    frame = h["frame_id"].encode() + b"\0"
    head = struct.pack("<4siII", b"\0\1\0\0", h["stamp"]["sec"], h["stamp"]["nanosec"], len(frame)) + frame
    pad = -(len(head) - 4) % 8                                  # float64s align to 8 past the encapsulation
    pos, q = p["position"], p["orientation"]
    return head + b"\0" * pad + struct.pack("<7d", pos["x"], pos["y"], pos["z"], q["x"], q["y"], q["z"], q["w"])


def duration_msg(seconds: float) -> dict:
    """``builtin_interfaces/Duration`` of a float32 duration, rounded to the nanosecond."""
    ns = int(round(float(seconds) * 1e9))
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def path_msg(ns: int, frame: str, points) -> dict:
    """``nav_msgs/Path`` of ``(t_ns, x, y, z)`` rows."""
    return {"header": {"stamp": stamp(ns), "frame_id": frame},
            "poses": [pose_stamped(int(t), frame, x, y, z) for t, x, y, z in points]}
