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


IMPORT_DESCRIPTION = """\
Read a ROS map_server map (its YAML file and the PGM or PNG it names, as nav2's
map_server reads them: negate, occupied_thresh, free_thresh, mode trinary, scale
or raw) into irmap's map form: --out writes it as an .npz (logodds, observed,
resolution, origin), known cells observed at log-odds logit(occupancy / 100)
clamped to +-10. --score scores irmap maps (.npz files: a session's
maps/<stream>.npz) against it with equation (10), the imported map taken as the
truth: over the cells it knows and the map observed; coverage is the share of
its known cells the map observed. Both must share irmap's lattice (one
resolution, origins whole cells apart)."""

IMPORT_EPILOG = """\
--json prints one object:
  {"map": "lab.yaml", "mode": "trinary", "shape": [H, W], "resolution": 0.025, "origin": [x, y],
   "cells_known": N, "cells_occupied": N, "out": "lab.npz" or null,
   "scores": {"out/demo/maps/classic.npz": {"fitness_all": ..., "fitness_occupied": ..., "cells_scored": ...,
              "coverage": ...}}}

examples:
  irmap import-map lab.yaml --out lab.npz
  irmap import-map out/demo/maps/classic.yaml --score out/demo/maps/nn.npz out/demo/maps/nn_plus.npz
"""


def cmd_import_map(args: argparse.Namespace) -> int:
    from irmap.framework.errors import ManifestError
    from irmap.framework.mapping.occupancy import load_npz
    from irmap.framework.mapping.ros_map import load_ros_map, score_against

    if args.out is None and not args.score:
        raise ManifestError("irmap import-map: nothing to do", ["give --out FILE.npz, --score MAP.npz..., or both"])
    dense, meta = load_ros_map(args.map)
    if args.out is not None:
        save_npz(args.out, dense.logodds, dense.observed, dense.resolution, dense.origin)
    scores = {}
    for path in args.score:
        try:
            scores[str(path)] = score_against(load_npz(path), dense)
        except (OSError, ValueError, KeyError) as exc:
            raise ManifestError(f"{path}: cannot be scored against {args.map}", [str(exc)]) from None
    known = dense.observed
    report = {"map": str(args.map), "mode": meta["mode"], "shape": list(dense.logodds.shape),
              "resolution": dense.resolution, "origin": [float(v) for v in dense.origin],
              "cells_known": int(known.sum()), "cells_occupied": int((known & (dense.logodds > 0)).sum()),
              "out": str(args.out) if args.out is not None else None, "scores": scores}
    if args.json:
        print(json.dumps(report, indent=1))
        return ExitCode.OK
    print(f"{args.map}: {meta['mode']}, {report['shape'][1]} x {report['shape'][0]} cells of {dense.resolution} m, "
          f"{report['cells_known']} known ({report['cells_occupied']} occupied)"
          + (f"; wrote {args.out}" if args.out is not None else ""))
    for path, s in scores.items():
        print(f"  {path}: fitness all {s['fitness_all']:.4f} occupied {s['fitness_occupied']:.4f} over "
              f"{s['cells_scored']} cells, coverage {s['coverage']:.2f}")
    return ExitCode.OK


def register_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-map", help="read a ROS map_server map (YAML + PGM/PNG) into irmap's form; score maps "
                                          "against it", description=IMPORT_DESCRIPTION, epilog=IMPORT_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path, metavar="FILE.yaml", help="the map_server YAML file")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.npz", help="write it as irmap's .npz map")
    p.add_argument("--score", type=Path, nargs="+", default=[], metavar="MAP.npz",
                   help="irmap maps to score against it (equation 10, the imported map as the truth)")
    p.add_argument("--json", action="store_true", help="print JSON (the shape below) for scripts")
    p.set_defaults(func=cmd_import_map)
