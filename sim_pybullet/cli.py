"""``irmap world``: make, check and look at world files.

    irmap world random --seed 7 --out deploy/worlds/random_7.yaml
    irmap world check deploy/worlds/test_unstructured.yaml
    irmap world show deploy/worlds/test_unstructured.yaml --out world.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from irmap.framework.png import write_png
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import shipped_robot
from irmap.framework.mapping.world import World, dump_world, ground_truth, load_world, random_world

#: the shipped Khepera III's description (deploy/robots/khepera3.yaml)
K3 = shipped_robot()


def cmd_random(args: argparse.Namespace) -> int:
    world = random_world(args.seed, size=tuple(args.size), n=args.obstacles, name=args.name)
    text = dump_world(world)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    load_world(args.out)  # what we wrote must read back as a valid world
    print(f"{args.out}: {world.name}, {len(world.obstacles)} obstacles in {args.size[0]} x {args.size[1]} m")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    for path in args.files:
        w = load_world(path)
        robots = f", {len(w.robots)} robots" if w.robots else ""
        print(f"{path}: ok: {w.name}, {w.arena.size[0]} x {w.arena.size[1]} m, {len(w.obstacles)} obstacles{robots}")
    return 0


def render(world: World, resolution: float, scale: int = 4) -> np.ndarray:
    """Ground truth as an RGB image (+y up): obstacles black, free white, each robot's start disc orange."""
    gt = ground_truth(world, resolution)
    rgb = np.where(gt.occupied[..., None], 0, 255).astype(np.uint8).repeat(3, axis=2)
    h, w = gt.occupied.shape
    yy, xx = np.mgrid[0:h, 0:w]
    cx = gt.origin[0] + (xx + 0.5) * resolution
    cy = gt.origin[1] + (yy + 0.5) * resolution
    for _id, (sx, sy, _) in world.starts():
        rgb[(cx - sx) ** 2 + (cy - sy) ** 2 <= K3.body.radius**2] = (240, 140, 30)
    return np.kron(rgb[::-1], np.ones((scale, scale, 1), dtype=np.uint8))


def cmd_show(args: argparse.Namespace) -> int:
    world = load_world(args.file)
    out = args.out or args.file.with_suffix(".png")
    write_png(out, render(world, args.resolution))
    print(f"{out}: ground truth of {world.name} at {args.resolution} m per cell")
    return 0


WORLD_EPILOG = """\
examples:
  irmap world random --seed 7 --out my_arena.yaml
  irmap world check my_arena.yaml
  irmap world show my_arena.yaml --out my_arena.png
"""


def register_world(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("world", help="make, check and look at world files",
                       description="Make, check and look at world files. World files are YAML (docs/worlds.md);\n"
                                   "errors name file:line and field.",
                       epilog=WORLD_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ws = p.add_subparsers(dest="world_command", metavar="ACTION", required=True)

    r = ws.add_parser("random", help="write a random valid arena (boxes, cylinders, polygons)",
                      description="Write a random arena of boxes, cylinders and star polygons that loads as\n"
                                  "a valid world (docs/worlds.md). The same seed writes the same file.",
                      epilog="example:\n  irmap world random --seed 7 --out my_arena.yaml",
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--seed", type=int, required=True, help="the same seed gives the same world")
    r.add_argument("--out", type=Path, required=True, help="YAML file to write")
    r.add_argument("--size", type=float, nargs=2, default=[1.6, 1.2], metavar=("SX", "SY"),
                   help="arena size in metres (default 1.6 1.2)")
    r.add_argument("--obstacles", type=int, default=8, help="number of obstacles (default 8)")
    r.add_argument("--name", help="world name (default random_<seed>)")
    r.set_defaults(func=cmd_random)

    c = ws.add_parser("check", help="validate world files",
                      description="Load each world file as a session would and print its size and obstacles,\n"
                                  "or every problem with its file:line and field (exit status 2).",
                      epilog="example:\n  irmap world check deploy/worlds/*.yaml",
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("files", type=Path, nargs="+", metavar="FILE", help="world files (YAML)")
    c.set_defaults(func=cmd_check)

    s = ws.add_parser("show", help="draw a world's ground truth as a PNG",
                      description="Draw the world's ground-truth grid as a PNG: obstacles black, free space\n"
                                  "white, the robot's start disc orange; +y up.",
                      epilog="example:\n  irmap world show deploy/worlds/test_unstructured.yaml --out world.png",
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("file", type=Path, metavar="FILE", help="the world file (YAML)")
    s.add_argument("--out", type=Path, help="PNG to write (default: beside the world file)")
    s.add_argument("--resolution", type=float, default=PAPER_RESOLUTION, help="cell size in metres (default 0.025)")
    s.set_defaults(func=cmd_show)
