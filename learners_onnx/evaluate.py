"""``irmap evaluate``: the paper's Table 2 and Figure 9 from one simulated session.

    irmap evaluate --world deploy/worlds/test_unstructured.yaml --duration 120 --seed 1 \\
        --models nb dt ada nn nb_plus dt_plus ada_plus nn_plus --out out/evaluate

One session (every learner and the classic model fed the same scans: the fair
comparison), then per stream: held-out MSE (from the model's metadata),
equation (10) over observed cells inside the world, on the probability map and
on the map thresholded at 0.5, coverage and time per step. Writes
``DIR/manifest.yaml``, ``DIR/table2.md`` and ``DIR/figure9.png`` beside the
session's ``metrics.json`` and ``maps/``.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
from pathlib import Path

import numpy as np
import yaml

from irmap.framework.paths import shipped
from irmap.learners_onnx.protocol import DEFAULT_LENGTHS
from irmap.sim_pybullet.cli import add_controller_option
from irmap.sim_pybullet.controller import DEFAULT_CONTROLLER

#: the paper's Table 2: MSE, fitness all, fitness occupied, time step (s)
PAPER = {
    "nb": ("Naive Bayes", 0.1504, 0.7822, 0.2879, 1.23),
    "dt": ("Decision Tree", 0.1227, 0.7577, 0.1776, 1.13),
    "nn": ("Neural Network", 0.1269, 0.8641, 0.7410, 1.43),
    "ada": ("AdaBoost", 0.1169, 0.7814, 0.2695, 2.59),
}
#: Figure 9's panel titles
PANEL = {
    "classic": "(a) occupancy grid only",
    "nb": "(b) Naive Bayes",
    "dt": "(c) Decision Tree",
    "ada": "(d) AdaBoost",
    "nn": "(e) Neural Network",
    "nb_plus": "Naive Bayes, ours",
    "dt_plus": "Decision Tree, ours",
    "ada_plus": "AdaBoost, ours",
    "nn_plus": "Neural Network, ours",
}


def paper_row(stream: str):
    """The paper's Table 2 row a stream is compared with: its own learner's (``nn_plus`` -> ``nn``)."""
    return PAPER.get(stream.removesuffix("_plus"))


DEFAULT_MODELS = ["nb", "dt", "ada", "nn", "nb_plus", "dt_plus", "ada_plus", "nn_plus"]
MODELS_DIR = Path(__file__).resolve().parent / "models"  # the shipped models, in the source tree or the wheel
#: the shipped map stages (learners_onnx/stage.py), served by default where their inputs are in the session
STAGES_DIR = Path(__file__).resolve().parent / "stages"
DEFAULT_STAGES = ["refined_plus", "refined_halves"]
RANGE_MODEL = str(shipped("range_model.json"))
#: Figure 9 panels per row.
FIGURE_COLUMNS = 5
#: log-odds standing in for p = 1 / p = 0 (probability() clips at |l| = 40)
_HARD = 100.0


def session_stages(given: list[str] | None, models: list[str]):
    """The stages to serve, loaded: those given (each must find its inputs among the streams), or by default the
    shipped ones whose inputs are all there. The classic model's halves are always there: the session gets the
    nodes of those its stages read (:func:`stage_halves`)."""
    from irmap.framework.errors import ModelError
    from irmap.learners_onnx.stage import load_stage

    names = [n for n in DEFAULT_STAGES if (STAGES_DIR / f"{n}.onnx").exists()] if given is None else given
    streams = {"classic", *CLASSIC_HALVES, *models}
    out = {}
    for name in dict.fromkeys(names):
        path = STAGES_DIR / f"{name}.onnx"
        if not path.exists():
            raise ModelError(f"no map stage {name} in {STAGES_DIR}", ["make it with `irmap train-stage` or "
                                                                     "`make models`"])
        stage = load_stage(path)
        if stage.name != name:
            raise ModelError(f"{path} is the map stage {stage.name!r}, not {name!r}",
                             [f"a shipped stage's file is named after its stream: rename it {stage.name}.onnx"])
        missing = [i for i in stage.inputs if i not in streams]
        if missing and given is not None:
            raise ModelError(f"the map stage {name} reads {', '.join(missing)}, not in the session",
                             [f"add {' '.join(m for m in missing if m != 'classic')} to --models"])
        if not missing:
            out[name] = stage
    return out


#: streams of the classic model's halves of evidence (plugins/classic.py, ``evidence``), by stream name
CLASSIC_HALVES = {"classic_hits": "hits", "classic_free": "free"}


def stage_halves(stages) -> list[str]:
    """The classic model's halves that ``stages`` (loaded, :func:`session_stages`) read: the session's extra
    classic nodes. They feed the stages only; nothing scores them."""
    wanted = {i for st in stages for i in st.inputs}
    return [h for h in CLASSIC_HALVES if h in wanted]


def build_manifest(world: str, duration: float, seed: int, models: list[str], stages: list[str] = (),
                   halves: list[str] = (), controller: str = DEFAULT_CONTROLLER) -> dict:
    world = str(Path(world).resolve())  # the manifest lives in the output folder: its paths must not be relative
    learners = ["classic", *halves, *models]
    nodes: dict = {
        "sim": {"kind": "sim", "ends_session": True,
                "config": {"world": world, "duration_s": duration, "seed": seed,
                           "consumers": [*learners, "grid"]}},
        "classic": {"kind": "classic", "config": {"range_model": RANGE_MODEL}},
    }
    if controller != DEFAULT_CONTROLLER:  # the default unsaid: an older run's manifest is the same, and reused
        nodes["sim"]["config"]["controller"] = controller
    for h in halves:
        nodes[h] = {"kind": "classic", "config": {"range_model": RANGE_MODEL, "evidence": CLASSIC_HALVES[h]}}
    for m in models:
        nodes[m] = {"kind": "onnx_learner", "config": {"model": str((MODELS_DIR / f"{m}.onnx").resolve())}}
    nodes["grid"] = {"kind": "grid", "config": {"learners": learners, "world": world}}
    if stages:
        nodes["grid"]["config"]["stages"] = [{"model": str((STAGES_DIR / f"{s}.onnx").resolve())} for s in stages]
    return {"session": "evaluate", "nodes": nodes}


def controller_args(controller: str) -> list[str]:
    """``--controller NAME`` for a command line that gives it again; nothing for the default."""
    return [] if controller == DEFAULT_CONTROLLER else ["--controller", controller]


def driven_by(controller: str) -> str:
    """What a table's header says of the controller: nothing for the default."""
    return "" if controller == DEFAULT_CONTROLLER else f", driven by the {controller} controller"


