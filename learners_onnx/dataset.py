"""``irmap dataset``: training data for the learned inverse sensor models (the paper's section IV-A).

The robot drives each world with the simulator's Wanderer; every ``every``-th
scan records the nine raw readings, the true pose, the cells in range
(:func:`learners_onnx.features.cells_in_range` on the paper's 2.5 cm lattice)
and each cell's ground-truth occupancy. Written as one compact npz::

    ir (S, 9) f4, pose (S, 3) f8, world (S,) i2    one row per scan
    scan_index (N,) i4, cells (N, 2) i4, labels (N,) u1    one row per (scan, cell)
    meta                                            a JSON string (worlds with sha256, seed, ...)

World ``k`` (0 = the first ``--world``) is driven with simulator seed
``seed + k``; ``--random-worlds N`` adds ``random_world(seed + k)`` arenas.
Same arguments, same bytes (the zip entries carry a fixed date).

    irmap dataset --world deploy/worlds/train_square.yaml --duration 240 --every 4 --seed 0 --out data.npz
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from irmap.framework import installed_version
from irmap.framework.errors import IrmapError
from irmap.framework.mapping.robot import DEFAULT_ROBOT, RobotDescription, robot_arg, shipped_robot, shipped_robots
from irmap.learners_onnx.features import cells_in_range
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.world import World, ground_truth, load_world, random_world
from irmap.sim_pybullet.controller import DEFAULT_CONTROLLER

_ARRAYS = ("ir", "pose", "world", "scan_index", "cells", "labels")


class DatasetError(IrmapError):
    """A dataset file cannot be read or does not hold what a dataset holds."""


@dataclass
class Dataset:
    ir: np.ndarray  # float32 (S, 9)
    pose: np.ndarray  # float64 (S, 3) true pose
    world: np.ndarray  # int16 (S,) index into meta["worlds"]
    scan_index: np.ndarray  # int32 (N,)
    cells: np.ndarray  # int32 (N, 2) global (i, j)
    labels: np.ndarray  # uint8 (N,) 1 = occupied
    meta: dict = field(default_factory=dict)

    @property
    def n_scans(self) -> int:
        return len(self.ir)

    def to_bytes(self) -> bytes:
        """The npz, deterministically: entries in a fixed order with a fixed date, deflated."""
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            items = [(k, getattr(self, k)) for k in _ARRAYS]
            items.append(("meta", np.array(json.dumps(self.meta, sort_keys=True))))
            for k, arr in items:
                info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                one = io.BytesIO()
                np.lib.format.write_array(one, np.asarray(arr) if np.ndim(arr) == 0 else np.ascontiguousarray(arr),
                                          allow_pickle=False)
                zf.writestr(info, one.getvalue())
        return buf.getvalue()

    def save(self, path: str | Path) -> str:
        """Write the npz; returns the sha256 of its bytes."""
        data = self.to_bytes()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        return hashlib.sha256(data).hexdigest()

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in (*_ARRAYS, "meta") if k not in z.files]
                if missing:
                    raise DatasetError(f"{path}: not an irmap dataset", [f"missing array {k!r}" for k in missing])
                arrays = {k: z[k] for k in _ARRAYS}
                meta = json.loads(str(z["meta"].reshape(-1)[0]))
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise DatasetError(f"{path}: cannot read the dataset: {exc}") from None
        return cls(**arrays, meta=meta)


def world_sha256(world: World, path: str | Path | None = None) -> str:
    """sha256 of the world file's bytes, or of the YAML ``irmap world random`` would write."""
    if path is not None:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    from irmap.framework.mapping.world import dump_world

    return hashlib.sha256(dump_world(world).encode()).hexdigest()


