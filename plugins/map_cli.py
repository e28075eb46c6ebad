"""``irmap map get|save``: the current maps of a running session, asked of its grid node.

    irmap map get                       # one line per learner stream
    irmap map save out/now              # out/now_<learner>.npz + ROS .yaml/.pgm
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from irmap.framework import codec
from irmap.framework.bus import Bus
from irmap.framework.errors import DecodeError, LaunchError
from irmap.framework.messages import MapSnapshot
from irmap.framework.sessions import find
from irmap.framework.mapping.occupancy import save_npz, save_ros_map


def fetch(session: str | None, robot: str, learner: str, timeout: float) -> tuple[str, list[MapSnapshot]]:
    entry = find(session)
    with Bus.client(entry.endpoints, auth=entry.credentials) as bus:
        replies = bus.query(MapSnapshot.key_pattern(entry.session, robot=robot, learner=learner), timeout=timeout)
    maps = []
    for r in replies:
        if r.encoding == "error":
            raise LaunchError(f"the grid refused: {r.payload.decode(errors='replace')}")
        try:
            msg = codec.decode(r.payload, r.encoding)
        except DecodeError as exc:
            raise LaunchError(f"undecodable map from {r.key}", [str(exc)]) from None
        if isinstance(msg, MapSnapshot):
            maps.append(msg)
    if not maps:
        raise LaunchError(f"no map for learner {learner!r} of robot {robot!r} in session {entry.session!r}",
                          ["is a grid node running, and does it map that learner? (irmap nodes)"])
    return entry.session, sorted(maps, key=lambda m: m.learner)


def cmd_get(args: argparse.Namespace) -> int:
    session, maps = fetch(args.session, args.robot, args.learner, args.timeout)
    print(f"session {session}: {len(maps)} map(s)")
    for m in maps:
        h, w = m.logodds.shape
        print(f"{m.learner:<12} scan {m.seq:>6}  {h} x {w} cells of {m.resolution:g} m, origin "
              f"({m.origin[0]:.3f}, {m.origin[1]:.3f}), {int(np.count_nonzero(m.observed))} observed")
    return 0


def cmd_save(args: argparse.Namespace) -> int:
    _, maps = fetch(args.session, args.robot, args.learner, args.timeout)
    args.stem.parent.mkdir(parents=True, exist_ok=True)
    for m in maps:
        stem = args.stem.with_name(f"{args.stem.name}_{m.learner}")
        observed = m.observed.astype(bool)
        save_npz(stem.with_suffix(".npz"), m.logodds, observed, m.resolution, m.origin)
        written = [stem.with_suffix(".npz")]
        if observed.any():
            written += list(save_ros_map(stem, m.logodds, observed, m.resolution, m.origin))
        print(f"{m.learner}: scan {m.seq} -> {', '.join(map(str, written))}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="the current maps of a running session (from its grid node)")
    acts = p.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    for name, func, helptext in (("get", cmd_get, "print each learner stream's current map"),
                                 ("save", cmd_save, "write STEM_<learner>.npz and the ROS map_server pair")):
        a = acts.add_parser(name, help=helptext)
        if name == "save":
            a.add_argument("stem", type=Path, help="path prefix, e.g. out/now")
        a.add_argument("--learner", default="*", help="one learner stream (default: all)")
        a.add_argument("--robot", default="k3")
        a.add_argument("--session", help="which session, when several run")
        a.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the grid (default 5)")
        a.set_defaults(func=func)
