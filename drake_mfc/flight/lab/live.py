"""A live view of a lab flight for Foxglove: a Foxglove WebSocket server
(``foxglove-sdk``) on a local port that publishes, while the drones fly, the
topics and messages of the flown log (:func:`..formats.planfile.write_flown`):

- ``/<name>/pose``: ``geometry_msgs/msg/PoseStamped``, each drone's estimate at
  the log rate (frame ``world``);
- ``/<name>/path``: ``nav_msgs/msg/Path``, its planned path (sent to each
  viewer when it subscribes, and again every few seconds);
- ``/<name>/battery``: ``std_msgs/msg/Float32``, ``pm.vbat`` (V);
- ``/flight/events``: ``std_msgs/msg/String``, each step of the sequence and
  every fault, as the command prints them.

All in ROS 2 CDR with the same schemas as the MCAP files, so Foxglove's 3D
panel draws the swarm as it flies with the shipped layout
(``flight/foxglove_layout.json``), which opens the flown MCAP as well. Live
messages carry the wall-clock time; the flown log's are from each drone's
trajectory start.

    view = LiveView(plan, links, port=8765).start()   # Foxglove: open connection, ws://127.0.0.1:8765
    view.event("armed")
    ...
    view.close()
"""
from __future__ import annotations

import threading
import time

from ...core.errors import ConfigError
from ...common.ros_msgs import (EVENTS, FLOAT32, FLOAT32_DEF, PATH, PATH_DEF, POSE_STAMPED, POSE_STAMPED_DEF, STRING,
                         STRING_DEF, path_msg, pose_stamped)
from ..formats.planfile import FRAME, planned_path
#: seconds between re-sends of the planned paths
PATH_EVERY_S = 5.0


def _encoder(name: str, text: str):
    from mcap_ros2._dynamic import serialize_dynamic

    return serialize_dynamic(name, text)[name]


class LiveView:
    """Publishes the flight to Foxglove while it flies (see the module's docstring);
    ``rate_hz``: how often each drone's latest pose and battery are sent."""

    def __init__(self, plan, links: dict | None = None, port: int = 8765, host: str = "127.0.0.1",
                 rate_hz: float = 20.0):
        if not 0 <= int(port) <= 65535:
            raise ConfigError("--live", port, "a TCP port 0-65535 (0: any free one)")
        #: the drones' links, by name (may be given after :meth:`start`, once connected)
        self.plan, self.links = plan, dict(links or {})
        self.names = list(plan.names)
        self.host, self.port, self.period = host, int(port), 1.0 / float(rate_hz)
        self.sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server = None
        self._last: dict[str, float] = {}
        self._resend: set[str] = set()
        self._lock = threading.Lock()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self) -> "LiveView":
        import foxglove

        view = self

        class Listener(foxglove.ServerListener):     # every hook the server calls exists (its no-ops)
            """A viewer that subscribes to a path gets it again; the SDK calls the other hooks
            (on_unsubscribe, ...) too, so the listener is the SDK's own class."""

            def on_subscribe(self, _client, channel) -> None:
                if channel.topic.endswith("/path"):
                    with view._lock:
                        view._resend.add(channel.topic.strip("/").split("/")[0])

        try:
            self._server = foxglove.start_server(name="drake-mfc", host=self.host, port=self.port,
                                                 server_listener=Listener())
        except Exception as e:                                   # noqa: BLE001 -- the SDK's own error types
            raise ConfigError("--live", self.port, f"a free TCP port on {self.host} ({e})") from None
        self.port = self._server.port
        enc = {n: _encoder(n, t) for n, t in ((POSE_STAMPED, POSE_STAMPED_DEF), (PATH, PATH_DEF),
                                                (FLOAT32, FLOAT32_DEF), (STRING, STRING_DEF))}
        schemas = {n: foxglove.Schema(name=n, encoding="ros2msg", data=t.encode())
                   for n, t in ((POSE_STAMPED, POSE_STAMPED_DEF), (PATH, PATH_DEF), (FLOAT32, FLOAT32_DEF),
                                (STRING, STRING_DEF))}

        def channel(topic, kind):
            return foxglove.Channel(topic, schema=schemas[kind], message_encoding="cdr"), enc[kind]

        self._pose = {n: channel(f"/{n}/pose", POSE_STAMPED) for n in self.names}
        self._path = {n: channel(f"/{n}/path", PATH) for n in self.names}
        self._battery = {n: channel(f"/{n}/battery", FLOAT32) for n in self.names}
        self._events = channel(EVENTS, STRING)
        self._paths = {n: planned_path(self.plan.polys[n]) for n in self.names}
        self._send_paths()
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()
        return self

    def _log(self, ch, msg, ns: int | None = None) -> None:
        channel, encode = ch
        channel.log(encode(msg), log_time=ns if ns is not None else time.time_ns())
        with self._lock:
            self.sent += 1

    def _send_paths(self, names=None) -> None:
        ns = time.time_ns()
        for n in self.names if names is None else names:
            if n in self._path:
                self._log(self._path[n], path_msg(ns, FRAME, self._paths[n]), ns)
        if names is None:
            self._paths_at = time.monotonic()

    def event(self, text: str) -> None:
        """One line on ``/flight/events``."""
        if self._server is not None:
            self._log(self._events, {"data": str(text)})

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.publish()
            except Exception:                                    # noqa: BLE001 -- a view never stops a flight
                pass

    def publish(self) -> None:
        """Each drone's newest pose and battery, where newer than the last sent."""
        ns = time.time_ns()
        for n in self.names:
            link = self.links.get(n)
            tel = link.telemetry.get("pose") if link is not None else None
            if tel is None or tel.count == 0 or self._last.get(n) == tel.t_latest:
                continue
            s = tel.get()
            self._last[n] = tel.t_latest
            self._log(self._pose[n], pose_stamped(ns, FRAME, s["stateEstimate.x"], s["stateEstimate.y"],
                                                  s["stateEstimate.z"]), ns)
            if "pm.vbat" in s:                           # unwatched where the firmware has no power management
                self._log(self._battery[n], {"data": float(s["pm.vbat"])}, ns)
        with self._lock:
            fresh, self._resend = self._resend, set()
        if time.monotonic() - self._paths_at > PATH_EVERY_S:
            self._send_paths()
        elif fresh:
            self._send_paths(sorted(fresh))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if self._server is not None:
            self._server.stop()
            self._server = None


