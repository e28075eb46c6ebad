"""irmap export --rosbag: a finished session as a rosbag2 (MCAP) bag, read back by rosbags (an independent reader and
CDR deserializer) and compared, message by message, with the session's scan log and map files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.typesys import Stores, get_typestore

from irmap.framework.cli import main
from irmap.framework.launcher import launch
from irmap.framework.manifest import load_manifest
from irmap.framework.mapping.occupancy import load_npz
from irmap.framework.mapping.robot import shipped_robot
from irmap.framework.scanlog import read_scan_log
from irmap.learners_onnx.evaluate import build_manifest
from irmap.plugins import ros2_wire as wire

REPO = Path(__file__).resolve().parents[2]
STORE = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    manifest = build_manifest(str(REPO / "deploy" / "worlds" / "demo.yaml"), 2.0, 1, [])
    path = d / "manifest.yaml"
    path.write_text(yaml.safe_dump(manifest))
    assert launch(load_manifest(path), d / "out") == 0
    return d / "out"


@pytest.mark.parametrize("ros_type", ["nav_msgs/msg/Odometry", "nav_msgs/msg/OccupancyGrid", "sensor_msgs/msg/Range",
                                      "tf2_msgs/msg/TFMessage"])
def test_the_schemas_are_rosbags_message_definitions(ros_type):
    assert wire.msgdef(ros_type) == STORE.generate_msgdef(ros_type, ros_version=2)[0]


def test_a_session_exported_is_every_scan_and_map_as_ros2_reads_them(session, tmp_path, capsys):
    bag = tmp_path / "drive"
    assert main(["export", str(session), "--rosbag", str(bag), "--json", "--quiet"]) == 0
    counts = json.loads(capsys.readouterr().out)["topics"]
    scans = list(read_scan_log(session / "scans.irlog"))
    robot = shipped_robot()
    assert len(scans) == 125 and [s.seq for s in scans] == list(range(125))
    per_scan = {"/odom": 125, "/tf": 125, **{f"/ir/{n}": 125 for n in robot.ir_names}}
    assert counts == {"/tf_static": 1, **per_scan, "/irmap/classic/map": 1}
    got: dict[str, list] = {}
    with Reader(bag) as reader:  # rosbags: metadata.yaml, the MCAP's records and the CDR, read its own way
        assert {c.topic: c.msgtype for c in reader.connections}["/ir/ds0"] == "sensor_msgs/msg/Range"
        # the offered QoS, parsed by rosbags: the map and /tf_static latched (transient local, depth 1), the rest
        # volatile at rclcpp's default depth; reliable, automatic liveliness, no deadline or lifespan
        forever = QosTime(2147483647, 4294967295)
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        for topic, profiles in qos.items():
            latched = topic in ("/irmap/classic/map", "/tf_static")
            assert profiles == [Qos(QosHistory.KEEP_LAST, 1 if latched else 10, QosReliability.RELIABLE,
                                    QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE, forever,
                                    forever, QosLiveliness.AUTOMATIC, forever, False)], topic
        for conn, t_ns, raw in reader.messages():
            got.setdefault(conn.topic, []).append((t_ns, STORE.deserialize_cdr(raw, conn.msgtype)))
        assert reader.message_count == sum(counts.values())
    assert {k: len(v) for k, v in got.items()} == counts
    for (t_ns, odom), scan in zip(got["/odom"], scans):
        assert t_ns == round(scan.t * 1e9) and (odom.header.stamp.sec, odom.header.stamp.nanosec) == wire.stamp(scan.t)
        assert (odom.pose.pose.position.x, odom.pose.pose.position.y) == (scan.pose_odom[0], scan.pose_odom[1])
        assert 2 * math.atan2(odom.pose.pose.orientation.z, odom.pose.pose.orientation.w) == pytest.approx(
            scan.pose_odom[2])
    # each range is the lookup table's inversion of the raw reading, +inf where nothing is in range
    want = robot.range_from_value(np.stack([s.ir for s in scans]))
    ds3 = robot.ir_names.index("ds3")
    ranges = np.array([m.range for _, m in got["/ir/ds3"]])
    near = want[:, ds3] < robot.ir_max_range
    assert np.allclose(ranges[near], want[near, ds3], atol=1e-6) and np.all(np.isinf(ranges[~near]))
    assert got["/ir/ds3"][0][1].header.frame_id == "ds3" and got["/ir/ds3"][0][1].radiation_type == 1
    static = got["/tf_static"][0][1].transforms
    assert [s.child_frame_id for s in static] == list(robot.ir_names)
    assert static[ds3].transform.translation.x == pytest.approx(robot.ir_poses[ds3, 0])
    # /tf: map -> odom -> base_link puts the robot at its true pose
    last = got["/tf"][-1][1].transforms
    drift = (last[0].transform.translation.x, last[0].transform.translation.y,
             2 * math.atan2(last[0].transform.rotation.z, last[0].transform.rotation.w))
    base = (last[1].transform.translation.x, last[1].transform.translation.y,
            2 * math.atan2(last[1].transform.rotation.z, last[1].transform.rotation.w))
    assert wire.compose(drift, base) == pytest.approx(tuple(scans[-1].pose_true), abs=1e-9)
    # the map: the session's file, trinary, where the file says
    final = load_npz(session / "maps" / "classic.npz")
    grid = got["/irmap/classic/map"][0][1]
    assert (grid.info.width, grid.info.height) == final.logodds.shape[::-1]
    assert np.array_equal(np.asarray(grid.data).reshape(final.logodds.shape),
                          wire.occupancy_values(final.logodds, final.observed))


def test_what_cannot_be_exported_is_said(session, tmp_path, capsys):
    assert main(["export", str(tmp_path), "--rosbag", str(tmp_path / "bag")]) == 2
    assert "scans.irlog is missing" in capsys.readouterr().err
    (tmp_path / "taken").mkdir()
    assert main(["export", str(session), "--rosbag", str(tmp_path / "taken")]) == 2
    assert "exists: a bag is written to a new folder" in capsys.readouterr().err


def test_two_robots_every_other_step_and_snapshots_export_with_ros_names_and_their_scans_times(tmp_path, capsys):
    """Two robots (per-robot topics and frames, each robot's own maps), a scan every other step (a scan's time is
    not seq x 16 ms), each robot's map snapshot after 40 scans (stamped with scan 39's time)."""
    out = tmp_path / "out"
    m = load_manifest(REPO / "deploy" / "two_robots.yaml",
                      ["sim.duration_s=2", "sim.publish_every=2", "grid.maps_after=[40]", "grid.learners=[classic]",
                       "sim.consumers=[classic_a,classic_b,grid]", "sim.wait_for=[]"],
                      only=["sim", "classic_a", "classic_b", "grid"])
    assert launch(m, out) == 0
    assert main(["export", str(out), "--rosbag", str(tmp_path / "bag"), "--json", "--quiet"]) == 0
    counts = json.loads(capsys.readouterr().out)["topics"]
    scans = list(read_scan_log(out / "scans.irlog"))
    assert len(scans) == 2 * 63 and next(s.t for s in scans if s.seq == 1) == pytest.approx(3 * 0.016)
    assert counts["/k3a/odom"] == counts["/k3b/odom"] == 63 and counts["/k3a/tf_static"] == 1
    assert {t for t in counts if t.endswith("/map")} >= {"/irmap/classic/map", "/k3a/irmap/classic/map",
                                                          "/k3b/irmap/classic/map"}
    t39 = next(s.t for s in scans if s.seq == 39)
    with Reader(tmp_path / "bag") as reader:
        stamps = [t for c, t, _ in reader.messages() if c.topic == "/k3a/irmap/classic/map"]
        frames = {STORE.deserialize_cdr(raw, c.msgtype).header.frame_id for c, _, raw in reader.messages()
                  if c.topic == "/k3b/ir/ds0"}
    assert sorted(stamps) == [round(t39 * 1e9), round(max(s.t for s in scans) * 1e9)]
    assert frames == {"k3b/ds0"}


def test_a_bag_imported_back_is_the_drive_and_the_classic_model_maps_it_to_the_bit(session, tmp_path, capsys):
    """export, then import-bag: poses and times as logged, each IR reading the table's forward reading of its range
    (the logged value where the table holds it, the last row's where nothing was in range); replayed, the classic
    model (which reads ranges) makes the session's map bit for bit."""
    bag, log = tmp_path / "bag", tmp_path / "back.irlog"
    assert main(["export", str(session), "--rosbag", str(bag), "--quiet"]) == 0
    assert main(["import-bag", str(bag), "--out", str(log), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["scans"] == 125
    a, b = list(read_scan_log(session / "scans.irlog")), list(read_scan_log(log))
    robot = shipped_robot()
    table = robot.ir_lookup
    assert [s.seq for s in b] == [s.seq for s in a] and all(abs(x.t - y.t) < 1e-9 for x, y in zip(a, b))
    # positions as sent; the heading through its quaternion and back, to the last bits of a double
    assert max(np.abs(x.pose_odom - y.pose_odom).max() for x, y in zip(a, b)) < 1e-12
    assert max(np.abs(x.pose_true - y.pose_true).max() for x, y in zip(a, b)) < 1e-12
    ia, ib = np.stack([s.ir for s in a]).astype(float), np.stack([s.ir for s in b]).astype(float)
    held = (ia <= table[0, 1]) & (robot.range_from_value(ia) < robot.ir_max_range)
    assert held.mean() > 0.3 and np.allclose(ib[held], ia[held], rtol=1e-6)
    far = robot.range_from_value(ia) >= robot.ir_max_range
    assert far.any() and np.all(ib[far] == table[-1, 1])
    manifest = build_manifest(str(REPO / "deploy" / "worlds" / "demo.yaml"), 2.0, 1, [])
    del manifest["nodes"]["sim"]["config"]["duration_s"]
    manifest["nodes"]["sim"]["config"]["replay"] = str(log)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(manifest))
    assert launch(load_manifest(path), tmp_path / "again") == 0
    with np.load(session / "maps" / "classic.npz") as x, np.load(tmp_path / "again" / "maps" / "classic.npz") as y:
        assert all(np.array_equal(x[k], y[k]) for k in x.files)


def test_a_folder_that_is_not_a_bag_is_said(tmp_path, capsys):
    assert main(["import-bag", str(tmp_path), "--out", str(tmp_path / "x.irlog")]) == 2
    assert "not a rosbag2 folder (no metadata.yaml)" in capsys.readouterr().err
