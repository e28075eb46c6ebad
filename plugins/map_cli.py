"""``irmap map get|save``: the current maps of a running session, asked of its grid node.

    irmap map get                       # one line per learner stream
    irmap map get --json                # the same, for scripts
    irmap map save out/now              # out/now_<learner>.npz + ROS .yaml/.pgm
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from irmap.framework import codec
from irmap.framework.errors import DecodeError, ExitCode, LaunchError
from irmap.framework.messages import DEFAULT_ROBOT_ID, MapSnapshot
from irmap.framework.mapping.occupancy import save_npz, save_ros_map
from irmap.plugins.swap_cli import ZENOH_TIMEOUT

GET_EPILOG = """\
--json prints one object:
  {"session": "demo", "robot": "k3", "maps": [{"learner": "classic", "seq": 1234,
    "shape": [46, 62], "resolution": 0.025, "origin": [-0.1, -0.1], "cells_observed": 2017}, ...]}
(shape: rows, columns; origin: x, y of the outer corner of cell [0, 0], m; seq: the last scan integrated)

examples:
  irmap map get
  irmap map get --learner nn --session demo --json
"""

SAVE_EPILOG = """\
--json prints one object:
  {"session": "demo", "robot": "k3", "maps": [{"learner": "classic", "seq": 1234,
    "files": ["out/now_classic.npz", "out/now_classic.yaml", "out/now_classic.pgm"]}, ...]}

example:
  irmap map save out/now            # out/now_<learner>.npz, .yaml and .pgm
"""


def fetch(session: str | None, robot: str, learner: str, timeout: float) -> tuple[str, list[MapSnapshot]]:
    from irmap.framework.cli import session_client

    bus, entry = session_client(session)
    with bus:
        replies = bus.query(MapSnapshot.key_pattern(entry.session, robot=robot, learner=learner), timeout=timeout)
    maps = []
    for r in replies:
        if r.encoding == "error" and r.payload == ZENOH_TIMEOUT:
            continue  # Zenoh's own: no answer in time, not a refusal
        if r.encoding == "error":
            raise LaunchError(f"the grid refused the map request: {r.payload.decode(errors='replace')}",
                              exit_code=ExitCode.REFUSED)
        try:
            msg = codec.decode(r.payload, r.encoding)
        except DecodeError as exc:
            raise LaunchError(f"undecodable map from {r.key}", [str(exc)], exit_code=ExitCode.FAILURE) from None
        if isinstance(msg, MapSnapshot):
            maps.append(msg)
    if not maps:
        raise LaunchError(f"no map for learner {learner!r} of robot {robot!r} in session {entry.session!r}",
                          ["is a grid node running, and does it map that learner? (irmap nodes)"])
    return entry.session, sorted(maps, key=lambda m: m.learner)


def cmd_get(args: argparse.Namespace) -> int:
    session, maps = fetch(args.session, args.robot, args.learner, args.timeout)
    if args.json:
        print(json.dumps({"session": session, "robot": args.robot, "maps": [
            {"learner": m.learner, "seq": m.seq, "shape": list(m.logodds.shape), "resolution": m.resolution,
             "origin": [float(v) for v in m.origin], "cells_observed": int(np.count_nonzero(m.observed))}
            for m in maps]}, indent=2))
        return 0
    print(f"session {session}: {len(maps)} map(s)")
    for m in maps:
        h, w = m.logodds.shape
        print(f"{m.learner:<12} scan {m.seq:>6}  {h} x {w} cells of {m.resolution:g} m, origin "
              f"({m.origin[0]:.3f}, {m.origin[1]:.3f}), {int(np.count_nonzero(m.observed))} observed")
    return 0


def cmd_save(args: argparse.Namespace) -> int:
    session, maps = fetch(args.session, args.robot, args.learner, args.timeout)
    args.stem.parent.mkdir(parents=True, exist_ok=True)
    saved = []
    for m in maps:
        stem = args.stem.with_name(f"{args.stem.name}_{m.learner}")
        observed = m.observed.astype(bool)
        save_npz(stem.with_suffix(".npz"), m.logodds, observed, m.resolution, m.origin)
        written = [stem.with_suffix(".npz")]
        if observed.any():
            written += list(save_ros_map(stem, m.logodds, observed, m.resolution, m.origin))
        saved.append({"learner": m.learner, "seq": m.seq, "files": [str(w) for w in written]})
        if not args.json:
            print(f"{m.learner}: scan {m.seq} -> {', '.join(map(str, written))}")
    if args.json:
        print(json.dumps({"session": session, "robot": args.robot, "maps": saved}, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="the current maps of a running session (from its grid node)",
                       description="Ask the grid node of a running session for the current map of each learner\n"
                                   "stream: get prints them, save writes them.",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    acts = p.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    for name, func, helptext, about, epilog in (
            ("get", cmd_get, "print each learner stream's current map",
             "Print one line per learner stream of the running session: the last scan its map\n"
             "integrated, its size in cells, the cell size, its origin and how many cells are\n"
             "observed.", GET_EPILOG),
            ("save", cmd_save, "write STEM_<learner>.npz and the ROS map_server pair",
             "Write each learner stream's current map as STEM_<learner>.npz (logodds, observed,\n"
             "resolution, origin) and, once it has observed a cell, the ROS map_server pair\n"
             "STEM_<learner>.yaml and .pgm.", SAVE_EPILOG)):
        a = acts.add_parser(name, help=helptext, description=about, epilog=epilog,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        if name == "save":
            a.add_argument("stem", type=Path, help="path prefix, e.g. out/now")
        a.add_argument("--learner", default="*", help="one learner stream (default: all)")
        a.add_argument("--robot", default=DEFAULT_ROBOT_ID, help=f"the robot whose maps (default {DEFAULT_ROBOT_ID})")
        a.add_argument("--session", help="which session, when several run")
        a.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the grid (default 5)")
        a.add_argument("--json", action="store_true", help="print JSON (the shape below) for scripts")
        a.set_defaults(func=func)