def foxglove_layout(names: list[str]) -> dict:
    """A Foxglove layout for these drones' topics (the live view's and the flown log's):
    a 3D panel of every pose and planned path in ``world`` over a grid, each
    battery plotted, and the flight's events. ``flight/foxglove_layout.json`` is
    this for the shipped fleet (import it in Foxglove: Layouts > Import)."""
    topics = {}
    for n in names:
        topics[f"/{n}/path"] = {"visible": True, "lineWidth": 0.02}
        topics[f"/{n}/pose"] = {"visible": True, "type": "axis", "axisScale": 0.15}
    return {
        "configById": {
            "3D!drake-mfc": {
                "cameraState": {"distance": 9.0, "perspective": True, "phi": 55.0, "thetaOffset": 45.0,
                                "target": [0, 0, 0], "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                                "fovy": 45, "near": 0.01, "far": 5000},
                "followMode": "follow-none", "followTf": FRAME, "scene": {}, "transforms": {}, "topics": topics,
                "layers": {"grid": {"visible": True, "frameLocked": True, "label": "Grid", "instanceId": "grid",
                                    "layerId": "foxglove.Grid", "frameId": FRAME, "size": 10, "divisions": 20,
                                    "lineWidth": 1, "color": "#248eff", "position": [0, 0, 0],
                                    "rotation": [0, 0, 0], "order": 1}},
                "publish": {"type": "point", "poseTopic": "/move_base_simple/goal", "pointTopic": "/clicked_point",
                            "poseEstimateTopic": "/initialpose", "poseEstimateXDeviation": 0.5,
                            "poseEstimateYDeviation": 0.5, "poseEstimateThetaDeviation": 0.26179939},
                "imageMode": {}},
            "Plot!battery": {
                "title": "battery (V)",
                "paths": [{"value": f"/{n}/battery.data", "enabled": True, "timestampMethod": "receiveTime",
                           "label": n} for n in names],
                "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
                "showPlotValuesInLegend": True, "isSynced": True, "xAxisVal": "timestamp"},
            "RawMessages!events": {"topicPath": EVENTS, "diffEnabled": False, "diffMethod": "custom",
                                   "diffTopicPath": "", "showFullMessageForDiff": False, "expansion": "all"},
        },
        "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
        "layout": {"direction": "row", "splitPercentage": 65, "first": "3D!drake-mfc",
                   "second": {"direction": "column", "splitPercentage": 55, "first": "Plot!battery",
                              "second": "RawMessages!events"}},
    }
