"""``irmap world``: make, check and look at world files.

    irmap world random --seed 7 --out deploy/worlds/random_7.yaml
    irmap world check deploy/worlds/test_unstructured.yaml
    irmap world show deploy/worlds/test_unstructured.yaml --out world.png
    irmap world drive deploy/worlds/test_unstructured.yaml --seed 1 --duration 600
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from irmap.framework.png import write_png
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import shipped_robot
from irmap.framework.mapping.world import GroundTruth, World, dump_world, ground_truth, load_world, random_world
from irmap.sim_pybullet.controller import CONTROLLERS, DEFAULT_CONTROLLER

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


def render(world: World, resolution: float, scale: int = 4, gt: GroundTruth | None = None) -> np.ndarray:
    """Ground truth (``gt``, when the caller has it already) as an RGB image (+y up): obstacles black, free white,
    each robot's start disc orange."""
    gt = gt if gt is not None else ground_truth(world, resolution)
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


#: a robot that moves less than this (m) and turns less than STILL_RAD between two windows stands still
STILL_M, STILL_RAD = 0.002, 0.05


def still_stretches(poses: np.ndarray, step_s: float, window_s: float = 2.0) -> tuple[float, float, float]:
    """From true poses float[N, 3] (x, y, yaw) one per step: the seconds the robot stood still in all (windows of
    ``window_s`` whose mean position moved under STILL_M and mean heading under STILL_RAD since the last one),
    the longest such stretch and when it began."""
    w = max(1, int(round(window_s / step_s)))
    n = len(poses) // w
    if n < 2:
        return 0.0, 0.0, 0.0
    xy = poses[:n * w, :2].reshape(n, w, 2).mean(1)
    yaw = np.unwrap(poses[:n * w, 2]).reshape(n, w).mean(1)
    still = (np.hypot(*(xy[1:] - xy[:-1]).T) < STILL_M) & (np.abs(yaw[1:] - yaw[:-1]) < STILL_RAD)
    best, at, run = 0, 0, 0
    for k, s in enumerate(still):
        run = run + 1 if s else 0
        if run > best:
            best, at = run, k - run + 1
    per = w * step_s
    return float(still.sum() * per), float(best * per), float((at + 1) * per if best else 0.0)


#: how near the robot's centre must pass a cell for ``irmap world drive`` to count it reached (m): half the IR
#: sensors' useful range (the shipped robot's ir.max_range, 0.30 m)
PASSED_M = K3.ir.max_range / 2


def passed_share(world: World, poses: np.ndarray, radius: float = PASSED_M, cell: float = PAPER_RESOLUTION) -> float:
    """The share of the arena's free cells (of ``cell`` m; inside an obstacle is no place to reach) whose centre
    the robot's centre passed within ``radius`` of: how much of it a drive reached, whatever was mapped (every
    fourth pose of ``poses``, float[N, >= 2])."""
    sx, sy = world.arena.size
    gx, gy = np.meshgrid(np.arange(cell / 2, sx, cell), np.arange(cell / 2, sy, cell))
    cells, pts = np.c_[gx.ravel(), gy.ravel()], np.asarray(poses)[::4, :2]
    free = ~ground_truth(world, cell).lookup(np.floor(cells[:, ::-1] / cell).astype(np.int64))  # (i, j) = (y, x)
    cells = cells[free]
    near = np.zeros(len(cells), bool)
    for k in range(0, len(pts), 500):
        d = np.hypot(cells[:, None, 0] - pts[None, k:k + 500, 0], cells[:, None, 1] - pts[None, k:k + 500, 1])
        near |= d.min(axis=1) < radius
    return float(near.mean())


#: a drawn path's colour at its start and at its end (RGB): blue to red, the time between
PATH_START, PATH_END = np.array([30, 90, 220]), np.array([220, 40, 40])


def draw_path(world: World, poses: np.ndarray, resolution: float = PAPER_RESOLUTION, scale: int = 4) -> np.ndarray:
    """:func:`render`'s image of the world with the robot's centre at each of ``poses`` (float[N, >= 2]) drawn over
    it, blue at the start to red at the end."""
    gt = ground_truth(world, resolution)
    img = render(world, resolution, scale, gt)
    h, w = img.shape[:2]
    xy = np.asarray(poses, float)[:, :2]
    col = np.floor((xy[:, 0] - gt.origin[0]) / resolution * scale).astype(int)
    row = h - 1 - np.floor((xy[:, 1] - gt.origin[1]) / resolution * scale).astype(int)
    ok = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    frac = np.linspace(0.0, 1.0, len(xy))[:, None]
    colour = np.round(PATH_START + frac * (PATH_END - PATH_START)).astype(np.uint8)
    for dr in (0, 1):  # two pixels wide: visible at a glance
        for dc in (0, 1):
            r, c = np.clip(row + dr, 0, h - 1), np.clip(col + dc, 0, w - 1)
            img[r[ok], c[ok]] = colour[ok]
    return img