def _drive(world: World, sim_seed: int, duration_s: float, every: int, resolution: float, bar,
           robot: RobotDescription, controller: str):
    from irmap.sim_pybullet.simulation import Simulation

    gt = ground_truth(world, resolution)
    irs, poses, cells, sidx = [], [], [], []
    with Simulation(world, sim_seed, robot=robot, drive=controller) as sim:
        n_steps = int(round(duration_s / sim.step_s))
        for step in range(1, n_steps + 1):
            s = sim.step()
            if bar is not None:
                bar.update(1)
            if step % every:
                continue
            c = cells_in_range(s.pose_true, resolution, robot=robot)
            c = c[gt.inside(c)]  # beyond the walls is outside the world, not free space
            sidx.append(np.full(len(c), len(irs), np.int32))
            irs.append(s.ir.astype(np.float32))
            poses.append(s.pose_true.astype(np.float64))
            cells.append(c)
    cells_arr = np.concatenate(cells) if cells else np.zeros((0, 2), np.int32)
    return (np.array(irs, np.float32).reshape(-1, robot.n_ir), np.array(poses, np.float64).reshape(-1, 3),
            np.concatenate(sidx) if sidx else np.zeros(0, np.int32), cells_arr,
            gt.lookup(cells_arr).astype(np.uint8))


def make_dataset(worlds, duration_s: float, seed: int = 0, every: int = 1, *,
                 resolution: float = PAPER_RESOLUTION, progress: bool = False,
                 robot: RobotDescription | None = None, controller: str = DEFAULT_CONTROLLER) -> Dataset:
    """Drive each world for ``duration_s`` simulated seconds (sim seed ``seed + k``) and record every ``every``-th scan.

    ``worlds``: World objects or paths of world files, in order. ``robot``: the robot that drives
    (default the shipped Khepera III); its name is recorded in ``meta["robot"]`` (absent for the Khepera
    III), and ``irmap train`` writes it into the model's ``irmap.robot``. ``controller``: how it drives
    (``sim.controller``), recorded in ``meta["controller"]`` when it is not the default.
    """
    robot = robot or shipped_robot()
    if every < 1 or not duration_s > 0:
        raise ValueError(f"need every >= 1 and duration_s > 0, got {every}, {duration_s}")
    loaded: list[tuple[World, Path | None]] = []
    for w in worlds:
        if isinstance(w, World):
            loaded.append((w, None))
        else:
            loaded.append((load_world(w), Path(w)))
    from irmap.framework.mapping.robot import STEP_S

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(loaded) * int(round(duration_s / STEP_S)), desc="dataset", unit="step")
    parts = []
    try:
        for k, (w, path) in enumerate(loaded):
            if bar is not None:
                bar.set_postfix_str(w.name)
            parts.append(_drive(w, seed + k, duration_s, every, resolution, bar, robot, controller))
    finally:
        if bar is not None:
            bar.close()
    offset, ir, pose, widx, sidx, cells, labels = 0, [], [], [], [], [], []
    for k, (i_, p_, s_, c_, l_) in enumerate(parts):
        ir.append(i_), pose.append(p_), widx.append(np.full(len(i_), k, np.int16))
        sidx.append(s_ + offset), cells.append(c_), labels.append(l_)
        offset += len(i_)
    meta = {
        "worlds": [{"name": w.name, "sha256": world_sha256(w, path), "file": str(path) if path else None,
                    "sim_seed": seed + k} for k, (w, path) in enumerate(loaded)],
        "seed": int(seed), "duration_s": float(duration_s), "resolution": float(resolution),
        "every": int(every), "irmap_version": installed_version("unknown"),
    }
    if robot.name != DEFAULT_ROBOT:  # absent: the Khepera III, so the shipped datasets keep their sha256
        meta["robot"] = robot.name
    if controller != DEFAULT_CONTROLLER:  # absent for the wanderer, likewise
        meta["controller"] = controller
    return Dataset(np.concatenate(ir), np.concatenate(pose), np.concatenate(widx), np.concatenate(sidx).astype(np.int32),
                   np.concatenate(cells).astype(np.int32), np.concatenate(labels).astype(np.uint8), meta)


