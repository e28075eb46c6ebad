"""``irmap export DIR --rosbag BAG``: a finished session as a ROS 2 bag (rosbag2, MCAP storage) (issue #14).

From the session's scan log (``DIR/scans.irlog``: every scan published, once each)
and its map files, it writes the bag directory ``BAG`` as ``ros2 bag record -s mcap``
does: ``BAG/metadata.yaml`` and ``BAG/<name>_0.mcap`` (profile ``ros2``, schemas
``ros2msg``, messages ``cdr``). ``ros2 bag play BAG`` replays the drive; ``ros2 bag
info BAG`` lists it. Topics, stamped with the simulated time (each scan's own, the first at 0.016 s):

- ``/odom``: ``nav_msgs/msg/Odometry`` per scan (the wheel odometry, ``odom`` ->
  ``base_link``, speeds from the scan before);
- ``/tf``: per scan, ``map`` -> ``odom`` (the odometry's drift) and ``odom`` -> ``base_link``;
  ``/tf_static`` once: ``base_link`` -> each IR sensor's frame (its name, e.g. ``ds0``);
- ``/ir/<sensor>``: ``sensor_msgs/msg/Range`` per scan and sensor (infrared), the range whose
  mean reading is the raw value (the robot's lookup table inverted, as the classic model
  reads it), ``+inf`` at or beyond the description's ``max_range`` (REP 117: no detection);
- ``/irmap/<stream>/map``: ``nav_msgs/msg/OccupancyGrid`` of every map file (trinary at
  0.65 / 0.25, as the map_server files): each ``maps/after_<N>/`` snapshot at the time of
  its N-th scan, and the final map at the time of the last scan.

Several robots (a world with ``robots:``): each robot's topics under ``/<robot>``
(``/<robot>/odom``, ...), frames prefixed ``<robot>/``, a robot's own maps on
``/<robot>/irmap/<stream>/map``. Names become ROS name tokens: ``-`` is written ``_``,
and a name starting with a digit gets a ``_`` before it.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

from irmap.framework.errors import ExitCode, IrmapError
import irmap.plugins.ros2_wire as wire

#: the rosbag2 metadata version written (Humble's; every later rosbag2 reads it)
METADATA_VERSION = 5
#: rmw's infinite duration as rosbag2's metadata writes it (rosbags' converter writes the same)
INFINITE = {"sec": 2147483647, "nsec": 4294967295}
#: the depth of a volatile topic's offered QoS: rclcpp's default (rmw_qos_profile_default)
DEFAULT_DEPTH = 10


def offered_qos(latched: bool) -> str:
    """A topic's ``offered_qos_profiles`` as rosbag2 (metadata versions 4 to 8) writes it: a YAML list, enums as
    integers (rmw's): reliable, keep last, automatic liveliness, infinite deadline, lifespan and lease; the maps
    and ``/tf_static`` transient local with depth 1 (a late subscriber of ``ros2 bag play`` gets the last one, as
    from nav2's map_server), every other topic volatile with rclcpp's default depth."""
    import yaml

    profile = {"history": 1, "depth": 1 if latched else DEFAULT_DEPTH, "reliability": 1,
               "durability": 1 if latched else 2, "deadline": INFINITE, "lifespan": INFINITE, "liveliness": 1,
               "liveliness_lease_duration": INFINITE, "avoid_ros_namespace_conventions": False}
    return yaml.safe_dump([profile], sort_keys=False).strip()
ODOMETRY, TF, RANGE, GRID = ("nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/Range",
                             "nav_msgs/msg/OccupancyGrid")


class ExportError(IrmapError):
    """The session folder cannot be exported as asked."""


def _session_robot(folder: Path, given: str | None):
    """The robot description: ``--robot``, else the session simulator's, else the Khepera III; and the IR cone's
    aperture (rad) if the session's simulator had one."""
    from irmap.framework.mapping.robot import load_robot, robot_arg, shipped_robot

    config = {}
    for spec_path in sorted((folder / ".run").glob("*.json")):  # the session's simulator, whatever its name
        try:
            spec = json.loads(spec_path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(spec, dict) and spec.get("kind") == "sim":
            config = spec.get("config") or {}
            break
    cone = config.get("ir_cone") or {}
    aperture = math.radians(float(cone.get("aperture_deg", 0.0))) if cone else 0.0
    if given:
        return robot_arg(given), aperture
    if config.get("description") and Path(config["description"]).exists():
        return load_robot(config["description"]), aperture
    return shipped_robot(), aperture


def ros_token(name: str) -> str:
    """An irmap name (lower-case letters, digits, ``_`` and ``-``) as a ROS name token (letters, digits and ``_``,
    not starting with a digit): ``-`` becomes ``_``, a leading digit gets a ``_`` before it."""
    token = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return "_" + token if token[:1].isdigit() else token


def _ns(robot: str, several: bool) -> tuple[str, str]:
    """Topic prefix and frame prefix of a robot."""
    return (f"/{ros_token(robot)}", f"{ros_token(robot)}/") if several else ("", "")


def _map_files(folder: Path) -> list[tuple[int | None, str, Path]]:
    """(scan count or None for the final map, topic, file) of every map of the session: ``<stream>.npz`` on
    ``/irmap/<stream>/map``, a robot's own ``<stream>.<robot>.npz`` (several robots) on
    ``/<robot>/irmap/<stream>/map``."""
    maps = folder / "maps"
    found = []
    for sub in sorted(maps.glob("after_*")):
        if re.fullmatch(r"after_\d+", sub.name):
            found += [(int(sub.name[6:]), f) for f in sorted(sub.glob("*.npz"))]
    found += [(None, f) for f in sorted(maps.glob("*.npz"))]
    out = []
    for n, f in found:
        stream, _, robot = f.stem.partition(".")
        topic = (f"/{ros_token(robot)}" if robot else "") + f"/irmap/{ros_token(stream)}/map"
        out.append((n, wire.fully_qualified(topic), f))
    return out


def export_rosbag(folder: Path, bag: Path, *, robot_file: str | None = None, quiet: bool = True) -> dict:
    """Write the bag; returns {topic: message count}."""
    from mcap.writer import CompressionType, Writer

    from irmap.framework.mapping.occupancy import load_npz
    from irmap.framework.progress import bar
    from irmap.framework.scanlog import read_scan_log

    log = folder / "scans.irlog"
    if not log.exists():
        raise ExportError(f"{log} is missing: {folder} is not the output folder of a session that logged its scans",
                          ["give the --out folder of `irmap launch` (sessions write scans.irlog since the scan log "
                           "came; the simulator's scan_log must not be null)"])
    if bag.exists():
        raise ExportError(f"{bag} exists: a bag is written to a new folder", ["give another --rosbag, or remove it"])
    description, aperture = _session_robot(folder, robot_file)
    scans = list(read_scan_log(log))
    if not scans:
        raise ExportError(f"{log} holds no scan: nothing to export")
    robots = list(dict.fromkeys(s.robot for s in scans))
    several = len(robots) > 1
    bag.mkdir(parents=True)
    mcap_path = bag / f"{bag.name}_0.mcap"
    counts: dict[str, int] = {}
    types: dict[str, str] = {}
    with open(mcap_path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="irmap")
        schemas = {t: w.register_schema(name=t, encoding="ros2msg", data=wire.msgdef(t).encode())
                   for t in (ODOMETRY, TF, RANGE, GRID)}
        channels: dict[str, int] = {}
        qos: dict[str, str] = {}

        def put(topic: str, ros_type: str, t_s: float, data: bytes) -> None:
            if topic not in channels:
                qos[topic] = offered_qos(ros_type == GRID or topic.endswith("/tf_static"))
                channels[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schemas[ros_type],
                                                     metadata={"offered_qos_profiles": qos[topic]})
                types[topic] = ros_type
            ns = int(round(t_s * 1e9))
            counts[topic] = counts.get(topic, 0) + 1
            w.add_message(channel_id=channels[topic], log_time=ns, publish_time=ns, data=data,
                          sequence=counts[topic])

        for robot in robots:  # the sensors on the robot, once
            topics, frames = _ns(robot, several)
            put(f"{topics}/tf_static" if several else "/tf_static", TF, 0.0, wire.tf_message_cdr(
                [(0.0, f"{frames}base_link", f"{frames}{ros_token(name)}", (float(x), float(y), math.radians(h)))
                 for name, (x, y, _z, h) in zip(description.ir_names, description.ir_poses)]))
        ranges = description.range_from_value
        lo, hi = float(description.ir_lookup[0][0]), description.ir_max_range
        prev: dict[str, tuple[float, tuple[float, float, float]]] = {}
        with bar(total=len(scans), desc="export", unit="scan", quiet=quiet) as progress:
            for scan in scans:
                topics, frames = _ns(scan.robot, several)
                odometry, tf = wire.odometry_and_tf(scan.t, scan.pose_true, scan.pose_odom, prev.get(scan.robot),
                                                    map_frame="map", odom_frame=f"{frames}odom",
                                                    base_frame=f"{frames}base_link")
                prev[scan.robot] = (scan.t, tuple(float(v) for v in scan.pose_odom))
                put(f"{topics}/odom", ODOMETRY, scan.t, odometry)
                put(f"{topics}/tf", TF, scan.t, tf)
                r = ranges(scan.ir)
                for name, value in zip(description.ir_names, r):
                    put(f"{topics}/ir/{ros_token(name)}", RANGE, scan.t, wire.range_cdr(
                        t_s=scan.t, frame_id=f"{frames}{ros_token(name)}", field_of_view=aperture, min_range=lo, max_range=hi,
                        range_m=float(value) if value < hi else math.inf))
                progress.update(1)
        last_t = max(s.t for s in scans)
        t_of = {s.seq: s.t for s in scans}  # after_N: the map as it stood at scan N - 1 (whatever publish_every)
        for n, topic, path in _map_files(folder):
            m = load_npz(path)
            if not m.observed.size:
                continue
            t = last_t if n is None else t_of.get(n - 1, last_t)
            put(topic, GRID, t, wire.occupancy_grid_cdr(
                t_s=t, frame_id="map", resolution=m.resolution, origin_xy=(m.origin[0], m.origin[1]),
                data=wire.occupancy_values(m.logodds, m.observed)))
        w.finish()
    _write_metadata(bag, mcap_path, counts, types, qos, start_ns=0, end_ns=int(round(last_t * 1e9)))
    return counts


def _write_metadata(bag: Path, mcap_path: Path, counts: dict[str, int], types: dict[str, str], qos: dict[str, str],
                    *, start_ns: int,
                    end_ns: int) -> None:
    """``metadata.yaml`` as rosbag2 writes it (version 5)."""
    import yaml

    total = sum(counts.values())
    info = {"rosbag2_bagfile_information": {
        "version": METADATA_VERSION, "storage_identifier": "mcap",
        "duration": {"nanoseconds": end_ns - start_ns}, "starting_time": {"nanoseconds_since_epoch": start_ns},
        "message_count": total,
        "topics_with_message_count": [
            {"topic_metadata": {"name": t, "type": types[t], "serialization_format": "cdr",
                                "offered_qos_profiles": qos[t]},
             "message_count": n} for t, n in counts.items()],
        "compression_format": "", "compression_mode": "",
        "relative_file_paths": [mcap_path.name],
        "files": [{"path": mcap_path.name, "starting_time": {"nanoseconds_since_epoch": start_ns},
                   "duration": {"nanoseconds": end_ns - start_ns}, "message_count": total}]}}
    (bag / "metadata.yaml").write_text(yaml.safe_dump(info, sort_keys=False))


def import_rosbag(bag: Path, out: Path, *, robot_file: str | None = None, robot_name: str | None = None) -> int:
    """A rosbag2 folder (MCAP) with irmap's topics (``/odom``, ``/tf``, ``/ir/<sensor>``, or each under
    ``/<robot>``) as a scan log: one scan per odometry message, its IR readings the robot's lookup table read
    forward at each Range (a miss, ``+inf``, reads the table's last row, as the sensor does), its true pose
    ``map`` -> ``odom`` of /tf at that stamp times the odometry (the odometry alone without it). Returns the
    scans written."""
    import numpy as np
    import yaml
    from mcap.reader import make_reader

    from irmap.framework.mapping.robot import robot_arg, shipped_robot
    from irmap.framework.messages import DEFAULT_ROBOT_ID, Scan
    from irmap.framework.scanlog import ScanLogWriter

    meta_path = bag / "metadata.yaml"
    if not meta_path.exists():
        raise ExportError(f"{bag}: not a rosbag2 folder (no metadata.yaml)", ["give the folder ros2 bag record or "
                                                                            "irmap export wrote"])
    info = (yaml.safe_load(meta_path.read_text()) or {}).get("rosbag2_bagfile_information", {})
    if info.get("storage_identifier") != "mcap":
        raise ExportError(f"{bag}: storage {info.get('storage_identifier')!r}, not mcap",
                          ["convert it: ros2 bag convert (storage_id: mcap)"])
    description = robot_arg(robot_file) if robot_file else shipped_robot()
    names = {ros_token(n): n for n in description.ir_names}
    table = description.ir_lookup
    odom: dict[str, list[tuple[float, tuple]]] = {}
    ranges: dict[tuple[str, int], dict[str, float]] = {}
    drift: dict[tuple[str, int], tuple] = {}
    for rel in info.get("relative_file_paths", []):
        with open(bag / rel, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
                topic = channel.topic
                prefix, _, leaf = topic.rpartition("/")
                if leaf == "odom":
                    t, _frame, _child, pose = wire.read_odometry(message.data)
                    odom.setdefault(prefix, []).append((t, pose))
                elif prefix.endswith("/ir") and leaf in names:
                    t, _frame, r = wire.read_range(message.data)
                    ranges.setdefault((prefix[:-3], round(t * 1e9)), {})[names[leaf]] = r
                elif leaf == "tf":
                    for t, parent, child, tr in wire.read_tf_message(message.data):
                        if parent == "map" and child.endswith("odom"):
                            drift[(prefix, round(t * 1e9))] = tr
    if not odom:
        raise ExportError(f"{bag}: no odometry topic (/odom or /<robot>/odom)", ["give a bag of a drive"])
    robots = sorted(odom)
    several = len(robots) > 1
    w = ScanLogWriter(out)
    n = 0
    try:
        steps = [sorted(odom[r], key=lambda e: e[0]) for r in robots]
        if len({len(s) for s in steps}) > 1:
            raise ExportError(f"{bag}: the robots' odometry counts differ ({[len(s) for s in steps]})")
        for seq, per in enumerate(zip(*steps)):
            for prefix, (t, pose) in zip(robots, per):
                key = (prefix, round(t * 1e9))
                got = ranges.get(key, {})
                missing = [nm for nm in description.ir_names if nm not in got]
                if missing:
                    raise ExportError(f"{bag}: the odometry at {t:.3f} s has no range of {', '.join(missing)}",
                                      ["a scan is an odometry message and one Range per sensor, same stamp"])
                r = np.array([got[nm] for nm in description.ir_names], np.float64)
                ir = np.interp(np.where(np.isfinite(r), r, table[-1, 0]), table[:, 0], table[:, 1])
                true = wire.compose(drift[key], pose) if key in drift else pose
                robot = (prefix.strip("/") if several else None) or robot_name or DEFAULT_ROBOT_ID
                w.append(Scan(robot=robot, seq=seq, t=t, ir=ir.astype(np.float32), pose_true=np.array(true),
                              pose_odom=np.array(pose)))
                n += 1
    finally:
        w.close()
    return n


def cmd_import_bag(args: argparse.Namespace) -> int:
    n = import_rosbag(args.bag, args.out, robot_file=args.robot, robot_name=args.robot_name)
    if args.json:
        print(json.dumps({"log": str(args.out), "scans": n}))
    else:
        print(f"wrote {args.out} ({n} scans): replay it with sim.replay: {args.out}")
    return ExitCode.OK


def cmd_export(args: argparse.Namespace) -> int:
    if args.rosbag is None:
        raise ExportError("irmap export: say what to write", ["give --rosbag BAG (a new folder)"])
    counts = export_rosbag(args.dir, args.rosbag, robot_file=args.robot, quiet=args.quiet)
    if args.json:
        print(json.dumps({"bag": str(args.rosbag), "topics": counts}, indent=1))
    else:
        n = sum(counts.values())
        print(f"wrote {args.rosbag} ({n} messages on {len(counts)} topics): ros2 bag info {args.rosbag}")
    return ExitCode.OK


DESCRIPTION = __doc__.split("\n\n", 1)[1].replace("``", "")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="a finished session as a ROS 2 bag (rosbag2, MCAP): odometry, /tf, IR ranges, "
                                      "maps", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", type=Path, metavar="DIR", help="the session's output folder (irmap launch --out)")
    p.add_argument("--rosbag", type=Path, metavar="BAG", help="the bag folder to write (must not exist)")
    p.add_argument("--robot", default=None, metavar="FILE|NAME",
                   help="the robot description (default: the session simulator's, else the Khepera III)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print {bag, topics: {topic: count}}")
    p.set_defaults(func=cmd_export)


IMPORT_DESCRIPTION = """A rosbag2 folder (MCAP storage) as a scan log to replay (sim.replay): one scan per odometry
message (/odom, or /<robot>/odom), its IR readings the robot's lookup table read forward at each
sensor's Range of the same stamp (/ir/<sensor>; +inf, nothing detected, reads the table's last
row), its true pose map -> odom of /tf at that stamp times the odometry. A bag irmap export wrote
has these topics; a real robot's bag needs them. The readings are as the table's mean curve gives
them: the sensor noise and the readings below the table's last row are not in a Range."""


def register_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-bag", help="a rosbag2 (MCAP) of a drive as a scan log to replay (sim.replay)",
                       description=IMPORT_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", type=Path, metavar="BAG", help="the rosbag2 folder")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.irlog", help="the scan log to write")
    p.add_argument("--robot", default=None, metavar="FILE|NAME",
                   help="the robot description: its sensors and lookup table (default the Khepera III)")
    p.add_argument("--robot-name", default=None, metavar="NAME",
                   help="the robot's name in the scans, one robot (default k3)")
    p.add_argument("--json", action="store_true", help="print {log, scans}")
    p.set_defaults(func=cmd_import_bag)