def add_controller_option(p: argparse.ArgumentParser) -> None:
    """``--controller NAME``, as ``sim.controller``: for ``irmap world drive``, ``evaluate``, ``train-stage`` and ``dataset``."""
    p.add_argument("--controller", choices=list(CONTROLLERS), default=DEFAULT_CONTROLLER,
                   help="how the simulated robot drives, as sim.controller (docs/architecture.md): wander, the random "
                        "walk the shipped models were trained on, or explore, which turns towards where it has not "
                        f"been (default {DEFAULT_CONTROLLER})")


def cmd_drive(args: argparse.Namespace) -> int:
    import json

    from irmap.framework.mapping.robot import STEP_S
    from irmap.framework.progress import bar
    from irmap.sim_pybullet.simulation import Simulation

    world = load_world(args.file)
    steps = int(round(args.duration / STEP_S))
    poses = np.empty((steps, 3))
    with Simulation(world, seed=args.seed, drive=args.controller) as sim, bar(total=steps, desc="drive", unit="step",
                                                          quiet=args.quiet or args.json) as progress:
        for k in range(steps):
            poses[k] = sim.step().pose_true[:3]
            if k % 625 == 624:
                progress.update(625)
    total, longest, since = still_stretches(poses, STEP_S)
    passed = passed_share(world, poses)
    report = {"world": str(args.file), "seed": args.seed, "controller": args.controller, "duration_s": args.duration,
              "passed_share": round(passed, 4), "still_s": round(total, 3),
              "longest_still_s": round(longest, 3), "longest_still_from_s": round(since, 3),
              "final_pose": [round(float(v), 4) for v in poses[-1]]}
    if args.plot is not None:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        write_png(args.plot, draw_path(world, poses))
        report["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(report))
    else:
        if args.plot is not None:
            print(f"{args.plot}: the robot's path over the ground truth, blue at the start to red at the end")
        print(f"{args.file}, seed {args.seed}, {args.duration:g} simulated s driven by the {args.controller} "
              f"controller: the robot passed within {PASSED_M:g} m of {passed:.1%} of the arena's free cells and "
              f"stood still {total:g} s in "
              f"all, {longest:g} s at most" + (f" (from {since:g} s)" if longest else "")
              + f"; it ended at ({poses[-1][0]:.3f}, {poses[-1][1]:.3f})")
    return 0


WORLD_EPILOG = """\
examples:
  irmap world random --seed 7 --out my_arena.yaml
  irmap world check my_arena.yaml
  irmap world show my_arena.yaml --out my_arena.png
  irmap world drive my_arena.yaml --seed 1 --duration 600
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

    d = ws.add_parser("drive", help="drive a world with the simulator's controller and say how much of it the robot "
                                    "reached and where it stood still",
                      description="Drive the world as a session's simulator would (the same physics, controller and\n"
                                  "seed, no bus, no learners) and report the share of the arena's free cells the\n"
                                  f"robot's centre passed within {PASSED_M:g} m of, and how long it stood still: 2 s\n"
                                  f"windows whose mean position moved under {STILL_M * 1000:g} mm and heading under "
                                  f"{STILL_RAD:g} rad.\nA long stretch is a pinned robot (docs/results.md, \"The "
                                  "robot gets pinned\"):\nits later maps are its earlier ones.",
                      epilog="example:\n  irmap world random --seed 100037 --out arena37.yaml\n"
                             "  irmap world drive arena37.yaml --seed 200037 --duration 600\n"
                             "  irmap world drive arena37.yaml --seed 200037 --duration 600 --controller explore "
                             "--plot path.png",
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    d.add_argument("file", type=Path, metavar="FILE", help="the world file (YAML)")
    d.add_argument("--seed", type=int, default=1, help="the simulator's seed, as sim.seed (default 1)")
    d.add_argument("--duration", type=float, default=600.0, metavar="S", help="simulated seconds (default 600)")
    add_controller_option(d)
    d.add_argument("--plot", type=Path, metavar="PNG",
                   help="also draw the robot's path over the ground truth in this PNG (blue at the start, red at "
                        "the end)")
    d.add_argument("--json", action="store_true", help="print the result as JSON")
    d.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=cmd_drive)
