"""``ros2_bridge``: the grid's maps, the odometry and /tf as ROS 2 topics, on rmw_zenoh's Zenoh (issue #14).

A ROS 2 system running ``rmw_zenoh_cpp`` talks through its own Zenoh router
(``ros2 run rmw_zenoh_cpp rmw_zenohd``, on ``tcp/localhost:7447``). This node opens a
second Zenoh session, to that router, beside its irmap one, and there it is a ROS 2
node as rmw_zenoh describes one (plugins/ros2_wire.py): a node token, and per map a
publisher token, samples on the topic's key with rmw_zenoh's attachment, and CDR
payloads. ``ros2 node list`` shows it, ``ros2 topic echo /map`` prints the map, and
nav2 or RViz subscribe to it like map_server's ``/map``.

- **What it publishes.** ``maps: {stream: topic}``: every ``MapSnapshot`` the grid sends of
  those streams (``snapshot_hz``, and a stage's ``every_s``), as an OccupancyGrid: trinary
  (``mode: trinary``, map_server's, at irmap's map-file thresholds 0.65 / 0.25) or ``scale``
  (0..100), unobserved cells -1, ``frame_id`` ``map`` by default, the stamp the simulated time
  of the last scan in it. When the session ends it asks the grid for each map once more and
  publishes that, the map the session's files hold.
- **Odometry and /tf** (``odom_topic``, ``tf``; every ``every``-th scan): ``nav_msgs/msg/Odometry`` of the
  wheel odometry (``odom`` -> ``base_link``, forward speed and turn rate from the last scan sent), and
  ``tf2_msgs/msg/TFMessage`` with ``map`` -> ``odom`` (the odometry's drift: the true pose times the
  odometry's inverse) and ``odom`` -> ``base_link``; ``/clock`` (``clock``) the simulated time, for nodes
  with ``use_sim_time``. The bridge is no flow-control consumer: a scan it
  cannot keep up with is dropped and counted (``nodes.<name>.dropped``), the drive never waits for it.
- **Durability.** The maps: reliable, transient local, depth 1, as map_server's ``/map``: a subscriber
  that joins late gets the newest map at once (zenoh-ext's advanced publisher with a cache of
  one sample, as rmw_zenoh's transient-local publishers are).
- **Security.** It listens on nothing; it connects to ``ros.connect`` (loopback by default).
  ``ros.config_file`` is a Zenoh configuration for that side (TLS, user and password of the
  ROS system's router): no secret goes into the manifest.

The ROS side is only written to: nothing it sends reaches irmap's bus.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Annotated, Literal

import pydantic
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from irmap.framework import codec
from irmap.framework.bus import CONNECT_TIMEOUT_MS
from irmap.framework.errors import BusError, DecodeError
from irmap.framework.mapping.robot import STEP_S
from irmap.framework.messages import DEFAULT_ROBOT_ID, MapSnapshot, Name, Scan
from irmap.framework.paths import InFile
from irmap.framework.node import Node
import irmap.plugins.ros2_wire as wire

#: rmw_zenohd's default endpoint (rmw_zenoh's DEFAULT_RMW_ZENOH_ROUTER_CONFIG.json5)
ROS_ROUTER = "tcp/127.0.0.1:7447"
#: ROS_DOMAIN_ID's range (ROS 2's documentation on domain ids: 0 .. 232 on Linux)
MAX_DOMAIN_ID = 232
#: the sporadic heartbeat of a reliable transient-local publisher, s (rmw_zenoh: 500 ms)
HEARTBEAT_S = 0.5
#: how long the end-of-session map request waits for the grid, s
FINAL_QUERY_TIMEOUT_S = 10.0
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
#: QoS of /odom (rclcpp's default profile, depth 10) and /tf (tf2_ros's TransformBroadcaster: depth 100)
ODOM_QOS = wire.Qos(wire.RELIABLE, wire.VOLATILE, wire.KEEP_LAST, 10)
TF_QOS = wire.Qos(wire.RELIABLE, wire.VOLATILE, wire.KEEP_LAST, 100)
#: /clock: depth 1 (a reliable publisher serves best-effort subscriptions too, as rclcpp's clock one)
CLOCK = "rosgraph_msgs/msg/Clock"
CLOCK_QOS = wire.Qos(wire.RELIABLE, wire.VOLATILE, wire.KEEP_LAST, 1)
#: scans queued for the bridge at most (past it one is dropped and counted), and the scan times kept for stamps
SCAN_QUEUE, SCAN_TIMES = 256, 4096


def _namespace(v: str) -> str:
    try:
        return wire.check_namespace(v)
    except wire.RosNameError as exc:
        raise ValueError(str(exc)) from None


def _node_name(v: str) -> str:
    try:
        return wire.check_name(v)
    except wire.RosNameError as exc:
        raise ValueError(str(exc)) from None


class RosSide(BaseModel):
    """The ROS 2 system's Zenoh: where its router is, and which domain."""

    model_config = ConfigDict(extra="forbid")

    #: the endpoints of the ROS system's Zenoh router (rmw_zenohd); loopback by default
    connect: Annotated[list[str], Field(min_length=1)] = Field(default_factory=lambda: [ROS_ROUTER])
    #: ROS_DOMAIN_ID
    domain_id: Annotated[int, Field(ge=0, le=MAX_DOMAIN_ID)] = 0
    #: a Zenoh configuration file for that side (TLS, credentials), relative to the manifest's folder: its
    #: settings first, then ``connect`` (and no ``listen``: the bridge is a client)
    config_file: Annotated[pydantic.FilePath, InFile] | None = None


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    robot: Name = DEFAULT_ROBOT_ID
    ros: RosSide = Field(default_factory=RosSide)
    #: the ROS node's name and namespace (``ros2 node list`` shows ``<namespace>/<node_name>``)
    node_name: Annotated[str, AfterValidator(_node_name)] = "irmap"
    namespace: Annotated[str, AfterValidator(_namespace)] = "/"
    #: stream (a learner's or a stage's) -> topic, relative to ``namespace`` unless it starts with /
    maps: Annotated[dict[Name, str], Field(min_length=1)] = Field(default_factory=lambda: {"classic": "/map"})
    #: the maps' frame, the world's (the paper's robot knows its pose in it)
    frame_id: str = "map"
    #: trinary (map_server's; 100 occupied, 0 free, -1 unknown) or scale (0..100, -1 unknown)
    mode: Literal["trinary", "scale"] = "trinary"
    #: the robot's wheel odometry as nav_msgs/msg/Odometry (``odom_frame`` -> ``base_frame``); null: none
    odom_topic: str | None = "/odom"
    #: /tf: ``frame_id`` -> ``odom_frame`` (the odometry's drift: true pose times odometry's inverse) and
    #: ``odom_frame`` -> ``base_frame`` (the odometry), at every scan sent
    tf: bool = True
    #: /clock (rosgraph_msgs/msg/Clock): the simulated time, at every scan sent, for nodes with use_sim_time
    #: (every stamp the bridge sends is simulated time, counted from the drive's start)
    clock: bool = True
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    #: odometry and /tf of every Nth scan (1: all of them, 62.5 per second)
    every: Annotated[int, Field(ge=1, le=1000)] = 1

    @model_validator(mode="after")
    def _topics(self) -> Config:
        seen: dict[str, str] = {}
        for stream, topic in self.maps.items():
            try:
                full = wire.fully_qualified(topic, self.namespace)
            except wire.RosNameError as exc:
                raise ValueError(f"maps.{stream}: {exc}") from None
            if full in seen:
                raise ValueError(f"maps: {seen[full]} and {stream} are both published on {full}: give each its topic")
            seen[full] = stream
        if self.odom_topic is not None:
            try:
                full = wire.fully_qualified(self.odom_topic, self.namespace)
            except wire.RosNameError as exc:
                raise ValueError(f"odom_topic: {exc}") from None
            if full in seen or (self.tf and full == "/tf"):
                raise ValueError(f"odom_topic {full} is also a map's topic or /tf: give it its own")
        if self.tf and "/tf" in seen:
            raise ValueError("maps: /tf is tf2's topic: give the map another")
        if len({self.frame_id, self.odom_frame, self.base_frame}) < 3:
            raise ValueError(f"frame_id, odom_frame and base_frame must differ ({self.frame_id}, {self.odom_frame}, "
                             f"{self.base_frame})")
        return self

    def topic_of(self, stream: str) -> str:
        return wire.fully_qualified(self.maps[stream], self.namespace)