def cmd_dataset(args: argparse.Namespace) -> int:
    worlds: list = list(args.world or [])
    for p in worlds:
        if not Path(p).is_file():
            raise DatasetError(f"world file {p} does not exist")
    worlds += [random_world(args.seed + len(worlds) + k) for k in range(args.random_worlds)]
    if not worlds:
        raise DatasetError("no world: give --world FILE and/or --random-worlds N")
    from irmap.framework.progress import enabled

    ds = make_dataset(worlds, args.duration, args.seed, args.every, progress=enabled(args.quiet),
                      robot=robot_arg(args.robot), controller=args.controller)
    sha = ds.save(args.out)
    occ = float(ds.labels.mean()) if len(ds.labels) else float("nan")
    print(f"{args.out}: {ds.n_scans} scans, {len(ds.labels)} cells ({occ:.3f} occupied) from "
          f"{', '.join(w['name'] for w in ds.meta['worlds'])}; sha256 {sha}")
    return 0


DATASET_DESCRIPTION = """\
Record training data for the learned inverse sensor models (the paper's
section IV-A). The simulated robot wanders each world (or explores it:
--controller explore); every k-th scan records the nine raw IR readings, the
true pose, the cells in range on the paper's 2.5 cm lattice and each cell's
ground-truth occupancy, all into one npz. World k (0 = the first --world) is driven with simulator seed seed + k;
--random-worlds N adds generated arenas. The same arguments write the same
bytes."""

DATASET_EPILOG = """\
the npz holds:
  ir (S, 9) f4, pose (S, 3) f8, world (S,) i2        one row per scan
  scan_index (N,) i4, cells (N, 2) i4, labels (N,) u1  one row per (scan, cell); 1 = occupied
  meta                                                JSON: worlds with their sha256, seed, ...

example:
  irmap dataset --world deploy/worlds/train_square.yaml --duration 240 --every 4 --seed 0 --out data.npz

Needs the training stack (the train extra). A progress bar is drawn on a terminal only.
"""


def register(sub: argparse._SubParsersAction) -> None:
    from irmap.sim_pybullet.cli import add_controller_option

    p = sub.add_parser("dataset", help="record IR scans, cells in range and their ground truth for training",
                       description=DATASET_DESCRIPTION, epilog=DATASET_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", type=Path, action="append", metavar="FILE", help="world file to drive (repeatable)")
    p.add_argument("--random-worlds", "--worlds", dest="random_worlds", type=int, default=0, metavar="N",
                   help="also drive N generated arenas, random_world(seed + k)")
    p.add_argument("--duration", type=float, default=120.0, help="simulated seconds per world (default 120)")
    p.add_argument("--every", type=int, default=1, help="record every k-th scan (default 1)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed of the first world (default 0)")
    p.add_argument("--out", type=Path, required=True, help="the npz to write")
    p.add_argument("--robot", default=DEFAULT_ROBOT, metavar="NAME|FILE",
                   help=f"the robot that drives: a shipped one ({', '.join(shipped_robots())}) or a description "
                        f"file (docs/robots.md; default {DEFAULT_ROBOT})")
    add_controller_option(p)
    p.set_defaults(func=cmd_dataset)  # --quiet: every command has it (irmap.framework.progress.add_quiet)


def run_standalone(register_fn, argv: list[str] | None) -> int:
    """Run one command registered by ``register_fn`` outside ``irmap`` (``python -m ...``), as ``irmap`` would."""
    import sys

    from irmap.framework.progress import add_quiet

    parser = argparse.ArgumentParser(prog="irmap")
    sub = parser.add_subparsers(dest="command", required=True)
    register_fn(sub)
    add_quiet(parser)
    name = next(iter(sub.choices))
    args = parser.parse_args([name, *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except IrmapError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    raise SystemExit(run_standalone(register, None))