def _fmt(v, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, str):
        return v
    return f"{v:.{digits}f}"


def score_stream(npz: Path, world) -> dict:
    from irmap.framework.mapping.occupancy import load_npz, map_fitness
    from irmap.framework.mapping.world import ground_truth

    logodds, observed, res, origin = load_npz(npz)
    truth = ground_truth(world, res)
    soft = map_fitness(logodds, observed, origin, res, truth.lookup, truth.inside)
    hard_l = np.where(np.asarray(logodds) > 0.0, _HARD, -_HARD)  # p > 0.5 <=> l > 0
    hard = map_fitness(hard_l, observed, origin, res, truth.lookup, truth.inside)
    return {"fitness_all": soft["fitness_all"], "fitness_occupied": soft["fitness_occupied"],
            "thr_all": hard["fitness_all"], "thr_occupied": hard["fitness_occupied"],
            "cells_scored": soft["cells_scored"]}


def evaluate_rows(out: Path, world_path: str, models: list[str], stages: dict = {}) -> list[dict]:  # noqa: B006
    from irmap.learners_onnx.contract import load_model
    from irmap.framework.mapping.world import load_world

    world = load_world(world_path)
    metrics = json.loads((out / "metrics.json").read_text())
    streams = metrics.get("streams", {})
    learners = metrics.get("learners", {})
    rows = []
    for name in ["classic", *models]:
        row = {"stream": name}
        npz = out / "maps" / f"{name}.npz"
        row.update(score_stream(npz, world) if npz.exists() else {})
        row["coverage"] = streams.get(name, {}).get("coverage")
        if name == "classic":
            row["mse"] = None
            row["step_median"] = row["step_p99"] = None
        else:
            model = load_model(MODELS_DIR / f"{name}.onnx")
            row["mse"] = model.heldout_mse
            lm = learners.get(name, {})
            zone = lm.get("dead_zone")
            row["ism"] = (f"gain {lm['gain']:g}" + (f", zone {zone[0]:.3f}..{zone[1]:g}" if zone else "")
                          + ("" if lm.get("ism_tuned") else " (untuned)")) if "gain" in lm else None
            row["step_median"], row["step_p99"] = lm.get("step_ms_median"), lm.get("step_ms_p99")
        rows.append(row)
    for name, stage in stages.items():  # a map stage: no per-scan step, no held-out MSE of cells in range
        row = {"stream": name, "mse": None, "step_median": None, "step_p99": None,
               "ism": f"map stage over {', '.join(stage.inputs)}"}
        npz = out / "maps" / f"{name}.npz"
        row.update(score_stream(npz, world) if npz.exists() else {})
        row["coverage"] = (metrics.get("stages") or {}).get(name, {}).get("coverage")
        rows.append(row)
    return rows


