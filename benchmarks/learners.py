"""``irmap bench learners``: time per step of each learned inverse sensor model, side by side.

    irmap bench learners                           # every shipped model, 60 simulated s of test_unstructured
    irmap bench learners --models nb ada --duration 10
    irmap bench learners --models my_model.onnx --world demo

A step is what the ``onnx_learner`` node times for one scan
(``plugins/onnx_learner.py``, ``_on_scan``): the cells in range
(:func:`learners_onnx.features.cells_in_range`) and their features
(``FeatureSet.compute`` with the model's parameters), together "features",
then one inference on the whole batch (``ServedModel.predict``, one
``session.run``), "inference". Turning P(occupied) into log-odds and
publishing come after and are not part of it, as in the node.

The scans are recorded first, from one :class:`~sim_pybullet.simulation.Simulation`
run of the wanderer in ``--world`` (every scan, one per 16 ms step, with the
true pose, as the node uses by default), and every model is fed the same
scans. The models take turns scan by scan (the order rotating by one each
scan), in one process pinned to one CPU, so that a change of load on a shared
machine falls on all of them alike; each model first runs
:data:`WARMUP_SCANS` scans that are not counted. The models are loaded with
:func:`learners_onnx.contract.load_model`, as the node loads them: ONNX
Runtime with the session options it sets (the header prints them).

The table gives, per model, the median and 99th percentile of features,
inference and the whole step in milliseconds, the median cells per scan, the
median step's ratio to the first model's (``nb`` by default), the aim of
issue #4 (:data:`AIM_MS`), the paper's time step for the same method (Table 2,
seconds per time step on its machine) and how many times that is ours.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from irmap.framework.bench import Benchmark, BenchError, Results, pin_one_cpu, progress_bar
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import STEP_S
from irmap.learners_onnx.evaluate import DEFAULT_MODELS, MODELS_DIR
DEFAULT_WORLD = "test_unstructured"
DEFAULT_DURATION_S = 60.0
DEFAULT_SEED = 1
#: Scans each model runs before the timed ones (ONNX Runtime's first runs allocate).
WARMUP_SCANS = 20
#: Issue #4's aim for the median step, ms, by model name (nn_plus is a neural network too).
AIM_MS = {"nb": 1.0, "dt": 1.0, "nn": 1.0, "nn_plus": 1.0, "ada": 5.0}


def record_scans(world, duration_s: float, seed: int, *, quiet: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """IR readings float32[S, 9] and true poses float64[S, 3] of every scan of one simulated run."""
    from irmap.sim_pybullet.simulation import Simulation

    n = max(1, int(round(duration_s / STEP_S)))
    ir, pose = np.zeros((n, 9), np.float32), np.zeros((n, 3), np.float64)
    with Simulation(world, seed) as sim, progress_bar(n, "simulating", "scan", quiet=quiet) as bar:
        for k in range(n):
            s = sim.step()
            ir[k], pose[k] = s.ir, s.pose_true
            bar.update(1)
    return ir, pose


def resolve_models(names: list[str]) -> list[tuple[str, Path]]:
    """(name, file) per model: a shipped model's name (``nb`` is learners_onnx/models/nb.onnx) or an .onnx file."""
    out, missing = [], []
    for name in names:
        path = Path(name)
        if path.suffix == ".onnx" and path.is_file():
            out.append((path.stem, path))
        elif (MODELS_DIR / f"{name}.onnx").is_file():
            out.append((name, MODELS_DIR / f"{name}.onnx"))
        else:
            missing.append(name)
    if missing:
        shipped = ", ".join(p.stem for p in sorted(MODELS_DIR.glob("*.onnx")))
        raise BenchError(f"bench: no model {', '.join(map(repr, missing))}",
                         [f"give an .onnx file or a shipped model's name ({shipped})"])
    return out


def shipped_models() -> list[str]:
    """The shipped models' names: ``irmap evaluate``'s order first, then any other file, by name."""
    have = {p.stem for p in MODELS_DIR.glob("*.onnx")}
    return [m for m in DEFAULT_MODELS if m in have] + sorted(have - set(DEFAULT_MODELS))


