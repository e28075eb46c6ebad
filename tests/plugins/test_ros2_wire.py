"""ROS 2 wire formats (plugins/ros2_wire.py) against independent references: the rosbags library's CDR serializer
and RIHS01 type hashes, and the key expressions and liveliness tokens of rmw_zenoh's docs/design.md."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from irmap.framework.mapping.occupancy import FREE_P, OCCUPIED_P
from irmap.plugins import ros2_wire as wire

STORE = get_typestore(Stores.ROS2_JAZZY)
#: verbatim from ros2/rmw_zenoh docs/design.md ("Topic and Service name mapping", "Graph Cache")
def logit(p):
    return np.log(p / (1 - p))


DESIGN_STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
DESIGN_DATA_KEY = f"0/chatter/std_msgs::msg::dds_::String_/{DESIGN_STRING_HASH}"
DESIGN_NODE_TOKEN = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DESIGN_PUB_TOKEN = ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                    f"std_msgs::msg::dds_::String_/{DESIGN_STRING_HASH}/::,7:,:,:,,")


@pytest.mark.parametrize("ros_type", sorted(wire.TYPE_HASHES))
def test_the_type_hashes_are_rosbags_rihs01(ros_type):
    assert wire.TYPE_HASHES[ros_type] == STORE.hash_rihs01(ros_type)


def test_keys_and_tokens_are_those_of_rmw_zenohs_design_document():
    assert wire.data_key(0, "/chatter", "std_msgs/msg/String") == DESIGN_DATA_KEY
    assert wire.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == DESIGN_NODE_TOKEN
    qos = wire.Qos(wire.RELIABLE, wire.VOLATILE, wire.KEEP_LAST, 7)
    assert wire.publisher_token(2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "talker", "/chatter",
                                "std_msgs/msg/String", qos) == DESIGN_PUB_TOKEN
    # map_server's /map (transient local, depth 1) and a namespaced topic
    assert wire.MAP_QOS.chunk() == ":1:,1:,:,:,,"
    assert wire.data_key(0, "/robot1/map", "nav_msgs/msg/OccupancyGrid").startswith(
        "0/robot1/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_8d34")
    tok = wire.publisher_token(0, "ab", 0, 1, "irmap", "/robot1/map", "nav_msgs/msg/OccupancyGrid", wire.MAP_QOS,
                               "/robot1")
    assert "/MP/%/%robot1/irmap/%robot1%map/nav_msgs::msg::dds_::OccupancyGrid_/" in tok


def test_names_rcl_would_refuse_are_refused():
    assert wire.fully_qualified("map", "/robot1") == "/robot1/map"
    assert wire.fully_qualified("/map", "/robot1") == "/map"
    for bad in ("", "/", "map/", "/2map", "/ma p", "a//b"):
        with pytest.raises(wire.RosNameError):
            wire.fully_qualified(bad)
    for bad in ("robot1", "/robot1/", "//"):
        with pytest.raises(wire.RosNameError):
            wire.check_namespace(bad)
    with pytest.raises(wire.RosNameError):
        wire.check_name("my-node")


def test_the_attachment_is_rmw_zenohs_33_bytes():
    gid = bytes(range(16, 32))
    att = wire.attachment(1, 1_700_000_000_123_456_789, gid)
    assert att.hex() == "0100000000000000" + "15cd853dfe9c9717" + "10" + gid.hex()
    assert wire.parse_attachment(att) == (1, 1_700_000_000_123_456_789, gid)
    from zenoh.ext import Int64, z_serialize  # the zenoh-ext serializer rmw_zenoh uses, from zenoh itself
    assert z_serialize((Int64(1), Int64(1_700_000_000_123_456_789), gid)).to_bytes() == att
    with pytest.raises(ValueError):
        wire.attachment(1, 0, b"short")


@pytest.mark.parametrize("frame, shape", [("map", (3, 5)), ("odom_frame_x", (1, 1)), ("", (4, 7))])
def test_an_occupancy_grid_is_byte_for_byte_rosbags_cdr(frame, shape):
    rng = np.random.default_rng(len(frame))
    data = rng.choice(np.array([-1, 0, 100], np.int8), size=shape)
    t, origin = 12.345678901, (-0.025, 1.5)
    ours = wire.occupancy_grid_cdr(t_s=t, frame_id=frame, resolution=0.025, origin_xy=origin, data=data)
    T = STORE.types
    sec, ns = wire.stamp(t)
    stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns)
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=origin[0], y=origin[1], z=0.0),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    msg = T["nav_msgs/msg/OccupancyGrid"](
        header=T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame),
        info=T["nav_msgs/msg/MapMetaData"](map_load_time=stamp, resolution=0.025, width=shape[1], height=shape[0],
                                           origin=pose),
        data=data.reshape(-1))
    assert ours == bytes(STORE.serialize_cdr(msg, "nav_msgs/msg/OccupancyGrid"))
    back = STORE.deserialize_cdr(ours, "nav_msgs/msg/OccupancyGrid")
    assert (back.info.width, back.info.height, back.header.frame_id) == (shape[1], shape[0], frame)
    assert np.array_equal(np.asarray(back.data).reshape(shape), data)


def test_occupancy_values_are_map_servers_trinary_at_the_map_files_thresholds():
    p = np.array([[0.1, FREE_P - 1e-3, 0.5], [OCCUPIED_P + 1e-3, 0.99, 0.99]])
    seen = np.array([[True, True, True], [True, True, False]])
    got = wire.occupancy_values(logit(p), seen)
    assert got.tolist() == [[0, 0, -1], [100, 100, -1]]
    assert wire.occupancy_values(logit(p), seen, mode="scale").tolist() == [[10, 25, 50], [65, 99, -1]]


def _time(t):
    sec, ns = wire.stamp(t)
    return STORE.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns)


def _pose(x, y, yaw):
    T = STORE.types
    qx, qy, qz, qw = wire.yaw_quaternion(yaw)
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))


def test_odometry_and_tf_are_byte_for_byte_rosbags_cdr():
    T = STORE.types
    V3 = T["geometry_msgs/msg/Vector3"]
    pose, vel, t = (0.31, -0.2, 2.5), (0.12, -0.4), 7.016
    ours = wire.odometry_cdr(t_s=t, frame_id="odom", child_frame_id="base_link", pose=pose, velocity=vel)
    msg = T["nav_msgs/msg/Odometry"](
        header=T["std_msgs/msg/Header"](stamp=_time(t), frame_id="odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(*pose), covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V3(x=vel[0], y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=vel[1])),
            covariance=np.zeros(36)))
    assert ours == bytes(STORE.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
    tfs = [(t, "map", "odom", (0.01, 0.02, 0.03)), (t, "odom", "base_link", pose)]
    ours = wire.tf_message_cdr(tfs)
    msg = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](stamp=_time(ts), frame_id=parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=V3(x=x, y=y, z=0.0),
            rotation=T["geometry_msgs/msg/Quaternion"](**dict(zip("xyzw", wire.yaw_quaternion(yaw))))))
        for ts, parent, child, (x, y, yaw) in tfs])
    assert ours == bytes(STORE.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))


def test_planar_poses_compose_and_invert():
    a, b = (1.0, 2.0, 0.5), (-0.3, 0.4, 2.9)
    assert wire.compose(a, wire.inverse(a)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    back = wire.compose(wire.compose(a, b), wire.inverse(b))
    assert back == pytest.approx(a, abs=1e-12)
    assert wire.compose((0.0, 0.0, np.pi / 2), (1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, np.pi / 2))


def test_clock_and_range_are_byte_for_byte_rosbags_cdr():
    T = STORE.types
    assert wire.clock_cdr(3.25) == bytes(STORE.serialize_cdr(T["rosgraph_msgs/msg/Clock"](clock=_time(3.25)),
                                                            "rosgraph_msgs/msg/Clock"))
    ours = wire.range_cdr(t_s=1.5, frame_id="ds3", field_of_view=0.2, min_range=0.0, max_range=0.2, range_m=0.05)
    msg = T["sensor_msgs/msg/Range"](header=T["std_msgs/msg/Header"](stamp=_time(1.5), frame_id="ds3"),
                                     radiation_type=1, field_of_view=0.2, min_range=0.0, max_range=0.2, range=0.05,
                                     variance=0.0)
    assert ours == bytes(STORE.serialize_cdr(msg, "sensor_msgs/msg/Range"))
