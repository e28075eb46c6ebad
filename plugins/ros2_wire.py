"""ROS 2 on Zenoh, as rmw_zenoh speaks it: key expressions, liveliness tokens, attachments and CDR (issue #14).

What a ROS 2 node running ``rmw_zenoh_cpp`` expects of a publisher, written from
ros2/rmw_zenoh's ``docs/design.md`` and its sources (``liveliness_utils.cpp``,
``attachment_helpers.cpp``, ``rmw_publisher_data.cpp``; the formats of rmw_zenoh
0.2.4 and later on Jazzy, 0.6.0 and later on Rolling, and Kilted's). docs/interop.md
says the same for people, with the sources. Nothing here opens a session: the
node kind :mod:`plugins.ros2_bridge` does.

- **Data key**: ``<domain>/<topic without its leading slash>/<pkg>::msg::dds_::<Name>_/<type hash>``;
  the topic's inner slashes are kept (``/robot1/map`` is ``0/robot1/map/...``).
- **Liveliness tokens** (what makes ``ros2 node list`` and ``ros2 topic list`` see it): a node's
  ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node name>`` and a
  publisher's ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node name>/
  <topic>/<type>/<hash>/<qos>``, every name "mangled" (each ``/`` written ``%``).
- **QoS chunk**: ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
  <liveliness>,<lease s>,<ns>``, each value left empty where it is rmw_zenoh's default (reliable,
  volatile, keep last, depth 42, infinite durations, automatic liveliness).
- **Attachment** of every sample (rmw_zenoh drops a sample without one): the zenoh-ext serialization
  of (int64 sequence number from 1, int64 source timestamp in ns since the epoch, 16-byte GID), i.e.
  ``<q`` ``<q`` then ``0x10`` (the array's LEB128 length) then the 16 bytes: 33 bytes.
- **Payload**: CDR, little-endian, with its 4-byte encapsulation header ``00 01 00 00``; every
  primitive aligned to its size (8 at most) from the end of the header (XCDR1, as Fast DDS and
  rmw_zenoh's serializer write it).

The type hashes are REP 2011's RIHS01 of the Jazzy message definitions (the same for Humble's
definitions through Rolling's), computed with the ``rosbags`` library; ``tests/plugins/test_ros2_wire.py``
checks them and every byte of the CDR against ``rosbags``, and the keys and tokens against the examples
of rmw_zenoh's design document.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass

import numpy as np

#: the liveliness tokens' admin space (``liveliness_utils.cpp`` ``ADMIN_SPACE``)
ADMIN_SPACE = "@ros2_lv"
#: a ``/`` in a name inside a liveliness token (``SLASH_REPLACEMENT``)
SLASH_REPLACEMENT = "%"
#: CDR little-endian encapsulation (``CDR_LE``): the first 4 bytes of every payload
CDR_LE_HEADER = b"\x00\x01\x00\x00"
#: rmw_zenoh's default QoS (``qos.cpp``): a token leaves these values out
DEFAULT_DEPTH = 42
#: RMW enums (``rmw/types.h``)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
#: RIHS01 type hashes (REP 2011) of the messages irmap publishes, from the Jazzy definitions
TYPE_HASHES = {
    "nav_msgs/msg/OccupancyGrid": "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "rosgraph_msgs/msg/Clock": "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
    "sensor_msgs/msg/Range": "RIHS01_b42b62562e93cbfe9d42b82fe5994dfa3d63d7d5c90a317981703f7388adff3a",
}
#: occupancy values of nav_msgs/msg/OccupancyGrid: 0 free .. 100 occupied, -1 unknown
ROS_FREE, ROS_OCCUPIED, ROS_UNKNOWN = 0, 100, -1

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class RosNameError(ValueError):
    """A ROS 2 name (topic, namespace, node) that rcl would refuse."""


def check_name(name: str) -> str:
    """A node's base name: letters, digits and ``_``, not starting with a digit (rcl's rule)."""
    if not _NAME.match(name):
        raise RosNameError(f"{name!r} is not a ROS 2 node name: letters, digits and _, not starting with a digit")
    return name


def fully_qualified(name: str, namespace: str = "/") -> str:
    """A topic name resolved against a namespace, as rcl resolves it: ``map`` in ``/robot1`` is ``/robot1/map``,
    ``/map`` stays ``/map``. Tokens are letters, digits and ``_`` (``~`` and substitutions are not supported)."""
    full = name if name.startswith("/") else namespace.rstrip("/") + "/" + name
    parts = full.split("/")[1:]
    if not parts or any(not _NAME.match(p) for p in parts):
        raise RosNameError(f"{name!r} (in namespace {namespace!r}) is not a ROS 2 topic name: tokens of letters, "
                           "digits and _ separated by /, e.g. /map or robot1/map")
    return full


def check_namespace(namespace: str) -> str:
    if namespace != "/" and (not namespace.startswith("/") or namespace.endswith("/")
                             or any(not _NAME.match(p) for p in namespace.split("/")[1:])):
        raise RosNameError(f"{namespace!r} is not a ROS 2 namespace: / or /token[/token...], e.g. /robot1")
    return namespace


def dds_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/OccupancyGrid`` -> ``nav_msgs::msg::dds_::OccupancyGrid_`` (``type_support_common.hpp``)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    return name.replace("/", SLASH_REPLACEMENT)


def data_key(domain_id: int, topic: str, ros_type: str, type_hash: str | None = None) -> str:
    """The key expression of a topic's samples (``TopicInfo``): ``0/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_...``."""
    stripped = topic[1:] if topic.startswith("/") else topic
    stripped = stripped[:-1] if stripped.endswith("/") else stripped
    return f"{domain_id}/{stripped}/{dds_type_name(ros_type)}/{type_hash or TYPE_HASHES[ros_type]}"