@dataclass
class Timings:
    features: list[float] = field(default_factory=list)  # seconds per scan
    inference: list[float] = field(default_factory=list)

    def step(self) -> np.ndarray:
        return np.asarray(self.features) + np.asarray(self.inference)


def _one_step(model, cells_in_range, ir, pose, resolution: float) -> tuple[float, float, int]:
    """The node's step for one scan: (features s, inference s, cells)."""
    t0 = time.perf_counter()
    cells = cells_in_range(pose, resolution)
    x = model.feature_set.compute(ir, pose, cells, resolution, model.feature_params)
    t1 = time.perf_counter()
    model.predict(x)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, len(cells)


def measure(models: dict, ir: np.ndarray, pose: np.ndarray, resolution: float = PAPER_RESOLUTION, *,
            quiet: bool = False) -> tuple[dict[str, Timings], np.ndarray]:
    """Each model's timings on every scan, in turns; and the cells per scan."""
    from irmap.learners_onnx.features import cells_in_range

    names = list(models)
    for name in names:
        for k in range(min(WARMUP_SCANS, len(ir))):
            _one_step(models[name], cells_in_range, ir[k], pose[k], resolution)
    out = {name: Timings() for name in names}
    cells = np.zeros(len(ir), np.int64)
    with progress_bar(len(ir) * len(names), "learners", "step", quiet=quiet) as bar:
        for k in range(len(ir)):
            r = k % len(names)
            for name in names[r:] + names[:r]:
                f, i, cells[k] = _one_step(models[name], cells_in_range, ir[k], pose[k], resolution)
                out[name].features.append(f)
                out[name].inference.append(i)
            bar.update(len(names))
    return out, cells


def _ms(a) -> dict[str, float]:
    a = np.asarray(a, dtype=np.float64) * 1e3
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99))}


def summary(timings: dict[str, Timings], models: dict, cells: np.ndarray) -> list[dict]:
    """Per model, the figures of its row (ms; the step's ratio is to the first model's median step)."""
    from irmap.learners_onnx.evaluate import PAPER

    rows = []
    for name, t in timings.items():
        m, step = models[name], _ms(t.step())
        paper = PAPER.get(name)
        rows.append({"name": name, "feature_set": m.feature_set.name, "feature_version": m.feature_set.version,
                     "cells_per_scan": float(np.median(cells)), "features_ms": _ms(t.features),
                     "inference_ms": _ms(t.inference), "step_ms": step, "aim_ms": AIM_MS.get(name),
                     "paper_step_s": None if paper is None else paper[4],
                     "paper_over_step": None if paper is None else paper[4] * 1e3 / step["median"]})
    for r in rows:
        r["step_ratio"] = r["step_ms"]["median"] / rows[0]["step_ms"]["median"]
    return rows


def table(rows: list[dict]) -> list[str]:
    """The printed table, one line per model; ratios to the first model."""
    ref = rows[0]["name"]
    lines = [f"{'':<8} {'feature':<10} {'cells':>6}  {'features ms':>15}  {'inference ms':>15}  {'step ms':>15}  "
             f"{'step /':>7}  {'aim':>5}  {'paper':>6}  {'paper /':>8}",
             f"{'learner':<8} {'set':<10} {'/scan':>6}  {'median':>7} {'p99':>7}  {'median':>7} {'p99':>7}  "
             f"{'median':>7} {'p99':>7}  {ref:>7}  {'ms':>5}  {'s':>6}  {'step':>8}"]
    for r in rows:
        f, i, s = r["features_ms"], r["inference_ms"], r["step_ms"]
        aim, paper, times = r["aim_ms"], r["paper_step_s"], r["paper_over_step"]
        lines.append(
            f"{r['name']:<8} {r['feature_set'] + ' v' + str(r['feature_version']):<10} {r['cells_per_scan']:>6.0f}  "
            f"{f['median']:>7.3f} {f['p99']:>7.3f}  {i['median']:>7.3f} {i['p99']:>7.3f}  "
            f"{s['median']:>7.3f} {s['p99']:>7.3f}  {r['step_ratio']:>7.2f}  "
            f"{'-' if aim is None else f'<{aim:g}':>5}  {'-' if paper is None else f'{paper:.2f}':>6}  "
            f"{'-' if times is None else f'{times:.0f}x':>8}")
    return lines


