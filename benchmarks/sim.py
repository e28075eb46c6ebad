"""``irmap bench sim``: the simulator's real-time factor, variants side by side.

    irmap bench sim                          # 30 simulated s in each shipped world
    irmap bench sim --duration 10 --worlds demo
    irmap bench sim --variants default before --breakdown

The real-time factor (RTF) is simulated seconds per wall second of one
:class:`~sim_pybullet.simulation.Simulation` stepping with its nine IR sensors
and the wandering controller, as the ``sim`` node runs it (without the bus).
The variants of a world run in the same process, in turns of one simulated
second each, so that a change of load on a shared machine falls on all of
them alike; the table gives each one's RTF and its ratio to the default's.
Timings are of one core: PyBullet's DIRECT client is single-threaded, and the
process is pinned to one CPU, so that a thread a numeric library might start
(none does for arrays this small) shares that CPU rather than adding another.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from irmap.framework.bench import Benchmark, BenchError, Results, pin_one_cpu, progress_bar
from irmap.framework.paths import shipped
from irmap.framework.mapping.robot import STEP_S

DEFAULT_WORLDS = ("demo", "train_square", "test_unstructured")
#: Variants run one after the other, each for this many simulated seconds at a time.
TURN_S = 1.0


@dataclass(frozen=True)
class Variant:
    name: str
    what: str
    physics: dict = field(default_factory=dict)  # Physics(**physics)
    cone: tuple[int, float] | None = None  # IRCone(rays, aperture_deg)


VARIANTS = {v.name: v for v in (
    Variant("default", "1 step of 16 ms, pyramid friction, 10 iterations, 1 ray"),
    Variant("before", "the physics before: 4 substeps of 4 ms, cone friction", dict(substeps=4, cone_friction=True)),
    Variant("substeps2", "2 substeps of 8 ms", dict(substeps=2)),
    Variant("substeps4", "4 substeps of 4 ms", dict(substeps=4)),
    Variant("iters50", "50 solver iterations (Bullet's default)", dict(solver_iterations=50)),
    Variant("cone", "IR cone: 5 rays over 10 deg per sensor", cone=(5, 10.0)),
)}
DEFAULT_VARIANTS = ("default", "before", "substeps2", "iters50", "cone")


def resolve_world(name: str) -> Path:
    """A world file's path, or a shipped world's name (``demo`` is deploy/worlds/demo.yaml)."""
    path = Path(name)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        return path
    candidate = shipped(f"worlds/{name}.yaml")
    if candidate.is_file():
        return candidate
    known = ", ".join(sorted(p.stem for p in candidate.parent.glob("*.yaml")))
    raise BenchError(f"bench: no world {name!r}", [f"give a world file (.yaml) or a shipped world's name: {known}"])


def _make(world, seed: int, v: Variant):
    from irmap.sim_pybullet.sensors import IRCone
    from irmap.sim_pybullet.simulation import Physics, Simulation

    cone = IRCone(rays=v.cone[0], aperture_deg=v.cone[1]) if v.cone else None
    return Simulation(world, seed, physics=Physics(**v.physics), ir_cone=cone)


def measure(world, variants: list[Variant], duration_s: float, seed: int = 0) -> dict[str, float]:
    """Real-time factor of each variant, stepping ``duration_s`` simulated seconds in turns."""
    sims = {v.name: _make(world, seed, v) for v in variants}
    try:
        wall = dict.fromkeys(sims, 0.0)
        n_steps = int(round(duration_s / STEP_S))
        turn = max(1, int(round(TURN_S / STEP_S)))
        done = 0
        while done < n_steps:
            k = min(turn, n_steps - done)
            for name, sim in sims.items():
                step = sim.step
                t0 = time.perf_counter()
                for _ in range(k):
                    step()
                wall[name] += time.perf_counter() - t0
            done += k
        return {name: n_steps * STEP_S / wall[name] for name in sims}
    finally:
        for sim in sims.values():
            sim.close()


class _TimedPhysics:
    """Stands for the ``pybullet`` module inside simulation.py, timing ``stepSimulation``."""

    def __init__(self, module, acc: dict[str, float]):
        self._p, self._acc = module, acc

    def __getattr__(self, name):
        return getattr(self._p, name)

    def stepSimulation(self, **kw):  # noqa: N802 (pybullet's name)
        t0 = time.perf_counter()
        out = self._p.stepSimulation(**kw)
        self._acc["physics (Bullet step)"] += time.perf_counter() - t0
        return out


def _timed(fn, acc: dict[str, float], key: str):
    def wrapper(*args, **kw):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        acc[key] += time.perf_counter() - t0
        return out
    return wrapper


def breakdown(world, duration_s: float, seed: int = 0) -> tuple[dict[str, float], float]:
    """Wall time per step (s) of the default simulator's parts, and the whole step's."""
    from irmap.sim_pybullet import simulation

    keys = ["controller (Wanderer)", "motors (set_wheels)", "physics (Bullet step)", "pose", "ray geometry",
            "ray cast (Bullet)", "hits to distances", "sensor model (lookup, noise)", "odometry (encoders)"]
    acc = dict.fromkeys(keys, 0.0)
    sim = _make(world, seed, VARIANTS["default"])
    real_p = simulation.p
    try:
        sim.controller = _timed(sim.controller, acc, keys[0])
        sim.robot.set_wheels = _timed(sim.robot.set_wheels, acc, keys[1])
        sim.robot.pose_tuple = _timed(sim.robot.pose_tuple, acc, keys[3])
        sim._fan.world = _timed(sim._fan.world, acc, keys[4])
        sim.ir_scene.cast = _timed(sim.ir_scene.cast, acc, keys[5])
        sim.table_distances = _timed(sim.table_distances, acc, keys[6])  # less geometry and cast, below
        sim.ir_model.read = _timed(sim.ir_model.read, acc, keys[7])
        sim.odom.update = _timed(sim.odom.update, acc, keys[8])
        sim.robot.wheel_angles_tuple = _timed(sim.robot.wheel_angles_tuple, acc, keys[8])
        simulation.p = _TimedPhysics(real_p, acc)
        n = int(round(duration_s / STEP_S))
        t0 = time.perf_counter()
        for _ in range(n):
            sim.step()
        total = time.perf_counter() - t0
    finally:
        simulation.p = real_p
        sim.close()
    acc[keys[6]] -= acc[keys[4]] + acc[keys[5]]
    acc["rest (step, timers)"] = total - sum(acc.values())
    return {k: v / n for k, v in acc.items()}, total / n


def cmd_bench_sim(args: argparse.Namespace) -> Results:
    from irmap.framework.mapping.world import load_world

    if not args.duration > 0:
        raise BenchError("bench sim: --duration must be > 0")
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        raise BenchError(f"bench sim: unknown variant(s) {', '.join(unknown)}", [f"known: {', '.join(VARIANTS)}"])
    names = list(dict.fromkeys(["default", *args.variants]))  # the default first: ratios are to it
    variants = [VARIANTS[n] for n in names]
    worlds = [(name, load_world(resolve_world(name))) for name in args.worlds]
    cpu = pin_one_cpu() if args.pin else None
    figures: dict = {
        "duration_s": args.duration, "seed": args.seed, "pinned_cpu": cpu, "cpus": os.cpu_count(),
        "variants": [{"name": v.name, "what": v.what} for v in variants], "worlds": [], "breakdown": None}
    with progress_bar(len(worlds) + bool(args.breakdown), "bench sim", "world", quiet=args.quiet) as bar:
        for name, world in worlds:
            rtf = measure(world, variants, args.duration, args.seed)
            figures["worlds"].append({"world": name, "rtf": rtf, "ratio": {n: rtf[n] / rtf["default"] for n in names}})
            bar.update(1)
        if args.breakdown:
            name, world = worlds[0]
            parts, total = breakdown(world, args.duration, args.seed)
            figures["breakdown"] = {"world": name, "step_us": total * 1e6, "rtf": STEP_S / total,
                                    "parts": [{"part": k, "us": sec * 1e6, "share": sec / total}
                                              for k, sec in parts.items()]}
            bar.update(1)
    return Results(figures, table(figures))


def table(f: dict) -> list[str]:
    """The printed text of ``irmap bench sim``, from its figures."""
    names = [v["name"] for v in f["variants"]]
    cpu = f["pinned_cpu"]
    lines = [f"irmap bench sim: {f['duration_s']:g} simulated s per run, seed {f['seed']}, "
             f"{'pinned to CPU ' + str(cpu) if cpu is not None else 'not pinned'}, "
             f"{f['cpus']} CPUs on this machine; RTF = simulated s / wall s"]
    lines += [f"  {v['name']:<10} {v['what']}" for v in f["variants"]]
    width = max(len(w["world"]) for w in f["worlds"])
    lines.append(f"\n{'world':<{width}}  " + "  ".join(f"{n:>13}" for n in names))
    for w in f["worlds"]:
        cells = [f"{w['rtf'][n]:6.1f} ({w['ratio'][n]:4.2f})" for n in names]
        lines.append(f"{w['world']:<{width}}  " + "  ".join(f"{c:>13}" for c in cells))
    lines.append("cells: RTF (ratio to default)")
    if f["breakdown"]:
        b = f["breakdown"]
        lines.append(f"\nwhere a default step's time goes ({b['world']}, {b['step_us']:.0f} us a step, "
                     f"RTF {b['rtf']:.0f} with the timers):")
        lines += [f"  {p['part']:<30} {p['us']:7.1f} us  {p['share']:6.1%}" for p in b["parts"]]
    return lines


def add_arguments(s: argparse.ArgumentParser) -> None:
    s.add_argument("--duration", type=float, default=30.0, help="simulated seconds per run (default 30)")
    s.add_argument("--worlds", nargs="+", default=list(DEFAULT_WORLDS), metavar="WORLD",
                   help="world names in deploy/worlds/ or world files (default: "
                        + " ".join(DEFAULT_WORLDS) + ")")
    s.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), metavar="NAME",
                   help="variants besides the default: " + ", ".join(f"{v.name} ({v.what})" for v in VARIANTS.values()))
    s.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    s.add_argument("--breakdown", action="store_true",
                   help="also time the parts of a default step in the first world")
    s.add_argument("--no-pin", dest="pin", action="store_false", help="do not pin the process to one CPU")


#: ``irmap bench sim`` (the ``irmap.benchmarks`` entry point ``sim``; framework/bench.py)
BENCHMARK = Benchmark(
    help="real-time factor of the simulator, per world and variant",
    description="Simulated seconds per wall second of the PyBullet Khepera III with its nine IR sensors and "
                "the wanderer, for each world; variants run in turns in the same process. See "
                "benchmarks/README.md.",
    add_arguments=add_arguments, run=cmd_bench_sim)