def ros_session_config(ros: RosSide):
    """The Zenoh configuration of the ROS side: a client of its router (retried for ``CONNECT_TIMEOUT_MS``, as
    irmap's own clients), no scouting, timestamps on (rmw_zenoh's sessions stamp every sample; the advanced
    publisher's cache needs them)."""
    import zenoh

    try:
        conf = zenoh.Config.from_file(str(ros.config_file)) if ros.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps(ros.connect))
        conf.insert_json5("listen/endpoints", "[]")  # whatever the file says: nothing listens
        conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("timestamping/enabled", "true")
    except Exception as exc:  # zenoh's ZError: a file that is not a Zenoh 1.x configuration
        raise BusError(f"ros.config_file {ros.config_file}: not a usable Zenoh configuration for the ROS side",
                       [str(exc).splitlines()[0], "give a Zenoh 1.x configuration file (json5)"]) from None
    return conf


def open_ros_side(ros: RosSide):
    """The session to the ROS system's router, or a :class:`BusError` that says what to start."""
    import zenoh

    try:
        return zenoh.open(ros_session_config(ros))
    except zenoh.ZError as exc:
        raise BusError(f"cannot reach the ROS 2 system's Zenoh router at {', '.join(ros.connect)}",
                       [str(exc).split(" at ")[0], "start it first (ros2 run rmw_zenoh_cpp rmw_zenohd), or give "
                        "its endpoint in the ros2_bridge node's ros.connect"]) from None


