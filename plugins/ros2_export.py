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

        def put(topic: str, ros_type: str, t_s: float, data: bytes) -> None:
            if topic not in channels:
                channels[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schemas[ros_type],
                                                     metadata={"offered_qos_profiles": ""})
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
                odom = tuple(float(v) for v in scan.pose_odom)
                v = (0.0, 0.0)
                if scan.robot in prev and scan.t > prev[scan.robot][0]:
                    dt = scan.t - prev[scan.robot][0]
                    dx, _dy, dth = wire.compose(wire.inverse(prev[scan.robot][1]), odom)
                    v = (dx / dt, dth / dt)
                prev[scan.robot] = (scan.t, odom)
                put(f"{topics}/odom", ODOMETRY, scan.t, wire.odometry_cdr(
                    t_s=scan.t, frame_id=f"{frames}odom", child_frame_id=f"{frames}base_link", pose=odom, velocity=v))
                drift = wire.compose(tuple(float(x) for x in scan.pose_true), wire.inverse(odom))
                put(f"{topics}/tf", TF, scan.t, wire.tf_message_cdr(
                    [(scan.t, "map", f"{frames}odom", drift), (scan.t, f"{frames}odom", f"{frames}base_link", odom)]))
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
    _write_metadata(bag, mcap_path, counts, types, start_ns=0, end_ns=int(round(last_t * 1e9)))
    return counts


def _write_metadata(bag: Path, mcap_path: Path, counts: dict[str, int], types: dict[str, str], *, start_ns: int,
                    end_ns: int) -> None:
    """``metadata.yaml`` as rosbag2 writes it (version 5)."""
    import yaml

    total = sum(counts.values())
    info = {"rosbag2_bagfile_information": {
        "version": METADATA_VERSION, "storage_identifier": "mcap",
        "duration": {"nanoseconds": end_ns - start_ns}, "starting_time": {"nanoseconds_since_epoch": start_ns},
        "message_count": total,
        "topics_with_message_count": [
            {"topic_metadata": {"name": t, "type": types[t], "serialization_format": "cdr", "offered_qos_profiles": ""},
             "message_count": n} for t, n in counts.items()],
        "compression_format": "", "compression_mode": "",
        "relative_file_paths": [mcap_path.name],
        "files": [{"path": mcap_path.name, "starting_time": {"nanoseconds_since_epoch": start_ns},
                   "duration": {"nanoseconds": end_ns - start_ns}, "message_count": total}]}}
    (bag / "metadata.yaml").write_text(yaml.safe_dump(info, sort_keys=False))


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
