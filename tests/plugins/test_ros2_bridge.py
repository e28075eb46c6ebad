"""The ros2_bridge node kind: a session's map on a second Zenoh, as a ROS 2 node on rmw_zenoh sees it.

The ROS side here is what rmw_zenoh runs: a Zenoh router (rmw_zenohd) on a fresh loopback port, and a subscription
as rmw_zenoh declares a transient-local one (zenoh-ext's advanced subscriber with history, on the topic's key);
the samples are decoded by rosbags, an independent CDR implementation."""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from rosbags.typesys import Stores, get_typestore
from zenoh.ext import HistoryConfig, RecoveryConfig, declare_advanced_subscriber

from irmap.framework.bus import free_port
from irmap.framework.errors import ManifestError
from irmap.framework.launcher import launch
from irmap.framework.manifest import load_manifest
from irmap.framework.mapping.occupancy import load_npz
from irmap.learners_onnx.evaluate import build_manifest
from irmap.plugins import ros2_wire as wire

REPO = Path(__file__).resolve().parents[2]
STORE = get_typestore(Stores.ROS2_JAZZY)
GRID = "nav_msgs/msg/OccupancyGrid"


def _conf(**entries) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("timestamping/enabled", "true")
    for k, v in entries.items():
        conf.insert_json5(k.replace("__", "/"), json.dumps(v))
    return conf


class RosSubscription:
    """What rmw_zenoh declares for a reliable transient-local subscription of depth 1."""

    def __init__(self, session: zenoh.Session, key: str):
        self.samples: list[tuple[float, str, bytes, bytes | None]] = []
        self.first = threading.Event()
        self.sub = declare_advanced_subscriber(
            session, key, self._on, history=HistoryConfig(detect_late_publishers=True, max_samples=1),
            recovery=RecoveryConfig(periodic_queries=None, heartbeat=True), subscriber_detection=True)

    def _on(self, s: zenoh.Sample) -> None:
        self.samples.append((time.monotonic(), str(s.key_expr), s.payload.to_bytes(),
                             s.attachment.to_bytes() if s.attachment is not None else None))
        self.first.set()

    def seqs(self) -> list[int]:
        return [wire.parse_attachment(a)[0] for *_, a in self.samples]


@pytest.fixture
def ros_side():
    """rmw_zenohd's part: a router on a fresh loopback port, and a client session of the ROS system."""
    port = free_port()
    router = zenoh.open(_conf(mode="router", listen__endpoints=[f"tcp/127.0.0.1:{port}"]))
    client = zenoh.open(_conf(mode="client", connect__endpoints=[f"tcp/127.0.0.1:{port}"]))
    yield f"tcp/127.0.0.1:{port}", client
    client.close()
    router.close()


