"""The Foxglove live view (``upload --start --live``): a Foxglove WebSocket
server publishing the flown log's topics while the drones fly, read here by a
client speaking the Foxglove WebSocket protocol (as the Foxglove app does), and
the shipped layout naming only topics that exist."""
import json
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic

from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.formats.planfile import planned_path, read_plan, write_plan
from drake_mfc.flight.lab.phases import fly_plan
from drake_mfc.flight.lab.live import LiveView, foxglove_layout
from drake_mfc.flight.lab.upload import upload
from drake_mfc.flight.planning.plan import make_plan
from drake_mfc.flight.twin.backend import TwinBackend
from drake_mfc.scenario import Scenario

websockets_sync = pytest.importorskip("websockets.sync.client")

ROOT = Path(__file__).resolve().parents[2]
FLEET = Fleet.load(ROOT / "flight/crazyflies.yaml")
FAST = Arena.load(ROOT / "flight/arena.yaml").merged(
    {"takeoff": {"duration": 1.0}, "landing": {"duration": 1.0}, "closed_loop": {"enabled": False}})


class Viewer:
    """A Foxglove WebSocket client: subscribes to every advertised channel and
    decodes each message with the channel's own ROS 2 schema."""

    def __init__(self, url: str):
        self._cm = websockets_sync.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                           open_timeout=5)
        self.ws = self._cm.__enter__()
        self.channels, self.messages, self.lock = {}, [], threading.Lock()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                frame = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        decoders = generate_dynamic(ch["schemaName"], ch["schema"])
                        with self.lock:
                            self.channels[ch["id"]] = (ch["topic"], ch["encoding"], ch["schemaEncoding"],
                                                       decoders[ch["schemaName"]])
                        subs.append({"id": ch["id"], "channelId": ch["id"]})
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif frame[0] == 0x01:                                # message data
                sub, _log_time = struct.unpack_from("<IQ", frame, 1)
                with self.lock:
                    topic, _enc, _senc, decode = self.channels[sub]
                    self.messages.append((topic, decode(frame[13:])))

    def topics(self, prefix=""):
        with self.lock:
            return [(t, m) for t, m in self.messages if t.startswith(prefix)]

    def close(self):
        self._stop.set()
        self.thread.join(timeout=2)
        self._cm.__exit__(None, None, None)


@pytest.fixture(scope="module")
def short_plan(tmp_path_factory):
    p = tmp_path_factory.mktemp("live") / "short.mcap"
    write_plan(make_plan(Scenario.load(ROOT / "diagrams/moving_gaussian_flight.yaml"), FAST, FLEET, epochs=4), p)
    return read_plan(p)


def _wait(cond, seconds=5.0):
    t_end = time.monotonic() + seconds
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.02)
    return cond()


def test_the_live_view_publishes_the_flown_logs_topics_as_the_swarm_flies(short_plan):
    view = LiveView(short_plan, port=0).start()
    viewer = Viewer(view.url)
    try:
        names = FLEET.names
        assert _wait(lambda: len(viewer.channels) == 3 * len(names) + 1)
        advertised = {t: (e, s) for t, e, s, _ in viewer.channels.values()}
        assert set(advertised) == {f"/{n}/{k}" for n in names for k in ("pose", "path", "battery")} | {
            "/flight/events"}
        assert all(e == "cdr" and s == "ros2msg" for e, s in advertised.values())
        # a viewer that subscribes gets every planned path, as the plan file holds it
        assert _wait(lambda: len(viewer.topics("/cf")) >= len(names))
        for n in names:
            (_, path), = [(t, m) for t, m in viewer.topics(f"/{n}/path")][:1]
            want = np.array([p[1:] for p in planned_path(short_plan.polys[n])])
            got = np.array([[q.pose.position.x, q.pose.position.y, q.pose.position.z] for q in path.poses])
            assert got.shape == want.shape and np.allclose(got, want) and path.header.frame_id == "world"
        b = TwinBackend(FLEET)
        rep, links = upload(short_plan, FLEET, arena=FAST, preflight=True, keep_links=True, progress=False,
                            backend=b)
        assert rep.ok, rep.failures
        view.links.update(links)
        # the twin flies faster than real time: slow its clock's steps to the wall's so the view sees them
        b.clock.add(lambda now, dt: time.sleep(dt * 0.5))
        fl = fly_plan(short_plan, links, FLEET, FAST, backend=b, log=view.event)
        assert fl.ok
        assert _wait(lambda: any(m.data.startswith("armed") for _, m in viewer.topics("/flight/events")))
        events = [m.data for _, m in viewer.topics("/flight/events")]
        assert any(e.startswith("take off") for e in events) and any(e.startswith("started") for e in events)
        for n in names:
            poses = [m for _, m in viewer.topics(f"/{n}/pose")]
            batteries = [m.data for _, m in viewer.topics(f"/{n}/battery")]
            assert len(poses) >= 5 and batteries and all(3.0 < v < 4.3 for v in batteries), n
            top = max(p.pose.position.z for p in poses)
            assert top > 0.5 * FAST.takeoff.height, n                 # seen in the air
    finally:
        viewer.close()
        view.close()


def test_a_taken_port_is_refused_naming_the_option():
    from drake_mfc.core.errors import ConfigError

    view = LiveView(read_plan_stub(), port=0).start()
    try:
        with pytest.raises(ConfigError, match="--live"):
            LiveView(read_plan_stub(), port=view.port).start()
    finally:
        view.close()
    with pytest.raises(ConfigError, match="--live"):
        LiveView(read_plan_stub(), port=70000)


def read_plan_stub():
    class P:
        names = []
        polys = {}
    return P()


def test_the_shipped_layout_is_the_fleets_and_names_only_published_topics():
    shipped = json.loads((ROOT / "flight/foxglove_layout.json").read_text())
    assert shipped == foxglove_layout(FLEET.names)
    published = {f"/{n}/{k}" for n in FLEET.names for k in ("pose", "path", "battery")} | {"/flight/events"}
    cfg = shipped["configById"]
    named = set(cfg["3D!drake-mfc"]["topics"]) | {p["value"].split(".")[0] for p in cfg["Plot!battery"]["paths"]} \
        | {cfg["RawMessages!events"]["topicPath"]}
    assert named == published
