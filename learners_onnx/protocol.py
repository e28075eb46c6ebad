"""``irmap evaluate --worlds``: the evaluation protocol, many unseen arenas, several drive lengths and seeds.

    irmap evaluate --worlds random:20 --lengths 60 120 300 600 --seeds 3 \\
        --models nn_plus dt_plus --out out/protocol

One session per (arena, seed) drives the longest length once; the grid writes
every stream's map as it stood after each shorter length as well
(``plugins/grid.py`` ``maps_after``), so a length costs nothing extra and the
map of 120 s is the first 120 s of the 600 s drive, bit for bit. Every map is
scored three ways with the paper's equation (10):

- **all** and **occupied**: over the observed cells inside the world, as
  ``irmap evaluate`` and the paper's Table 2 do;
- **arena-wide**: over every cell of the world, an unobserved one counted as
  p = 0.5, so that a map cannot win by observing less.

Per stream and length it reports the mean over the runs and a 95 %
confidence interval (Student's t over the runs: arenas and seeds together),
the classic model beside the learners, in ``DIR/protocol.md``,
``DIR/protocol.json`` and ``DIR/fitness_vs_length.png``.

**Unseen, and checked.** The generated arenas are
``random_world(EVAL_WORLD_SEED + k)`` and the simulator seeds
``EVAL_SIM_SEED + j * MAX_ARENAS + k`` (arena k's j-th run; ``random:A-B`` gives arenas A to B, and a world
file's k is its place in ``--worlds``), far from every seed the shipped models were trained
or tuned with (the Makefile's ``models`` target uses arena seeds 1 to 6 and
simulator seeds 0 to 6; ``tests/learners_onnx/test_protocol.py`` checks it).
Before anything runs, every arena is compared by name and by content with
every arena each model names in its metadata (``irmap.trained_on`` and its
ISM's ``tuned_on``): an overlap is refused.

A run that finished is not run again: its scores (``runs/<arena>_s<seed>/scores.json``; ``_explore`` after
the seed for ``--controller explore``,
with the manifest they came from) are reused when the same command is given
again, so a long protocol that was interrupted goes on where it stopped. A
run whose stage files alone changed is not driven again: the stages' maps are
made again from its input maps (:func:`restage`) and scored.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from irmap.framework.errors import ExitCode, IrmapError
from irmap.framework.mapping.robot import STEP_S
from irmap.sim_pybullet.controller import DEFAULT_CONTROLLER

#: the generated evaluation arenas are random_world(EVAL_WORLD_SEED + k), k = 0, 1, ...
EVAL_WORLD_SEED = 100_000
#: the simulator seed of arena k's j-th run is EVAL_SIM_SEED + j * MAX_ARENAS + k: the same whatever --seeds
#: and however many arenas are given
EVAL_SIM_SEED = 200_000
#: arenas (--worlds) and runs per arena (--seeds) at most
MAX_ARENAS, MAX_SEEDS = 1000, 100
#: the drive lengths (simulated s) reported by default
DEFAULT_LENGTHS = (60.0, 120.0, 300.0, 600.0)
#: the score columns, in the order of the table
COLUMNS = ("fitness_all", "fitness_occupied", "arena_all", "arena_occupied")
#: where "all" loses, per map (``error_split``): 1 - fitness_all = free_error + occupied_error
WHERE_LOST = ("free_error", "occupied_error", "boundary_error", "free_called_occupied", "occupied_called_free",
              "coverage", "grazed_share", "grazed_error", "grazed_called_occupied", "same_cells_all")
#: the like-for-like columns (``classic_cells``), in the order of their table: a stream and the classic model on
#: the cells both observed, then the stream beyond the classic model's cells
LIKE_FOR_LIKE = ("classic_cells_all", "classic_there_all", "classic_cells_occupied", "classic_there_occupied",
                 "beyond_classic_share", "beyond_classic_all")
#: every per-map column beside COLUMNS
DIAGNOSTICS = (*WHERE_LOST, *LIKE_FOR_LIKE)
#: an occupied cell a surface covers less than this fraction of is "grazed" (``error_split``): the truth calls it
#: occupied (any positive overlap), and the surface lies less than 2.5 mm into a 25 mm cell
GRAZED = 0.10
#: the version of the scores a run's scores.json holds: a run scored by another is scored again from its maps
SCORER_VERSION = 7
#: the issue's goals (#13) the table is checked against: at GOAL_LENGTH_S, in-world and arena-wide
GOAL_LENGTH_S = 300.0
GOALS = {"fitness_all": 0.98, "fitness_occupied": 0.97, "arena_all": 0.96}


class ProtocolError(IrmapError):
    """The protocol cannot run as asked (an arena a model has seen, a length the drive does not reach)."""


@dataclass(frozen=True)
class Arena:
    name: str
    path: Path  # the world file the session drives (written for a generated arena)
    #: a generated arena's k (random_world(EVAL_WORLD_SEED + k)): its runs' simulator seeds follow it, so that
    #: random:20 and random:10-19 drive random_100010 alike; None for a world file (its place in --worlds counts)
    index: int | None = None


def _random_range(item: str) -> range:
    """``random:N`` is k = 0 .. N-1, ``random:A-B`` is k = A .. B (inclusive): arenas random_world(EVAL_WORLD_SEED + k)."""
    spec = item.split(":", 1)[1]
    try:
        if "-" in spec:
            a, b = (int(x) for x in spec.split("-", 1))
        else:
            a, b = 0, int(spec) - 1
    except ValueError:
        a, b = 0, -1
    if a < 0 or b < a or b >= MAX_ARENAS:
        raise ProtocolError(f"--worlds {item}: give random:N (the first N generated arenas, N >= 1, e.g. random:20) "
                            f"or random:A-B (arenas A to B, 0 <= A <= B < {MAX_ARENAS}, e.g. random:10-19 for "
                            "ten others)")
    return range(a, b + 1)


def scans_of(length_s: float) -> int:
    """The scans of a drive of ``length_s`` simulated seconds (the simulator's own count)."""
    return int(round(length_s / STEP_S))


def parse_worlds(items: list[str], out: Path) -> list[Arena]:
    """``random:N`` (N generated arenas, written to ``out/worlds/``) and world files, in the order given."""
    from irmap.framework.mapping.world import dump_world, load_world, random_world

    arenas: list[Arena] = []
    for item in items:
        if item.startswith("random:"):
            ks = _random_range(item)
            folder = out / "worlds"
            folder.mkdir(parents=True, exist_ok=True)
            for k in ks:
                world = random_world(EVAL_WORLD_SEED + k)
                path = folder / f"{world.name}.yaml"
                path.write_text(dump_world(world))
                arenas.append(Arena(world.name, path, k))
        else:
            path = Path(item)
            if not path.exists():
                raise ProtocolError(f"--worlds {item}: no such world file",
                                    ["give random:N for generated arenas, or world files (docs/worlds.md)"])
            arenas.append(Arena(load_world(path).name, path.resolve()))
    names = [a.name for a in arenas]
    if len(set(names)) != len(names):
        raise ProtocolError(f"--worlds names an arena twice: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
    return arenas


def _content(world) -> str:
    """A world's arena and obstacles, whatever its name, file or start pose: what two arenas are compared by."""
    return json.dumps({"arena": world.arena.model_dump(mode="json"),
                       "obstacles": [ob.model_dump(mode="json", exclude_none=True) for ob in world.obstacles]},
                      sort_keys=True)


def seen_arenas(model) -> set[str]:
    """The arenas a model names in its metadata: those it was trained on, and those its ISM was tuned on."""
    names = set(filter(None, model.meta.get("irmap.trained_on", "").split(",")))
    tuned = json.loads(model.meta.get("irmap.ism", "{}")).get("tuned_on", "")
    return names | set(filter(None, tuned.split(",")))


def _world_named(name: str):
    """The arena a model's metadata names: ``random_K`` is random_world(K); another, the shipped world file."""
    from irmap.framework.mapping.world import load_world, random_world
    from irmap.framework.paths import shipped

    if name.startswith("random_") and name[7:].isdigit():
        return random_world(int(name[7:]))
    path = shipped(f"worlds/{name}.yaml")
    return load_world(path) if Path(path).exists() else None


def check_unseen(arenas: list[Arena], models: dict[str, object], *, quiet: bool = False) -> None:
    """Refuse an evaluation arena that any model was trained or tuned on, by name or by content, and an
    arena given twice under two names (it would count twice)."""
    from irmap.framework.mapping.world import load_world
    from irmap.framework.progress import info

    contents: dict[str, str] = {}
    problems = []
    for a in arenas:
        c = _content(load_world(a.path))
        if c in contents:
            problems.append(f"{a.name} is the same arena as {contents[c]}")
        contents.setdefault(c, a.name)
    names = {a.name for a in arenas}
    for stream, model in models.items():
        for name in sorted(seen_arenas(model)):
            if name in names:
                problems.append(f"{stream} was trained or tuned on {name}")
                continue
            world = _world_named(name)
            same = None if world is None else contents.get(_content(world))
            if world is None:
                info(f"warning: {stream} names its training or tuning arena {name}, which is neither random_K nor "
                     f"a shipped world: checked by name only", quiet=quiet)
            elif same is not None:
                problems.append(f"{stream} was trained or tuned on {name}, the same arena as {same}")
    if problems:
        raise ProtocolError("an evaluation arena is one a model has seen", problems +
                            ["evaluate on arenas no model has seen: random:N (random_world(%d + k)) or other files"
                             % EVAL_WORLD_SEED])


def run_name(arena: str, sim_seed: int, controller: str = DEFAULT_CONTROLLER) -> str:
    """A run's folder under ``DIR/runs``: another controller's run of the same arena and seed is another run, kept
    beside it rather than in its place."""
    return f"{arena}_s{sim_seed}" + ("" if controller == DEFAULT_CONTROLLER else f"_{controller}")


def run_manifest(arena: Arena, duration: float, sim_seed: int, models: list[str], lengths: list[float],
                 stages: list[str] = (), halves: list[str] = (), controller: str = DEFAULT_CONTROLLER) -> dict:
    from irmap.learners_onnx.evaluate import build_manifest

    manifest = build_manifest(str(arena.path), duration, sim_seed, models, stages, halves, controller)
    manifest["session"] = "protocol"
    manifest["nodes"]["grid"]["config"]["maps_after"] = [scans_of(t) for t in lengths]
    return manifest


def arena_scores(dense, truth) -> dict[str, float]:
    """Equation (10) over every cell of the world, an unobserved one counted as p = 0.5 (log-odds 0);
    ``dense``: a map as :func:`~framework.mapping.occupancy.load_npz` reads it."""
    from irmap.framework.mapping.occupancy import map_fitness
    from irmap.learners_onnx.evaluate import on_truth_lattice

    logodds, observed, res, origin = dense
    l, o = on_truth_lattice(logodds, observed, origin, res, truth)
    l = np.where(o, l, 0.0)
    m = map_fitness(l, np.ones_like(o), truth.origin, res, truth.lookup, truth.inside)
    return {"arena_all": m["fitness_all"], "arena_occupied": m["fitness_occupied"]}


def error_split(dense, truth, cover: np.ndarray | None = None) -> dict[str, float]:
    """Where a map's "all" loses: the error on the free and on the occupied observed cells inside the world (each
    over every such cell, so that they add up to 1 - fitness_all), the part of it on the boundary cells (a free
    cell next to an occupied one or the other way round, 8-neighbours: where the surface lies is ambiguous by a
    cell), the share of free ones it calls occupied (p > 0.5) and of occupied ones it calls free, and the share
    of the world's cells it observed. With ``cover`` (:func:`~framework.mapping.world.cell_coverage` of the
    truth): where "occupied" loses, the share of its observed occupied cells that are grazed (covered under
    ``GRAZED``), the share of its "occupied" error on them, and the share of them it calls occupied."""
    from scipy.ndimage import binary_dilation

    from irmap.framework.mapping.occupancy import dense_cells, probability

    logodds, observed, res, origin = dense
    cells = dense_cells(observed, origin, res)
    prob = probability(np.asarray(logodds)[observed])
    keep = np.asarray(truth.inside(cells), dtype=bool).reshape(-1)
    cells, prob = cells[keep], prob[keep]
    occ = np.asarray(truth.lookup(cells), dtype=bool).reshape(-1)
    n, world_cells = len(prob), truth.occupied.size  # the truth's lattice is the world (arena and walls)
    grid = truth.occupied
    ring = np.ones((3, 3), bool)
    boundary = (grid & binary_dilation(~grid, ring)) | (~grid & binary_dilation(grid, ring))
    on_boundary = boundary[cells[:, 0] - truth.i0, cells[:, 1] - truth.j0]
    err = np.where(occ, 1.0 - prob, prob)

    def share(k, of):
        return float(k / of) if of else float("nan")

    out = {"free_error": share(prob[~occ].sum(), n), "occupied_error": share((1.0 - prob[occ]).sum(), n),
           "boundary_error": share(err[on_boundary].sum(), n),
           "free_called_occupied": share(int((prob[~occ] > 0.5).sum()), int((~occ).sum())),
           "occupied_called_free": share(int((prob[occ] < 0.5).sum()), int(occ.sum())),
           "coverage": share(n, world_cells)}
    if cover is not None:
        occ_cells, p_occ = cells[occ], prob[occ]
        grazed = cover[occ_cells[:, 0] - truth.i0, occ_cells[:, 1] - truth.j0] < GRAZED
        out.update({"grazed_share": share(int(grazed.sum()), len(p_occ)),
                    "grazed_error": share((1.0 - p_occ[grazed]).sum(), (1.0 - p_occ).sum()),
                    "grazed_called_occupied": share(int((p_occ[grazed] > 0.5).sum()), int(grazed.sum()))})
    return out


def same_cells_all(dense, first: np.ndarray, truth) -> float:
    """Equation (10) "all" of ``dense`` over the global cells ``first`` (those the stream had observed, inside the
    world, at the shortest length: a later map's lattice holds them all, and one a version-2 stage leaves
    unobserved later counts as p = 0.5, log-odds 0). Beside "all",
    which a longer drive also scores on the cells it adds, this says whether the map got worse where it was."""
    from irmap.framework.mapping.occupancy import fitness, origin_cell, probability

    i0, j0 = origin_cell(dense.origin, dense.resolution)
    return fitness(probability(np.asarray(dense.logodds)[first[:, 0] - i0, first[:, 1] - j0]), truth.lookup(first))


def classic_cells(dense, classic, truth) -> dict[str, float]:
    """Like for like with the classic model (``classic``, its map of the same drive and length): equation (10)
    "all" and "occupied" of ``dense`` over the cells inside the world that both maps observed
    (``classic_cells_*``), and the classic model's over the same cells (``classic_there_*``); the share of the
    cells ``dense`` observed that classic did not, and "all" over those. A stream that decides more cells than
    classic is scored on them too in "all"; these say whether it is behind on the cells both decide or on its own."""
    from irmap.framework.mapping.occupancy import fitness, probability
    from irmap.learners_onnx.evaluate import on_truth_lattice

    l, seen = on_truth_lattice(dense.logodds, dense.observed, dense.origin, dense.resolution, truth)
    lc, ref = on_truth_lattice(classic.logodds, classic.observed, classic.origin, classic.resolution, truth)
    p, pc, y = probability(l), probability(lc), truth.occupied
    both, beyond = seen & ref, seen & ~ref
    return {"classic_cells_all": fitness(p[both], y[both]), "classic_cells_occupied": fitness(p[both & y], y[both & y]),
            "classic_there_all": fitness(pc[both], y[both]),
            "classic_there_occupied": fitness(pc[both & y], y[both & y]),
            "beyond_classic_share": float(beyond.sum() / seen.sum()) if seen.any() else float("nan"),
            "beyond_classic_all": fitness(p[beyond], y[beyond])}


def score_run(run_dir: Path, world_path: Path, streams: list[str], lengths: list[float]) -> dict:
    """Every stream's scores at every length: {stream: {"<length>": {column: value}}}. Each map is read once,
    the world's ground truth made once."""
    from irmap.framework.mapping.occupancy import dense_cells, load_npz, map_fitness
    from irmap.framework.mapping.world import cell_coverage, ground_truth, load_world

    world = load_world(world_path)
    truth = cover = None
    out: dict = {}

    def read(stream: str, t: float):
        npz = run_dir / "maps" / f"after_{scans_of(t)}" / f"{stream}.npz"
        if not npz.exists():
            raise ProtocolError(f"{npz} is missing: the run did not reach {t:g} s", [f"see {run_dir / 'logs'}"])
        return load_npz(npz)

    classic = {t: read("classic", t) for t in lengths} if "classic" in streams else {}
    for stream in streams:
        out[stream] = {}
        first = None
        for t in lengths:
            dense = classic[t] if stream == "classic" else read(stream, t)
            if truth is None:
                truth = ground_truth(world, dense.resolution)
                cover = cell_coverage(world, truth)
            s = map_fitness(dense.logodds, dense.observed, dense.origin, dense.resolution, truth.lookup, truth.inside)
            s.update(arena_scores(dense, truth))
            s.update(error_split(dense, truth, cover))
            if first is None:  # lengths are sorted: this is the shortest
                cells = dense_cells(dense.observed, dense.origin, dense.resolution)
                first = cells[np.asarray(truth.inside(cells), dtype=bool).reshape(-1)]
            s["same_cells_all"] = same_cells_all(dense, first, truth)
            s.update(classic_cells(dense, classic[t], truth) if classic else dict.fromkeys(LIKE_FOR_LIKE, math.nan))
            out[stream][f"{t:g}"] = {k: s[k] for k in (*COLUMNS, *DIAGNOSTICS, "cells_scored")}
    return out


def mean_ci(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95 % confidence interval (Student's t; nan with fewer than two values)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if not len(v):
        return float("nan"), float("nan")
    if len(v) < 2:
        return float(v.mean()), float("nan")
    from scipy.stats import t as student

    return float(v.mean()), float(student.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))


def aggregate(runs: list[dict], streams: list[str], lengths: list[float]) -> dict:
    """{stream: {"<length>": {column: {"mean", "ci95", "n"}}}} over the runs."""
    out: dict = {}
    for stream in streams:
        out[stream] = {}
        for t in lengths:
            key = f"{t:g}"
            cell = {}
            for col in (*COLUMNS, *DIAGNOSTICS):
                vals = [r["scores"][stream][key][col] for r in runs]
                m, ci = mean_ci(vals)
                # n: the runs where the score is defined (no occupied cell observed: none)
                cell[col] = {"mean": m, "ci95": ci, "n": sum(v is not None and math.isfinite(v) for v in vals)}
            out[stream][key] = cell
    return out


def paired(runs: list[dict], minus: tuple[str, float], plus: tuple[str, float], col: str = "fitness_all") -> dict:
    """``{"mean", "ci95", "n", "falls"}`` of score(plus) - score(minus), run by run (the same drive: paired), over the
    runs where both are defined; ``falls``: in how many of them it is below 0."""
    d = []
    for r in runs:
        a, b = r["scores"][minus[0]][f"{minus[1]:g}"][col], r["scores"][plus[0]][f"{plus[1]:g}"][col]
        if a is not None and b is not None and math.isfinite(a) and math.isfinite(b):
            d.append(b - a)
    m, ci = mean_ci(d)
    return {"mean": m, "ci95": ci, "n": len(d), "falls": sum(x < 0 for x in d)}


def length_steps(runs: list[dict], streams: list[str], lengths: list[float]) -> dict:
    """{stream: {"<a> -> <b>": :func:`paired`}}: "all" after b minus after a, for each two consecutive lengths (the
    same drive's two snapshots). A mean below 0 whose interval holds 0 is a fall these runs cannot tell from none."""
    ordered = sorted(lengths)
    return {s: {f"{a:g} -> {b:g}": paired(runs, (s, a), (s, b)) for a, b in zip(ordered, ordered[1:])}
            for s in streams}


def classic_leads(runs: list[dict], streams: list[str], lengths: list[float]) -> dict:
    """{stream: {"<length>": {column: :func:`paired`}}}: a learned stream's "all" and "occupied" minus the classic
    model's, run by run (both maps of one drive), at each length; ``falls`` counts the runs it is behind in."""
    if "classic" not in streams:
        return {}
    return {s: {f"{t:g}": {c: paired(runs, ("classic", t), (s, t), c) for c in ("fitness_all", "fitness_occupied")}
                for t in lengths} for s in streams if s != "classic"}


def _pm(c: dict, runs: int) -> str:
    if not math.isfinite(c["mean"]):
        return "n/a"
    return (f"{c['mean']:.4f}" + (f" ± {c['ci95']:.4f}" if math.isfinite(c["ci95"]) else "")
            + (f" ({c['n']} of {runs} runs)" if c["n"] < runs else ""))


def verdicts(agg: dict, streams: list[str], lengths: list[float], steps: dict | None = None,
             leads: dict | None = None) -> list[str]:
    """The issue's goals, each said met or not, of the best learned stream (the best mean "all" at GOAL_LENGTH_S,
    else at the longest length). ``steps`` (:func:`length_steps`): each fall's paired size and interval is said;
    ``leads`` (:func:`classic_leads`): the best stream's smallest lead over the classic model, likewise."""
    learned = [s for s in streams if s != "classic"]
    if not learned or "classic" not in streams:
        return []
    at = f"{GOAL_LENGTH_S:g}" if GOAL_LENGTH_S in lengths else f"{max(lengths):g}"

    def all_at(s: str) -> float:
        v = agg[s][at]["fitness_all"]["mean"]
        return v if math.isfinite(v) else -math.inf

    best = max(learned, key=all_at)
    lines = [f"best learned stream (mean \"all\" at {at} s): `{best}`"]
    ahead = all(agg[best][f"{t:g}"][c]["mean"] > agg["classic"][f"{t:g}"][c]["mean"]
                for t in lengths for c in ("fitness_all", "fitness_occupied"))
    smallest = ""
    if leads and best in leads:
        t, c = min(((t, c) for t in lengths for c in ("fitness_all", "fitness_occupied")),
                   key=lambda tc: _or_inf(leads[best][f"{tc[0]:g}"][tc[1]]["mean"]))
        said = _paired_text(leads[best][f"{t:g}"][c], "behind")
        smallest = f" (smallest lead, \"{c.split('_')[1]}\" at {t:g} s{said})"
    lines.append(f"- ahead of the classic model in both columns at every length: {'yes' if ahead else 'no'}{smallest}")
    like = all(agg[best][f"{t:g}"][f"classic_cells_{c}"]["mean"] > agg[best][f"{t:g}"][f"classic_there_{c}"]["mean"]
               for t in lengths for c in ("all", "occupied"))
    lines.append(f"- ahead of the classic model on the cells both observed, in both columns at every length: "
                 f"{'yes' if like else 'no'}")
    for col, goal in GOALS.items():
        v = agg[best][at][col]["mean"]
        lines.append(f"- {col} at {at} s >= {goal}: {'yes' if v >= goal else 'no'} ({v:.4f})")
    for s in learned:
        means = [agg[s][f"{t:g}"]["fitness_all"]["mean"] for t in sorted(lengths)]
        falls = [f"{a:g} -> {b:g} s" + _step(steps, s, f"{a:g} -> {b:g}")
                 for a, b, x, y in zip(sorted(lengths), sorted(lengths)[1:], means, means[1:]) if y < x]
        if falls:
            lines.append(f"- `{s}`: \"all\" falls as the drive gets longer ({'; '.join(falls)})")
    return lines


def _or_inf(v: float) -> float:
    return v if math.isfinite(v) else math.inf


def _paired_text(c: dict | None, below: str = "falls") -> str:
    """": -0.0041 ± 0.0062 paired, falls in 6 of 10 runs", of a :func:`paired` result."""
    if c is None or not math.isfinite(c["mean"]):
        return ""
    ci = f" ± {c['ci95']:.4f}" if math.isfinite(c["ci95"]) else ""
    mean = f"{c['mean']:+.5f}" if 0 < abs(c["mean"]) < 5e-5 else f"{c['mean']:+.4f}"  # not "-0.0000"
    return f": {mean}{ci} paired, {below} in {c['falls']} of {c['n']} runs"


def _step(steps: dict | None, stream: str, key: str) -> str:
    return _paired_text((steps or {}).get(stream, {}).get(key))


def table_markdown(agg: dict, streams: list[str], lengths: list[float], header: str, runs: int,
                   steps: dict | None = None, leads: dict | None = None) -> str:
    parts = [f"# The evaluation protocol: fitness against drive length\n\n{header}\n"]
    for t in lengths:
        key = f"{t:g}"
        lines = [f"## {key} simulated s\n", "| stream | all | occupied | arena-wide all | arena-wide occupied |",
                 "|---|---|---|---|---|"]
        for s in streams:
            c = agg[s][key]
            lines.append(f"| {s} | " + " | ".join(_pm(c[col], runs) for col in COLUMNS) + " |")
        parts.append("\n".join(lines) + "\n")
    lines = ["## Where \"all\" loses (means over the runs)\n",
             "1 - all = free error + occupied error: the error on the observed free and occupied cells, over all "
             "observed cells; \"boundary\": the part of it on the cells next to a cell of the other kind. \"free "
             "called occupied\": the share of observed free cells at p > 0.5; \"occupied called free\": of observed "
             "occupied cells at p < 0.5; coverage: the share of the world observed. Where \"occupied\" loses: "
             f"\"grazed\" are the observed occupied cells a surface covers less than {GRAZED:.0%} of; their share of "
             "those cells, their share of the \"occupied\" error, and the share of them at p > 0.5. \"Same cells\": \"all\" "
             "over the cells the map had observed at the shortest length (did it get worse where it was?).\n",
             "| stream | length s | free error | occupied error | boundary | free called occupied | "
             "occupied called free | coverage | grazed | grazed's error | grazed called occupied | all, same cells |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def means(c: dict, keys) -> str:
        return " | ".join(f"{c[k]['mean']:.4f}" if math.isfinite(c[k]["mean"]) else "n/a" for k in keys)

    for s in streams:
        for t in lengths:
            lines.append(f"| {s} | {t:g} | " + means(agg[s][f"{t:g}"], WHERE_LOST) + " |")
    parts.append("\n".join(lines) + "\n")
    if "classic" in streams:
        lines = ["## Like for like with the classic model (means over the runs)\n",
                 "\"all\" and \"occupied\" of the stream and of the classic model over the same cells, those both "
                 "observed; the share of the stream's observed cells the classic model did not observe, and the "
                 "stream's \"all\" over those. A stream that observes more cells is scored on them too; these say "
                 "where it is ahead or behind.\n",
                 "| stream | length s | all, both's cells | classic's all there | occupied, both's cells | "
                 "classic's occupied there | share beyond classic | all beyond classic |", "|---|---|---|---|---|---|---|---|"]
        for s in streams:
            if s == "classic":
                continue
            for t in lengths:
                lines.append(f"| {s} | {t:g} | " + means(agg[s][f"{t:g}"], LIKE_FOR_LIKE) + " |")
        parts.append("\n".join(lines) + "\n")
    v = verdicts(agg, streams, lengths, steps, leads)
    if v:
        parts.append("## The goals (issue #13)\n\n" + "\n".join(v) + "\n")
    parts.append("Mean over the runs ± the half-width of a 95 % confidence interval (Student's t). \"all\" and "
                 "\"occupied\": equation (10) over the observed cells inside the world; \"arena-wide\": over every "
                 "cell of the world, an unobserved one counted as p = 0.5. Each length's map is the first part of "
                 "one longer drive (learners_onnx/protocol.py). \"k of n runs\": the score is defined in k runs "
                 "only (\"occupied\" where no occupied cell was observed is not). A fall of \"all\" is also given "
                 "paired: the mean of each run's own change between the two lengths ± its 95 % half-width, and in "
                 "how many runs it fell; an interval that holds 0 is a fall these runs cannot tell from none. The "
                 "smallest lead over the classic model is paired likewise (each run's two maps of one drive). The "
                 "yes and no, and which steps fall, compare the means; a paired figure is over the runs where both "
                 "scores are defined.\n")
    return "\n".join(parts)


def figure(agg: dict, streams: list[str], lengths: list[float], path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    panels = (("fitness_all", "all (observed cells)"), ("fitness_occupied", "occupied (observed cells)"),
              ("arena_all", "arena-wide (unobserved = 0.5)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.4 * len(panels), 4.0), squeeze=False)
    xs = sorted(lengths)
    for ax, (col, label) in zip(axes[0], panels):
        for s in streams:
            ys = [agg[s][f"{t:g}"][col]["mean"] for t in xs]
            es = [agg[s][f"{t:g}"][col]["ci95"] for t in xs]
            es = [e if math.isfinite(e) else 0.0 for e in es]
            style = {"color": "black", "linestyle": "--", "linewidth": 2} if s == "classic" else {}
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=s, **style)
        ax.set_xscale("log")
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_xticks(xs, [f"{t:g}" for t in xs])
        ax.set_xlabel("drive length (simulated s)")
        ax.set_ylabel("fitness, equation (10)")
        ax.set_title(label, fontsize=10)
        ax.grid(True, alpha=0.3)
        lo = ax.get_ylim()[0]
        ax.set_ylim(max(0.0, lo), 1.0)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.92, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _json_safe(v):
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def changed_stages(done: dict | None, manifest: dict, inputs: dict, stages: dict) -> list[str]:
    """The stages whose files alone changed since ``done`` (a run's ``scores.json``) was driven: the same manifest,
    world and every other model's file. Empty when the run is the same, or when anything else changed."""
    if done is None or done.get("manifest") != manifest or not isinstance(done.get("inputs"), dict):
        return []
    old, new = done["inputs"], inputs
    if {k: v for k, v in old.items() if k != "models"} != {k: v for k, v in new.items() if k != "models"}:
        return []
    before, now = old.get("models") or {}, new.get("models") or {}
    differ = sorted(m for m in set(before) | set(now) if before.get(m) != now.get(m))
    return differ if differ and set(before) == set(now) and all(m in stages for m in differ) else []


def restage(run_dir: Path, stages: list, lengths: list[float], clamp: tuple[float, float]) -> None:
    """Each stage's map after each length made again from its inputs' maps of the run, as the grid makes it
    (``ServedStage.apply_files`` of ``maps/after_<N>``, as ``plugins/grid.py`` does): a stage is a function of the
    maps, so a retrained one needs no drive. Only those snapshots, which the protocol scores, are written; the
    run's final maps and metrics stay the session's own."""
    from irmap.framework.mapping.occupancy import save_npz

    for t in lengths:
        folder = run_dir / "maps" / f"after_{scans_of(t)}"
        for stage in stages:
            m = stage.apply_files(folder, clamp)
            save_npz(folder / f"{stage.name}.npz", m.logodds, m.observed, m.resolution, m.origin)


def ensure_run(arena: Arena, sim_seed: int, run_dir: Path, manifest: dict, inputs: dict, streams: list[str],
               lengths: list[float], *, quiet: bool = False, stages: dict | None = None) -> dict | int:
    """The scored run of ``manifest`` in ``run_dir`` (its ``scores.json``): reused when it is there with the same
    manifest and inputs, scored again from its maps when an older scorer scored it, its stages' maps made again
    from its maps when only the files of some of ``stages`` (name: served stage) changed, else launched afresh.
    A failed launch is said on stderr and its exit code returned."""
    import sys

    from irmap.framework.launcher import launch
    from irmap.framework.manifest import load_manifest
    from irmap.framework.mapping.occupancy import DEFAULT_CLAMP
    from irmap.framework.progress import info, stdout_elsewhere

    scores_path = run_dir / "scores.json"
    done = json.loads(scores_path.read_text()) if scores_path.exists() else None
    again = changed_stages(done, manifest, inputs, stages or {})
    if again:
        clamp = tuple(manifest["nodes"]["grid"]["config"].get("clamp", DEFAULT_CLAMP))
        restage(run_dir, [stages[s] for s in again], lengths, clamp)
        info(f"{arena.name}, seed {sim_seed}: {', '.join(again)} made again from its maps (the stage's file changed; "
             "nothing driven)", quiet=quiet)
        restaged = dict(done.get("restaged") or {})
        for s in again:
            restaged[s] = {"driven_with": restaged.get(s, {}).get("driven_with", done["inputs"]["models"][s]),
                           "now": inputs["models"][s]}
        done = {**done, "inputs": inputs, "restaged": restaged, "scorer": None}
    if done is None or (done.get("manifest"), done.get("inputs")) != (manifest, inputs):
        if run_dir.exists():
            shutil.rmtree(run_dir)  # a run cut short: its checkpoints must not be taken up again
        run_dir.mkdir(parents=True)
        manifest_path = run_dir / "manifest.yaml"
        manifest_path.write_text(yaml.safe_dump(manifest, sort_keys=False))
        with stdout_elsewhere(quiet=True):
            rc = launch(load_manifest(manifest_path), run_dir)
        if rc != ExitCode.OK:
            print(f"error: the run of {arena.name}, seed {sim_seed} failed (exit code {rc}); "
                  f"see {run_dir / 'logs'}", file=sys.stderr)
            return int(rc)
        done = {"arena": arena.name, "world": str(arena.path), "sim_seed": sim_seed, "manifest": manifest,
                "inputs": inputs}
    elif done.get("scorer") == SCORER_VERSION:
        info(f"{arena.name}, seed {sim_seed}: reused {scores_path}", quiet=quiet)
    else:
        info(f"{arena.name}, seed {sim_seed}: scored again from its maps (scorer {SCORER_VERSION})", quiet=quiet)
    if done.get("scorer") != SCORER_VERSION:
        done = {**done, "scorer": SCORER_VERSION, "scores": score_run(run_dir, arena.path, streams, lengths)}
        scores_path.write_text(json.dumps(_json_safe(done), indent=1))
    return done


def run_protocol(args) -> int:
    """``irmap evaluate --worlds ...``: every run (reusing finished ones), then the table, JSON and figure."""
    import shlex

    from irmap.framework.progress import bar
    from irmap.learners_onnx.contract import load_model
    from irmap.learners_onnx.evaluate import MODELS_DIR, controller_args, driven_by, session_stages, stage_halves

    out: Path = args.out
    controller = args.controller
    models = list(dict.fromkeys(args.models))
    lengths = sorted({float(t) for t in (args.lengths or DEFAULT_LENGTHS)})
    seeds = 1 if args.seeds is None else args.seeds
    if not lengths or lengths[0] <= 0:
        raise ProtocolError("--lengths: give positive simulated times, e.g. --lengths 60 120 300 600")
    if not 1 <= seeds <= MAX_SEEDS:
        raise ProtocolError(f"--seeds {seeds}: give 1 to {MAX_SEEDS} runs per arena")
    out.mkdir(parents=True, exist_ok=True)
    arenas = parse_worlds(args.worlds, out)
    if len(arenas) > MAX_ARENAS:
        raise ProtocolError(f"--worlds gives {len(arenas)} arenas: {MAX_ARENAS} at most")
    served = {m: load_model(MODELS_DIR / f"{m}.onnx") for m in models}
    stages = session_stages(args.stages, models)
    served.update(stages)  # a stage names its training arenas as a model does
    check_unseen(arenas, served, quiet=args.quiet)
    streams = ["classic", *models, *stages]
    duration = max(lengths)
    runs = []
    jobs = [(k, a, j) for k, a in enumerate(arenas) for j in range(seeds)]  # each arena with its seeds, in order
    with bar(total=len(jobs), desc="protocol runs", unit="run", quiet=args.quiet, leave=True) as progress:
        for k, arena, j in jobs:
            sim_seed = EVAL_SIM_SEED + j * MAX_ARENAS + (k if arena.index is None else arena.index)
            run_dir = out / "runs" / run_name(arena.name, sim_seed, controller)
            manifest = run_manifest(arena, duration, sim_seed, models, lengths, list(stages),
                                    stage_halves(stages.values()), controller)
            # what the run's maps depend on beyond the manifest's paths: a retrained model, an edited world
            inputs = {"models": {m: served[m].hash for m in served},
                      "world_sha256": hashlib.sha256(arena.path.read_bytes()).hexdigest()}
            done = ensure_run(arena, sim_seed, run_dir, manifest, inputs, streams, lengths, quiet=args.quiet,
                              stages=stages)
            if isinstance(done, int):
                return done
            runs.append(done)
            progress.update(1)
    command = "irmap evaluate " + shlex.join(["--worlds", *args.worlds, "--lengths", *[f"{t:g}" for t in lengths],
                                              "--seeds", str(seeds), "--models", *models, "--stages", *stages,
                                              *controller_args(controller), "--out", str(out)])
    header = (f"{len(arenas)} arenas x {seeds} seed(s) = {len(runs)} runs of {duration:g} simulated s"
              f"{driven_by(controller)}; "
              f"command: `{command}`")
    report = {"command": command, "arenas": [a.name for a in arenas], "seeds": seeds, "lengths_s": lengths,
              "controller": controller, "streams": streams,
              "runs": [{k: r[k] for k in ("arena", "world", "sim_seed", "scores")} for r in runs]}
    return write_report(out, report, header, f"{len(runs)} runs on {len(arenas)} unseen arenas", as_json=args.json)


def write_report(out: Path, report: dict, header: str, what: str, *, as_json: bool = False) -> int:
    """The table, figure and JSON of ``report`` (its ``runs``, ``streams``, ``lengths_s``) in ``out``; printed."""
    runs, streams, lengths = report["runs"], report["streams"], report["lengths_s"]
    agg = aggregate(runs, streams, lengths)
    steps, leads = length_steps(runs, streams, lengths), classic_leads(runs, streams, lengths)
    text = table_markdown(agg, streams, lengths, header, len(runs), steps, leads)
    (out / "protocol.md").write_text(text)
    figure(agg, streams, lengths, out / "fitness_vs_length.png", f"fitness against drive length: {what}")
    report = {**report, "summary": agg, "all_steps": steps, "leads_over_classic": leads,
              "files": {"table": str(out / "protocol.md"), "figure": str(out / "fitness_vs_length.png")}}
    (out / "protocol.json").write_text(json.dumps(_json_safe(report), indent=1))
    if as_json:
        print(json.dumps(_json_safe(report), indent=1))
    else:
        print(text)
        print(f"table: {out / 'protocol.md'}\nfigure: {out / 'fitness_vs_length.png'}\njson: {out / 'protocol.json'}")
    return 0


def pool_protocols(folders: list[Path], out: Path, *, as_json: bool = False) -> int:
    """``irmap evaluate --pool DIR...``: one table over the runs of several protocol folders, as if one command had
    run them all. Refused unless every folder scored the same streams at the same lengths, driven by the same
    controller, with the same model and stage files (each run's ``scores.json`` ``inputs``), on arenas no other
    folder has."""
    if out.resolve() in {d.resolve() for d in folders}:
        raise ProtocolError(f"--out {out} is one of the folders pooled: its report would be overwritten",
                            ["give another --out, e.g. --out out/protocol_pooled"])
    reports, files = [], set()
    for d in folders:
        path = d / "protocol.json"
        try:
            r = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ProtocolError(f"--pool {d}: no protocol report there ({path}: {exc})",
                                ["give folders written by `irmap evaluate --worlds ... --out DIR`"]) from None
        for run in r["runs"]:
            done = d / "runs" / run_name(run["arena"], run["sim_seed"], r.get("controller", DEFAULT_CONTROLLER))
            try:
                models = json.loads((done / "scores.json").read_text())["inputs"]["models"]
            except (OSError, ValueError, KeyError):
                raise ProtocolError(f"--pool {d}: run {done.name} has no scores.json with the files it served",
                                    ["run the folder's own command again (protocol.json, command)"]) from None
            files.add(json.dumps(models, sort_keys=True))
        reports.append(r)
    first = reports[0]
    for d, r in zip(folders, reports):
        for key in ("streams", "lengths_s", "controller"):
            if r.get(key) != first.get(key):
                raise ProtocolError(f"--pool {d}: its {key} {r.get(key)} are not {folders[0]}'s {first.get(key)}",
                                    ["pool folders made by the same command but --worlds"])
    if len(files) > 1:
        raise ProtocolError("--pool: the folders served different model or stage files (their runs' inputs differ)",
                            ["pool folders run with the same files, or run the others again"])
    arenas = [run["arena"] for r in reports for run in r["runs"]]  # an arena's seeds are its folder's runs
    per_folder = [{run["arena"] for run in r["runs"]} for r in reports]
    twice = sorted({a for i, x in enumerate(per_folder) for y in per_folder[i + 1:] for a in x & y})
    if twice:
        raise ProtocolError(f"--pool: {', '.join(twice)} in more than one folder", ["pool disjoint sets of arenas"])
    out.mkdir(parents=True, exist_ok=True)
    runs = [run for r in reports for run in r["runs"]]
    names = list(dict.fromkeys(arenas))
    command = "irmap evaluate --pool " + " ".join(str(d) for d in folders) + f" --out {out}"
    header = (f"{len(names)} arenas, {len(runs)} runs pooled from {len(folders)} protocol folders; command: "
              f"`{command}`; their commands: " + "; ".join(f"`{r['command']}`" for r in reports))
    report = {"command": command, "pooled": [r["command"] for r in reports], "arenas": names,
              "seeds": max(r.get("seeds", 1) for r in reports), "lengths_s": first["lengths_s"],
              "controller": first.get("controller", DEFAULT_CONTROLLER), "streams": first["streams"], "runs": runs}
    return write_report(out, report, header, f"{len(runs)} runs on {len(names)} unseen arenas, pooled",
                        as_json=as_json)