def table_markdown(rows: list[dict], header_line: str) -> str:
    cols = ["stream", "held-out MSE", "fitness all", "fitness occupied", "thr 0.5 all", "thr 0.5 occupied",
            "coverage", "step ms median", "step ms p99", "ISM served",
            "paper method", "paper MSE", "paper all", "paper occupied", "paper time step (s)", "beats paper"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        p = paper_row(r["stream"])
        paper = [p[0], f"{p[1]:.4f}", f"{p[2]:.4f}", f"{p[3]:.4f}", f"{p[4]:.2f}"] if p else ["-"] * 5
        beats = "-"
        if p and r.get("fitness_all") is not None and r.get("fitness_occupied") is not None:
            beats = {(True, True): "both", (True, False): "all only", (False, True): "occupied only",
                     (False, False): "neither"}[(r["fitness_all"] > p[2], r["fitness_occupied"] > p[3])]
        cells = [r["stream"], _fmt(r.get("mse")), _fmt(r.get("fitness_all")), _fmt(r.get("fitness_occupied")),
                 _fmt(r.get("thr_all")), _fmt(r.get("thr_occupied")), _fmt(r.get("coverage")),
                 _fmt(r.get("step_median"), 2), _fmt(r.get("step_p99"), 2), r.get("ism") or "-", *paper, beats]
        lines.append("| " + " | ".join(cells) + " |")
    return (f"# Table 2: performance of the learners\n\n{header_line}\n\n" + "\n".join(lines) + "\n\n"
            "Fitness: equation (10) over the observed cells inside the world (arena and walls); "
            "\"thr 0.5\": the map thresholded at p > 0.5. Step times are our per-scan serving times "
            "(ms), the paper's are seconds per time step on its hardware. A `_plus` stream is compared with "
            "its learner's row of the paper. \"ISM served\": the gain and dead zone the node used "
            "(learners_onnx/ism.py), fitted by `irmap tune` on the model's training arenas.\n")


def on_truth_lattice(logodds, observed, origin, res: float, truth) -> tuple[np.ndarray, np.ndarray]:
    """A map's cells copied onto the ground truth's lattice (the world), so that every panel lines up."""
    from irmap.framework.mapping.occupancy import on_lattice

    return on_lattice(logodds, observed, origin, res, truth.i0, truth.j0, truth.occupied.shape)


def figure9(out: Path, world_path: str, streams: list[str], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from irmap.plugins.map_image import map_rgb, truth_on
    from irmap.framework.mapping.occupancy import load_npz
    from irmap.framework.mapping.world import ground_truth, load_world

    world = load_world(world_path)
    panels = []
    truth = None
    for name in streams:
        npz = out / "maps" / f"{name}.npz"
        if not npz.exists():
            continue
        logodds, observed, res, origin = load_npz(npz)
        if truth is None:
            truth = ground_truth(world, res)
        l, o = on_truth_lattice(logodds, observed, origin, res, truth)
        panels.append((PANEL.get(name, name), map_rgb(l, o)))
    if truth is not None:
        panels.append(("ground truth", truth_on(truth.occupied.shape, truth.origin, truth.resolution, truth.lookup)))
    n = max(1, len(panels))
    ncols = min(n, FIGURE_COLUMNS)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 3.3 * nrows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (title, img) in zip(axes.ravel(), panels):
        ax.imshow(img, origin="upper", interpolation="nearest")
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"Figure 9: occupancy grid maps, {Path(world_path).stem}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _json_number(v):
    """A number for JSON: a plain float or int; NaN and the infinities (no such JSON number) as null."""
    if v is None or isinstance(v, str):
        return v
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    v = float(v)
    return v if math.isfinite(v) else None


def _json_report(args: argparse.Namespace, out: Path, models: list[str], rows: list[dict], manifest_path: Path,
                 command: str) -> dict:
    """What ``irmap evaluate --json`` prints (docs/cli.md): the run, where its files are, a row per stream."""
    keys = {"heldout_mse": "mse", "fitness_all": "fitness_all", "fitness_occupied": "fitness_occupied",
            "thr_all": "thr_all", "thr_occupied": "thr_occupied", "coverage": "coverage",
            "cells_scored": "cells_scored", "step_ms_median": "step_median", "step_ms_p99": "step_p99"}
    streams = []
    for r in rows:
        p = paper_row(r["stream"])
        streams.append({"stream": r["stream"], **{k: _json_number(r.get(v)) for k, v in keys.items()},
                        "ism": r.get("ism"),
                        "paper": None if p is None else {"method": p[0], "mse": p[1], "fitness_all": p[2],
                                                         "fitness_occupied": p[3], "time_step_s": p[4]}})
    return {"world": str(args.world), "duration_s": args.duration, "seed": args.seed, "controller": args.controller,
            "models": models,
            "command": command, "out": str(out),
            "files": {"table": str(out / "table2.md"), "figure": str(out / "figure9.png"),
                      "manifest": str(manifest_path), "metrics": str(out / "metrics.json"),
                      "maps": str(out / "maps")},
            "rows": streams}


def _known_models(models: list[str]) -> None:
    from irmap.framework.errors import ModelError

    unknown = [m for m in models if m == "classic" or not (MODELS_DIR / f"{m}.onnx").exists()]
    if unknown:
        known = sorted(p.stem for p in MODELS_DIR.glob("*.onnx"))
        raise ModelError(f"no model {', '.join(unknown)} in {MODELS_DIR}", [f"the models: {' '.join(known)}"])


def cmd_evaluate(args: argparse.Namespace) -> int:
    import sys

    from irmap.framework.errors import ExitCode
    from irmap.framework.launcher import launch
    from irmap.framework.manifest import load_manifest
    from irmap.framework.progress import stdout_elsewhere

    _known_models(args.models)
    if args.pool:
        from irmap.learners_onnx.protocol import ProtocolError, pool_protocols

        if args.worlds or args.lengths is not None or args.seeds is not None:
            raise ProtocolError("--pool reads finished protocol folders: --worlds, --lengths and --seeds are theirs",
                                ["give --pool DIR... and --out only"])
        return pool_protocols(args.pool, args.out, as_json=args.json)
    if args.worlds:
        from irmap.learners_onnx.protocol import run_protocol

        return run_protocol(args)
    if args.lengths is not None or args.seeds is not None:
        from irmap.learners_onnx.protocol import ProtocolError

        raise ProtocolError("--lengths and --seeds belong to the protocol: give --worlds too (e.g. --worlds random:20)",
                            ["for one session, give --duration and --seed instead"])
    out: Path = args.out
    models = list(dict.fromkeys(args.models))
    stages = session_stages(args.stages, models)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.yaml"
    manifest_path.write_text(yaml.safe_dump(build_manifest(args.world, args.duration, args.seed, models, list(stages),
                                                           stage_halves(stages.values()), args.controller),
                                            sort_keys=False))
    # the session's log is how far it is, not the result: stderr (nowhere with --quiet); DIR/logs keeps it
    with stdout_elsewhere(quiet=args.quiet):
        rc = launch(load_manifest(manifest_path), out)
    if rc != ExitCode.OK:
        what = "lost scans" if rc == ExitCode.LOST else "failed"
        print(f"error: the session {what} (exit code {rc}); no table was written; see {out / 'logs'}",
              file=sys.stderr)
        return rc

    rows = evaluate_rows(out, args.world, models, stages)
    command = "irmap evaluate " + shlex.join(
        ["--world", args.world, "--duration", f"{args.duration:g}", "--seed", str(args.seed),
         "--models", *models, "--stages", *stages, *controller_args(args.controller), "--out", str(out)])
    header = (f"World `{args.world}`, {args.duration:g} simulated s, seed {args.seed}{driven_by(args.controller)}; "
              f"command: `{command}`")
    text = table_markdown(rows, header)
    (out / "table2.md").write_text(text)
    figure9(out, args.world, ["classic", *models, *stages], out / "figure9.png")
    if args.json:
        print(json.dumps(_json_report(args, out, models, rows, manifest_path, command), indent=2, allow_nan=False))
        return 0
    print(text)
    print(f"table: {out / 'table2.md'}\nfigure: {out / 'figure9.png'}\nmanifest: {manifest_path}\n"
          f"metrics: {out / 'metrics.json'}, maps: {out / 'maps'}")
    return 0


EVALUATE_DESCRIPTION = """\
Run one simulated session that feeds the classic model and every learner the
same scans (the fair comparison), then score each stream: held-out MSE (from
the model's metadata), equation (10) over the observed cells inside the
world, on the probability map and on the map thresholded at 0.5, coverage
and time per step. Writes DIR/manifest.yaml, DIR/table2.md (beside the
paper's Table 2) and DIR/figure9.png, beside the session's metrics.json and
maps/. The session's log goes to stderr; the table (or --json) to stdout.

With --worlds it runs the evaluation protocol instead (learners_onnx/protocol.py):
one drive of the longest --lengths per arena and seed, on generated arenas
that no model was trained or tuned on (checked against each model's
metadata), every stream scored at every length (in the world's observed
cells and arena-wide, an unobserved cell counted as 0.5); the mean and a
95 % confidence interval per stream and length in DIR/protocol.md and
DIR/protocol.json, and DIR/fitness_vs_length.png. A finished run is reused
when the same command is given again."""

EVALUATE_EPILOG = """\
--json prints one object:
  {"world": "...", "duration_s": 120.0, "seed": 1, "models": ["nb", ...], "command": "irmap evaluate ...",
   "out": "out/evaluate", "files": {"table": ..., "figure": ..., "manifest": ..., "metrics": ..., "maps": ...},
   "rows": [{"stream": "nn", "heldout_mse": 0.11, "fitness_all": 0.89, "fitness_occupied": 0.79,
             "thr_all": ..., "thr_occupied": ..., "coverage": 0.98, "cells_scored": 1900,
             "step_ms_median": 0.4, "step_ms_p99": 0.9, "ism": "gain 0.5, ...",
             "paper": {"method": "Neural Network", "mse": 0.1269, "fitness_all": 0.8641,
                       "fitness_occupied": 0.741, "time_step_s": 1.43}}, ...]}
(classic has no held-out MSE, step times nor paper row: null; a value that is not finite is null)

examples:
  irmap evaluate --world deploy/worlds/test_unstructured.yaml --duration 120 --seed 1 --out out/evaluate
  irmap evaluate --worlds random:20 --lengths 60 120 300 600 --seeds 3 --models nn_plus dt_plus --out out/protocol
  irmap evaluate --pool out/protocol_a out/protocol_b --out out/protocol_ab   (one table over both, nothing run)
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="the paper's Table 2 and Figure 9: every learner on one session",
                       description=EVALUATE_DESCRIPTION, epilog=EVALUATE_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", default=str(shipped("worlds/test_unstructured.yaml")), help="world file (default: the shipped test_unstructured)")
    p.add_argument("--duration", type=float, default=120.0, help="simulated seconds (default 120)")
    p.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    p.add_argument("--models", nargs="+", default=DEFAULT_MODELS, metavar="NAME",
                   help=f"models in learners_onnx/models (default: {' '.join(DEFAULT_MODELS)})")
    p.add_argument("--stages", nargs="*", default=None, metavar="NAME",
                   help="map stages in learners_onnx/stages served by the grid beside the streams (default: the "
                        f"shipped {' '.join(DEFAULT_STAGES)}, where its inputs are among the streams; --stages alone: "
                        "none)")
    add_controller_option(p)
    p.add_argument("--out", type=Path, default=Path("out/evaluate"), help="output folder (default out/evaluate)")
    p.add_argument("--json", action="store_true", help="print the results as JSON (the shape below) for scripts")
    g = p.add_argument_group("the evaluation protocol: many unseen arenas, several drive lengths and seeds")
    g.add_argument("--worlds", nargs="+", metavar="SPEC",
                   help="run the protocol instead of one session: random:N (the first N generated arenas no model "
                        "has seen), random:A-B (arenas A to B: random:10-19 is ten others) and/or world files; "
                        "--world, --duration and --seed are then not used")
    g.add_argument("--lengths", nargs="+", type=float, default=None, metavar="S",
                   help="the drive lengths reported, simulated s: one drive of the longest per run "
                        f"(default {' '.join(f'{t:g}' for t in DEFAULT_LENGTHS)})")
    g.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="runs per arena, each with its own simulator seed (default 1)")
    g.add_argument("--pool", nargs="+", type=Path, metavar="DIR",
                   help="no run: one table over finished protocol folders (their protocol.json), as if one command "
                        "had run them all; they must have the same streams, lengths, controller and files, and "
                        "disjoint arenas")
    p.set_defaults(func=cmd_evaluate)