def cmd_bench_learners(args: argparse.Namespace) -> Results:
    import onnxruntime as ort

    from irmap.benchmarks.sim import resolve_world
    from irmap.framework.mapping.world import load_world
    from irmap.learners_onnx.contract import load_model

    if not args.duration > 0:
        raise BenchError("bench learners: --duration must be > 0")
    chosen = resolve_models(args.models or shipped_models())
    if not chosen:
        raise BenchError(f"bench learners: no model to measure in {MODELS_DIR}", ["give --models FILE.onnx"])
    world_path = resolve_world(args.world)
    cpu = pin_one_cpu() if args.pin else None
    models = {name: load_model(path, resolution=PAPER_RESOLUTION) for name, path in chosen}
    opts = next(iter(models.values()))._session.get_session_options()
    ir, pose = record_scans(load_world(world_path), args.duration, args.seed, quiet=args.quiet)
    timings, cells = measure(models, ir, pose, PAPER_RESOLUTION, quiet=args.quiet)
    f = {"world": world_path.stem, "duration_s": args.duration, "seed": args.seed, "scans": len(ir),
         "pinned_cpu": cpu, "cpus": os.cpu_count(),
         "onnxruntime": {"version": ort.__version__, "intra_op_threads": opts.intra_op_num_threads,
                         "inter_op_threads": opts.inter_op_num_threads},
         "models": summary(timings, models, cells)}
    f["reference"] = f["models"][0]["name"]
    lines = [f"irmap bench learners: {f['scans']} scans of {f['world']} ({f['duration_s']:g} simulated s, seed "
             f"{f['seed']}), every model on every scan in turns; "
             f"{'pinned to CPU ' + str(cpu) if cpu is not None else 'not pinned'}, {f['cpus']} CPUs on this "
             f"machine; onnxruntime {ort.__version__} as load_model sets it up (intra-op threads "
             f"{opts.intra_op_num_threads}, inter-op {opts.inter_op_num_threads})", "", *table(f["models"]),
             f"features: cells_in_range + FeatureSet.compute; inference: one ServedModel.predict; step: both "
             f"(onnx_learner's step_ms). step / {f['reference']}: ratio of median steps; aim: issue #4, median "
             f"step; paper: Table 2's time step (s); paper / step: how many times ours"]
    return Results(f, lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--models", nargs="+", metavar="MODEL",
                   help="shipped model names (nb is learners_onnx/models/nb.onnx) or .onnx files (default: every "
                        "shipped model; ratios are to the first)")
    p.add_argument("--world", default=DEFAULT_WORLD,
                   help=f"world the scans are recorded in: a name in deploy/worlds/ or a file "
                        f"(default {DEFAULT_WORLD})")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                   help=f"simulated seconds of scans, one per {STEP_S * 1e3:g} ms step (default "
                        f"{DEFAULT_DURATION_S:g}: {round(DEFAULT_DURATION_S / STEP_S)} scans)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"simulation seed (default {DEFAULT_SEED})")
    p.add_argument("--no-pin", dest="pin", action="store_false", help="do not pin the process to one CPU")


#: ``irmap bench learners`` (the ``irmap.benchmarks`` entry point ``learners``; framework/bench.py)
BENCHMARK = Benchmark(
    help="time per step (features + inference for one scan) of each learned model, side by side",
    description="""\
    irmap bench learners                           # every shipped model, 60 simulated s of test_unstructured
    irmap bench learners --models nb ada --duration 10
    irmap bench learners --models my_model.onnx --world demo

A step is what the onnx_learner node times for one scan: the cells in range and their features
(cells_in_range + FeatureSet.compute: "features"), then one inference on the whole batch (ServedModel.predict:
"inference"). The scans are recorded first from one simulated run of the wanderer in --world, and every model
gets the same scans, in turns scan by scan, in one process pinned to one CPU, so that the load of a shared
machine falls on all alike. Models are loaded with load_model, as the node loads them (ONNX Runtime's
threads: the header says).

Per model: median and 99th percentile (ms) of features, inference and step; cells per scan; the median step's
ratio to the first model's; issue #4's aim; the paper's time step for the same method (Table 2, seconds) and
how many times that is ours. See benchmarks/README.md.""",
    add_arguments=add_arguments, run=cmd_bench_learners)