@dataclass
class _Topic:
    """One ROS 2 publisher of the bridge."""

    publisher: object
    gid: bytes
    topic: str
    sent: int = 0  # samples published: the attachment's sequence number is sent + 1

    def put(self, payload: bytes) -> None:
        self.sent += 1
        self.publisher.put(payload, attachment=wire.attachment(self.sent, time.time_ns(), self.gid))


class Ros2BridgeNode(Node):
    Config = Config

    def __init__(self, ctx, config: Config):
        super().__init__(ctx, config)
        self.ros = None  # the ROS side's Zenoh session
        self._tokens: list = []
        self.maps: dict[str, _Topic] = {}  # stream -> its OccupancyGrid topic
        self.odom: _Topic | None = None
        self.tf: _Topic | None = None
        self.clock: _Topic | None = None
        self.last_seq: dict[str, int] = {}  # per stream, the scan seq of the last map published
        self.bytes_sent = 0
        self._prev: tuple[float, tuple[float, float, float]] | None = None  # (t, odometry) of the last scan sent
        self._scan_t: dict[int, float] = {}  # seq -> t of the recent scans: a map's stamp is its last scan's time
        self.scans_heard = self.scans_skipped = 0  # heard = sent as /odom and /tf + skipped (every, none asked)

    def _declare(self, entity_id: int, topic: str, ros_type: str, qos: wire.Qos) -> _Topic:
        import zenoh
        from zenoh.ext import CacheConfig, MissDetectionConfig, declare_advanced_publisher

        cfg: Config = self.config
        d, zid = cfg.ros.domain_id, str(self.ros.info.zid())
        key = wire.data_key(d, topic, ros_type)
        if qos.durability == wire.TRANSIENT_LOCAL:  # rmw_zenoh's transient local: a cache and its heartbeat
            pub = declare_advanced_publisher(
                self.ros, key, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.DROP,
                cache=CacheConfig(max_samples=qos.depth),
                sample_miss_detection=MissDetectionConfig(heartbeat=None, sporadic_heartbeat=HEARTBEAT_S),
                publisher_detection=True)
        else:
            pub = self.ros.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                             congestion_control=zenoh.CongestionControl.DROP)
        token = wire.publisher_token(d, zid, 0, entity_id, cfg.node_name, topic, ros_type, qos, cfg.namespace)
        self._tokens.append(self.ros.liveliness().declare_token(token))
        return _Topic(pub, wire.gid_of(token), topic)

    def setup(self) -> None:
        cfg: Config = self.config
        self.ros = open_ros_side(cfg.ros)
        self._tokens.append(self.ros.liveliness().declare_token(
            wire.node_token(cfg.ros.domain_id, str(self.ros.info.zid()), 0, cfg.node_name, cfg.namespace)))
        ids = iter(range(1, 1 + len(cfg.maps) + 3))
        for stream in cfg.maps:
            self.maps[stream] = self._declare(next(ids), cfg.topic_of(stream), OCCUPANCY_GRID, wire.MAP_QOS)
        if cfg.odom_topic is not None:
            self.odom = self._declare(next(ids), wire.fully_qualified(cfg.odom_topic, cfg.namespace), ODOMETRY,
                                      ODOM_QOS)
        if cfg.tf:
            self.tf = self._declare(next(ids), "/tf", TF_MESSAGE, TF_QOS)
        if cfg.clock:
            self.clock = self._declare(next(ids), "/clock", CLOCK, CLOCK_QOS)
        s = self.ctx.session
        # every map (about one a second per stream); scans never make the drive wait for the bridge (it is no
        # flow-control consumer): one it cannot keep up with is dropped and counted (nodes.<name>.dropped)
        self.ctx.subscribe(MapSnapshot, self._on_map, MapSnapshot.key_pattern(s, robot=cfg.robot))
        self.ctx.subscribe(Scan, self._on_scan, Scan.key_pattern(s, robot=cfg.robot), max_pending=SCAN_QUEUE)
        topics = [f"{st} -> {t.topic}" for st, t in self.maps.items()] + [t.topic for t in (self.odom, self.tf, self.clock)
                                                                             if t]
        self.ctx.log.info("ROS 2 node %s%s on domain %d via %s: %s", cfg.namespace.rstrip("/") + "/", cfg.node_name,
                          cfg.ros.domain_id, ", ".join(cfg.ros.connect), ", ".join(topics))

    def _on_map(self, snap: MapSnapshot) -> None:
        topic = self.maps.get(snap.learner)
        if topic is None:
            return
        cfg: Config = self.config
        data = wire.occupancy_values(snap.logodds, snap.observed, mode=cfg.mode)
        t = self._scan_t.get(snap.seq, (snap.seq + 1) * STEP_S)  # the scan's own time (publish_every 1 if unheard)
        payload = wire.occupancy_grid_cdr(t_s=t, frame_id=cfg.frame_id,
                                          resolution=snap.resolution, origin_xy=(snap.origin[0], snap.origin[1]),
                                          data=data)
        topic.put(payload)
        self.bytes_sent += len(payload)
        self.last_seq[snap.learner] = snap.seq

    def _on_scan(self, scan: Scan) -> None:
        cfg: Config = self.config
        self.scans_heard += 1
        self._scan_t[scan.seq] = scan.t
        while len(self._scan_t) > SCAN_TIMES:  # the maps' stamps need the recent ones only
            self._scan_t.pop(next(iter(self._scan_t)))
        if scan.seq % cfg.every or not (self.odom or self.tf or self.clock):
            self.scans_skipped += 1
            return
        odometry, tf = wire.odometry_and_tf(scan.t, scan.pose_true, scan.pose_odom, self._prev, map_frame=cfg.frame_id,
                                            odom_frame=cfg.odom_frame, base_frame=cfg.base_frame)
        if self.odom is not None:
            self.odom.put(odometry)
            self.bytes_sent += len(odometry)
        if self.clock is not None:
            self.clock.put(wire.clock_cdr(scan.t))
        if self.tf is not None:
            self.tf.put(tf)
            self.bytes_sent += len(tf)
        self._prev = (scan.t, tuple(float(v) for v in scan.pose_odom))

    def _final_maps(self) -> None:
        """The maps as the session ends: asked of the grid (still running: downstream nodes stop first)."""
        key = MapSnapshot.key_pattern(self.ctx.session, robot=self.config.robot)
        try:
            replies = self.ctx.bus.query(key, timeout=FINAL_QUERY_TIMEOUT_S)
        except Exception as exc:  # the grid is gone: the last live map stands
            self.ctx.log.warning("ros2_bridge: no final maps (%s); the last live ones stand", exc)
            return
        for r in replies:
            if r.encoding == "error":
                continue
            try:
                msg = codec.decode(r.payload, r.encoding)
            except DecodeError as exc:
                self.ctx.reject(r.key, exc)
                continue
            if isinstance(msg, MapSnapshot):
                self._on_map(msg)

    def close(self) -> None:
        if self.ros is None:
            return
        try:
            self._final_maps()
            for stream, topic in self.maps.items():
                if not topic.sent:
                    self.ctx.log.warning("no map of stream %r was heard, so %s stayed empty: is it one of the "
                                         "grid's learners or stages (grid.learners, grid.stages)?", stream, topic.topic)
            time.sleep(0.2)  # the last samples leave before the tokens go
        except Exception as exc:  # the last maps are lost, not the ROS side's session
            self.ctx.log.warning("ros2_bridge: the final maps were not published (%s)", exc)
        finally:
            for t in [*self._tokens, *(x.publisher for x in [*self.maps.values(), self.odom, self.tf, self.clock]
                                       if x)]:
                try:
                    t.undeclare()
                except Exception:
                    pass
            self.ros.close()
            self.ros = None

    def metrics(self) -> dict:
        cfg: Config = self.config
        topics = {cfg.topic_of(s): {"stream": s, "published": t.sent, "last_seq": self.last_seq.get(s)}
                  for s, t in self.maps.items()}
        topics.update({t.topic: {"published": t.sent} for t in (self.odom, self.tf, self.clock) if t is not None})
        return {"ros2": {self.ctx.name: {"domain_id": cfg.ros.domain_id,
                                         "node": cfg.namespace.rstrip("/") + "/" + cfg.node_name,
                                         "topics": topics, "bytes": self.bytes_sent,
                                         "scans_heard": self.scans_heard, "scans_skipped": self.scans_skipped}}}


NODE = Ros2BridgeNode