@dataclass(frozen=True)
class Qos:
    """The QoS a publisher announces in its token."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = DEFAULT_DEPTH

    def chunk(self) -> str:
        """``qos_to_keyexpr``: defaults left empty; deadline, lifespan and liveliness are always the defaults here."""
        rel = "" if self.reliability == RELIABLE else str(self.reliability)
        dur = "" if self.durability == VOLATILE else str(self.durability)
        hist = "" if self.history == KEEP_LAST else str(self.history)
        depth = "" if self.depth == DEFAULT_DEPTH else str(self.depth)
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


#: a latched map, as nav2's map_server publishes /map: reliable, transient local, keep last 1
MAP_QOS = Qos(RELIABLE, TRANSIENT_LOCAL, KEEP_LAST, 1)


def node_token(domain_id: int, zid: str, node_id: int, name: str, namespace: str = "/", enclave: str = "/") -> str:
    """A node's liveliness token (entity kind ``NN``: its own id twice)."""
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/{mangle(namespace)}/"
            f"{check_name(name)}")


def publisher_token(domain_id: int, zid: str, node_id: int, entity_id: int, node: str, topic: str, ros_type: str,
                    qos: Qos, namespace: str = "/", enclave: str = "/", type_hash: str | None = None) -> str:
    """A publisher's liveliness token (entity kind ``MP``); ``topic`` fully qualified."""
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/MP/{mangle(enclave)}/{mangle(namespace)}/"
            f"{check_name(node)}/{mangle(topic)}/{dds_type_name(ros_type)}/{type_hash or TYPE_HASHES[ros_type]}/"
            f"{qos.chunk()}")


def gid_of(token: str) -> bytes:
    """A publisher's 16-byte GID, from its token. rmw_zenoh takes XXH3-128 of the token; any 16 bytes unique to the
    publisher do (subscribers only compare them), so this is BLAKE2b-128, from the standard library."""
    return hashlib.blake2b(token.encode(), digest_size=16).digest()