def test_a_session_publishes_its_map_as_ros2_sees_it_and_a_late_subscriber_gets_it_at_once(tmp_path, ros_side):
    endpoint, ros = ros_side
    key = wire.data_key(0, "/map", GRID)
    early = RosSubscription(ros, key)
    odom: list[bytes] = []
    tf: list[bytes] = []
    clock: list[bytes] = []
    subs = [ros.declare_subscriber(wire.data_key(0, "/odom", "nav_msgs/msg/Odometry"),
                                   lambda s: odom.append(s.payload.to_bytes())),
            ros.declare_subscriber(wire.data_key(0, "/tf", "tf2_msgs/msg/TFMessage"),
                                   lambda s: tf.append(s.payload.to_bytes())),
            ros.declare_subscriber(wire.data_key(0, "/clock", "rosgraph_msgs/msg/Clock"),
                                   lambda s: clock.append(s.payload.to_bytes()))]
    late: list[RosSubscription] = []
    tokens: list[str] = []
    seen: list[int] = []

    def join_late() -> None:  # once the first map is out: what a late node (RViz opened later) sees
        if early.first.wait(120):
            time.sleep(0.3)
            tokens.extend(str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/0/**", timeout=5) if r.ok)
            seen.append(early.seqs()[-1])  # the newest map out when it joins (the next comes about 1 s later)
            late.append(RosSubscription(ros, key))

    manifest = build_manifest(str(REPO / "deploy" / "worlds" / "demo.yaml"), 6.0, 1, [])
    manifest["nodes"]["sim"]["config"]["realtime"] = True  # a session of some seconds: several live maps
    manifest["nodes"]["ros"] = {"kind": "ros2_bridge", "config": {"maps": {"classic": "/map"},
                                                                  "ros": {"connect": [endpoint]}}}
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(manifest))
    joiner = threading.Thread(target=join_late, daemon=True)
    joiner.start()
    assert launch(load_manifest(path), tmp_path / "out") == 0
    joiner.join(10)
    time.sleep(1.0)

    # every sample: the topic's key, rmw_zenoh's attachment (seq 1, 2, ... and one GID), a CDR OccupancyGrid
    assert len(early.samples) >= 3 and {k for _, k, _, _ in early.samples} == {key}
    assert early.seqs() == list(range(1, len(early.samples) + 1))
    gids = {wire.parse_attachment(a)[2] for *_, a in early.samples}
    assert len(gids) == 1
    # the ROS graph: the node, and its publisher of /map with map_server's QoS
    node = [t for t in tokens if t.endswith("/0/0/NN/%/%/irmap")]
    assert len(node) == 1, tokens
    zid = re.match(r"@ros2_lv/0/([0-9a-f]+)/", node[0]).group(1)
    mp = f"@ros2_lv/0/{zid}/0/1/MP/%/%/irmap/%map/nav_msgs::msg::dds_::OccupancyGrid_/{wire.TYPE_HASHES[GRID]}/:1:,1:,:,:,,"
    assert mp in tokens and gids == {wire.gid_of(mp)}
    # the last one is the session's final map, cell for cell (trinary, unobserved -1), placed where the file says
    final = load_npz(tmp_path / "out" / "maps" / "classic.npz")
    msg = STORE.deserialize_cdr(early.samples[-1][2], GRID)
    assert (msg.header.frame_id, msg.info.width, msg.info.height) == ("map", final.logodds.shape[1],
                                                                      final.logodds.shape[0])
    assert (msg.info.origin.position.x, msg.info.origin.position.y) == pytest.approx(tuple(final.origin))
    assert msg.info.resolution == pytest.approx(final.resolution)
    want = wire.occupancy_values(final.logodds, final.observed)
    assert np.array_equal(np.asarray(msg.data).reshape(want.shape), want)
    assert {0, 100, -1} <= set(np.unique(want).tolist())
    # transient local: the late subscriber's first map is one published before it existed, from the cache
    assert late and late[0].samples, "the late subscriber got nothing"
    assert late[0].seqs()[0] <= seen[0] and late[0].seqs()[-1] == early.seqs()[-1]
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    topics = metrics["ros2"]["ros"]["topics"]
    assert topics["/map"]["published"] == len(early.samples)
    # odometry and /tf at every scan: what the bridge heard of the 375 scans, each once; counts add up
    bridge = metrics["ros2"]["ros"]
    assert bridge["scans_heard"] + metrics["nodes"]["ros"]["dropped"] == metrics["scans_published"] == 375
    assert topics["/odom"]["published"] == bridge["scans_heard"] - bridge["scans_skipped"] and not bridge["scans_skipped"]
    assert len(odom) == len(tf) == len(clock) == topics["/odom"]["published"] == topics["/tf"]["published"] > 300
    assert STORE.deserialize_cdr(clock[-1], "rosgraph_msgs/msg/Clock").clock.sec == 6  # the last scan: 375 x 16 ms
    first = STORE.deserialize_cdr(tf[0], "tf2_msgs/msg/TFMessage").transforms
    assert [(f.header.frame_id, f.child_frame_id) for f in first] == [("map", "odom"), ("odom", "base_link")]
    drift = first[0].transform.translation
    assert abs(drift.x) < 1e-3 and abs(drift.y) < 1e-3  # odometry starts at the true pose: no drift yet
    last = STORE.deserialize_cdr(odom[-1], "nav_msgs/msg/Odometry")
    last_tf = STORE.deserialize_cdr(tf[-1], "tf2_msgs/msg/TFMessage").transforms[1].transform.translation
    assert (last.header.frame_id, last.child_frame_id) == ("odom", "base_link")
    assert (last.pose.pose.position.x, last.pose.pose.position.y) == (last_tf.x, last_tf.y)
    assert 0 < abs(last.twist.twist.linear.x) < 0.5  # the Khepera III's wheels: under 0.5 m/s
    for sub in subs:
        sub.undeclare()


def test_a_topic_ros_would_refuse_is_a_manifest_error_naming_the_field(tmp_path):
    manifest = build_manifest(str(REPO / "deploy" / "worlds" / "demo.yaml"), 1.0, 1, [])
    manifest["nodes"]["ros"] = {"kind": "ros2_bridge", "config": {"maps": {"classic": "/ma p"}}}
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(manifest))
    with pytest.raises(ManifestError) as err:
        load_manifest(path)
    text = str(err.value)
    assert "ros" in text and "maps.classic" in text and "not a ROS 2 topic name" in text


def test_a_router_that_is_not_there_is_said_with_what_to_start():
    from irmap.framework.errors import BusError
    from irmap.plugins.ros2_bridge import RosSide, open_ros_side

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there: the client tries for 10 s, then says so
    with pytest.raises(BusError) as err:
        open_ros_side(RosSide(connect=[endpoint]))
    assert f"cannot reach the ROS 2 system's Zenoh router at {endpoint}" in str(err.value)
    assert "rmw_zenohd" in str(err.value)