def attachment(seq: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's 33-byte attachment (``AttachmentData::serialize_to_zbytes``)."""
    if len(gid) != 16:
        raise ValueError(f"a GID is 16 bytes, not {len(gid)}")
    return struct.pack("<qq", seq, source_timestamp_ns) + b"\x10" + gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an attachment; ValueError if it is not one."""
    if len(data) != 33 or data[16] != 0x10:
        raise ValueError(f"not an rmw_zenoh attachment: {len(data)} bytes")
    seq, ts = struct.unpack_from("<qq", data)
    return seq, ts, bytes(data[17:])


class CdrWriter:
    """XCDR1 little-endian, as ROS 2 writes it: each primitive aligned to its size (8 at most), counted from the
    end of the encapsulation header."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE_HEADER)

    def _align(self, n: int) -> None:
        self.buf += b"\x00" * (-(len(self.buf) - 4) % n)

    def put(self, fmt: str, *values) -> None:
        """``values`` packed by a ``struct`` format of one type (``"I"``, ``"ddd"``, ``"36d"``), aligned to it."""
        self._align(struct.calcsize(fmt.lstrip("0123456789")[0]))
        self.buf += struct.pack("<" + fmt, *values)

    def string(self, s: str) -> None:
        raw = s.encode() + b"\x00"
        self.put("I", len(raw))
        self.buf += raw

    def int8_sequence(self, values: np.ndarray) -> None:
        self.put("I", len(values))
        self.buf += np.ascontiguousarray(values, dtype=np.int8).tobytes()

    def time(self, sec: int, nanosec: int) -> None:
        self.put("i", sec)
        self.put("I", nanosec)


def stamp(t_s: float) -> tuple[int, int]:
    """builtin_interfaces/msg/Time of a time in s: (sec, nanosec), nanosec in [0, 1e9)."""
    ns = int(round(t_s * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def occupancy_grid_cdr(*, t_s: float, frame_id: str, resolution: float, origin_xy: tuple[float, float],
                       data: np.ndarray) -> bytes:
    """A nav_msgs/msg/OccupancyGrid: header (stamp ``t_s``, ``frame_id``), info (map_load_time ``t_s``, resolution,
    width, height, origin pose at ``origin_xy`` with identity orientation) and ``data`` int8[height, width], row 0
    at the origin's y and columns along +x (ROS's convention; the PGM file of map_server is the other way up)."""
    h, w = data.shape
    cdr = CdrWriter()
    cdr.time(*stamp(t_s))
    cdr.string(frame_id)
    cdr.time(*stamp(t_s))
    cdr.put("f", resolution)
    cdr.put("I", w)
    cdr.put("I", h)
    cdr.put("ddd", float(origin_xy[0]), float(origin_xy[1]), 0.0)
    cdr.put("dddd", 0.0, 0.0, 0.0, 1.0)
    cdr.int8_sequence(data.reshape(-1))
    return bytes(cdr.buf)


def occupancy_values(logodds: np.ndarray, observed: np.ndarray, *, mode: str = "trinary",
                     occupied_p: float | None = None, free_p: float | None = None) -> np.ndarray:
    """A map's cells as OccupancyGrid values, int8[H, W]: ``trinary`` (map_server's mode, the thresholds of irmap's
    map files: 100 above ``occupied_p``, 0 below ``free_p``, -1 between and where unobserved) or ``scale``
    (round(100 p) where observed, -1 elsewhere)."""
    from irmap.framework.mapping.occupancy import FREE_P, OCCUPIED_P, probability

    p = probability(np.asarray(logodds, dtype=np.float64))
    seen = np.asarray(observed, dtype=bool)
    if mode == "scale":
        out = np.rint(100.0 * p).astype(np.int8)
    else:
        out = np.full(p.shape, ROS_UNKNOWN, np.int8)
        out[p > (OCCUPIED_P if occupied_p is None else occupied_p)] = ROS_OCCUPIED
        out[p < (FREE_P if free_p is None else free_p)] = ROS_FREE
    out[~seen] = ROS_UNKNOWN
    return out


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about +z."""
    return 0.0, 0.0, float(np.sin(yaw / 2.0)), float(np.cos(yaw / 2.0))


def _header(cdr: CdrWriter, t_s: float, frame_id: str) -> None:
    cdr.time(*stamp(t_s))
    cdr.string(frame_id)


def _planar_pose(cdr: CdrWriter, x: float, y: float, yaw: float) -> None:
    cdr.put("ddd", float(x), float(y), 0.0)
    cdr.put("dddd", *yaw_quaternion(yaw))


def odometry_cdr(*, t_s: float, frame_id: str, child_frame_id: str, pose: tuple[float, float, float],
                 velocity: tuple[float, float]) -> bytes:
    """A nav_msgs/msg/Odometry of a planar robot: ``pose`` (x, y, yaw) in ``frame_id``, ``velocity`` (forward m/s,
    turn rad/s) in ``child_frame_id``; covariances 0 (not estimated)."""
    cdr = CdrWriter()
    _header(cdr, t_s, frame_id)
    cdr.string(child_frame_id)
    _planar_pose(cdr, *pose)
    cdr.put("36d", *([0.0] * 36))
    cdr.put("ddd", float(velocity[0]), 0.0, 0.0)
    cdr.put("ddd", 0.0, 0.0, float(velocity[1]))
    cdr.put("36d", *([0.0] * 36))
    return bytes(cdr.buf)


def tf_message_cdr(transforms: list[tuple[float, str, str, tuple[float, float, float]]]) -> bytes:
    """A tf2_msgs/msg/TFMessage of planar transforms: (t_s, parent frame, child frame, (x, y, yaw))."""
    cdr = CdrWriter()
    cdr.put("I", len(transforms))
    for t_s, parent, child, (x, y, yaw) in transforms:
        _header(cdr, t_s, parent)
        cdr.string(child)
        cdr.put("ddd", float(x), float(y), 0.0)
        cdr.put("dddd", *yaw_quaternion(yaw))
    return bytes(cdr.buf)


def odometry_and_tf(t_s: float, pose_true, pose_odom, prev: tuple[float, tuple] | None, *, map_frame: str,
                    odom_frame: str, base_frame: str) -> tuple[bytes, bytes]:
    """One scan's nav_msgs/msg/Odometry (``odom_frame`` -> ``base_frame``; forward speed and turn rate since
    ``prev``, the (t, odometry) of the scan before, 0 without one) and tf2_msgs/msg/TFMessage (``map_frame`` ->
    ``odom_frame``: the odometry's drift, the true pose times the odometry's inverse; ``odom_frame`` ->
    ``base_frame``: the odometry)."""
    odom = tuple(float(v) for v in pose_odom)
    v = (0.0, 0.0)
    if prev is not None and t_s > prev[0]:
        dt = t_s - prev[0]
        dx, _dy, dth = compose(inverse(prev[1]), odom)
        v = (dx / dt, dth / dt)
    drift = compose(tuple(float(x) for x in pose_true), inverse(odom))
    return (odometry_cdr(t_s=t_s, frame_id=odom_frame, child_frame_id=base_frame, pose=odom, velocity=v),
            tf_message_cdr([(t_s, map_frame, odom_frame, drift), (t_s, odom_frame, base_frame, odom)]))


def compose(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """The planar pose ``b`` expressed in ``a``'s frame, placed in ``a``'s parent: a * b."""
    x, y, th = a
    c, s = np.cos(th), np.sin(th)
    return float(x + c * b[0] - s * b[1]), float(y + s * b[0] + c * b[1]), float(np.arctan2(np.sin(th + b[2]),
                                                                                             np.cos(th + b[2])))


def inverse(a: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, th = a
    c, s = np.cos(th), np.sin(th)
    return float(-c * x - s * y), float(s * x - c * y), float(-th)


#: the message definitions irmap writes, as ROS 2 Jazzy's .msg files with their comments and defaults left out
#: (the ``ros2msg`` schemas of a rosbag2 MCAP; checked against rosbags' in the tests)
MSG_DEFINITIONS = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/msg/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "geometry_msgs/msg/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/msg/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
    "geometry_msgs/msg/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    "geometry_msgs/msg/TransformStamped": "std_msgs/Header header\nstring child_frame_id\n"
                                          "geometry_msgs/Transform transform\n",
    "nav_msgs/msg/MapMetaData": "builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\n"
                                "uint32 height\ngeometry_msgs/Pose origin\n",
    "nav_msgs/msg/OccupancyGrid": "std_msgs/Header header\nnav_msgs/MapMetaData info\nint8[] data\n",
    "nav_msgs/msg/Odometry": "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
                             "geometry_msgs/TwistWithCovariance twist\n",
    "sensor_msgs/msg/Range": "uint8 ULTRASOUND=0\nuint8 INFRARED=1\nstd_msgs/Header header\nuint8 radiation_type\n"
                             "float32 field_of_view\nfloat32 min_range\nfloat32 max_range\nfloat32 range\n"
                             "float32 variance\n",
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "rosgraph_msgs/msg/Clock": "builtin_interfaces/Time clock\n",
}
_SEPARATOR = "=" * 80 + "\n"


def msgdef(ros_type: str) -> str:
    """A type's definition and, after it, each type it uses (depth first, once each): the ``ros2msg`` schema text
    rosbag2 writes into an MCAP (``MSG: pkg/Type`` headers, the ``msg`` part of the name left out)."""
    order: list[str] = []

    def visit(t: str) -> None:
        for line in MSG_DEFINITIONS[t].splitlines():
            field_type = line.split()[0].split("[")[0]
            if "/" in field_type:
                pkg, name = field_type.split("/")
                full = f"{pkg}/msg/{name}"
                if full not in order:
                    order.append(full)
                    visit(full)

    visit(ros_type)
    out = MSG_DEFINITIONS[ros_type]
    for t in order:
        pkg, _, name = t.split("/")
        out += f"{_SEPARATOR}MSG: {pkg}/{name}\n{MSG_DEFINITIONS[t]}"
    return out


#: sensor_msgs/msg/Range's radiation_type of an infrared sensor
INFRARED = 1


def range_cdr(*, t_s: float, frame_id: str, field_of_view: float, min_range: float, max_range: float,
              range_m: float, variance: float = 0.0) -> bytes:
    """A sensor_msgs/msg/Range (Jazzy's, with ``variance``) of an infrared sensor; REP 117: +inf is no detection."""
    cdr = CdrWriter()
    _header(cdr, t_s, frame_id)
    cdr.put("B", INFRARED)
    cdr.put("fffff", field_of_view, min_range, max_range, range_m, variance)
    return bytes(cdr.buf)


def clock_cdr(t_s: float) -> bytes:
    """A rosgraph_msgs/msg/Clock: the simulated time, for nodes with ``use_sim_time``."""
    cdr = CdrWriter()
    cdr.time(*stamp(t_s))
    return bytes(cdr.buf)


class CdrReader:
    """The reverse of :class:`CdrWriter`: XCDR1 little-endian (``00 01 00 00``), aligned from after the header."""

    def __init__(self, data: bytes):
        if bytes(data[:4]) != CDR_LE_HEADER:
            raise ValueError(f"not little-endian CDR: header {bytes(data[:4]).hex()}")
        self.data, self.pos = bytes(data), 4

    def get(self, fmt: str):
        size = struct.calcsize(fmt.lstrip("0123456789")[0])
        self.pos += -(self.pos - 4) % size
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += struct.calcsize("<" + fmt)
        return values

    def string(self) -> str:
        (n,) = self.get("I")
        raw = self.data[self.pos:self.pos + n]
        if len(raw) != n or not n or raw[-1:] != b"\x00":
            raise ValueError("a CDR string cut short or not NUL-terminated")
        self.pos += n
        return raw[:-1].decode()

    def time(self) -> float:
        sec, nanosec = self.get("iI")
        return sec + nanosec * 1e-9


def _yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    return float(np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))


def read_odometry(data: bytes) -> tuple[float, str, str, tuple[float, float, float]]:
    """(stamp s, frame_id, child_frame_id, planar pose (x, y, yaw)) of a nav_msgs/msg/Odometry."""
    r = CdrReader(data)
    t, frame = r.time(), r.string()
    child = r.string()
    x, y, _z = r.get("ddd")
    q = r.get("dddd")
    return t, frame, child, (x, y, _yaw(*q))


def read_tf_message(data: bytes) -> list[tuple[float, str, str, tuple[float, float, float]]]:
    """(stamp s, parent, child, planar transform (x, y, yaw)) of each transform of a tf2_msgs/msg/TFMessage."""
    r = CdrReader(data)
    (n,) = r.get("I")
    out = []
    for _ in range(n):
        t, parent = r.time(), r.string()
        child = r.string()
        x, y, _z = r.get("ddd")
        out.append((t, parent, child, (x, y, _yaw(*r.get("dddd")))))
    return out


def read_range(data: bytes) -> tuple[float, str, float]:
    """(stamp s, frame_id, range m) of a sensor_msgs/msg/Range."""
    r = CdrReader(data)
    t, frame = r.time(), r.string()
    r.get("B")
    _fov, _lo, _hi, rng = r.get("ffff")
    return t, frame, rng
