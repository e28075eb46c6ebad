"""``irmap train-stage``: train a map stage (learners_onnx/stage.py) on maps of training arenas.

1. **Drives.** The stage's input learners map each training arena (the square and
   ``random_world(seed + k)``, k = 1..N, as ``irmap dataset`` numbers them) in one
   session of the longest ``--lengths``, simulator seed ``STAGE_SIM_SEED + k``
   (disjoint from the datasets' and the evaluation protocol's); the grid writes
   every input's map after each length (``maps_after``). Finished drives in
   ``--runs`` are reused.
2. **Rows.** Every observed cell of every (arena, length) map inside the world,
   its features as the contract says, its label the ground truth.
3. **Fit.** A ``HistGradientBoostingClassifier`` (seeded, one thread), first on
   all arenas but the last fifth (``HOLDOUT`` at least); on those, the ``threshold`` and ``gain``
   that give the best ``--objective`` (equation 10): by default, with classic among the inputs,
   ``lead``: the largest smallest lead over the classic model's maps of the same drives, in
   "all" and "occupied", at every length (issue #13's goal, ahead of it in both columns at
   every length); ``goal`` adds issue #13's all and occupied goals at 300 s to those leads
   (the smallest margin of them all); ``sum`` is the best mean all + occupied, as ``irmap tune`` chooses.
   With ``--anchors``, the same search also takes a level ``sure`` (stage contract version 2: a cell no
   anchor observed is left unobserved where the stage is less sure), allowed only where the held-out
   arena-wide score shows no cost it can tell from none (:func:`choose`). Then again on every arena,
   exported with them to ONNX.

The training arenas are the square and ``random_1`` .. ``random_24`` by default:
the six the ``_plus`` learners were trained on and 18 they have not seen (so the
stage also learns from maps as a learner makes them on a new arena). No
evaluation arena is among them: ``irmap evaluate --worlds`` refuses arenas any
model, a stage included, names in ``irmap.trained_on``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from irmap.framework.errors import ExitCode

#: simulator seed of training arena k's drive: beyond the protocol's (EVAL_SIM_SEED + 1000 j + k < 300000)
STAGE_SIM_SEED = 300_000
DEFAULT_LENGTHS = (60.0, 120.0, 300.0)
DEFAULT_INPUTS = ("nn_plus", "classic")
DEFAULT_NAME = "refined_plus"
DEFAULT_RANDOM_WORLDS = 24
#: the last fifth of the training arenas, and at least this many, choose the threshold and gain
HOLDOUT = 2
THRESHOLDS = tuple(round(0.05 + 0.05 * k, 2) for k in range(14))  # 0.05 .. 0.7
GAINS = (0.5, 1.0, 2.0, 4.0, 8.0)
#: with --anchors, the levels of |log-odds| below which a cell no anchor observed may be left unobserved
SURE_LEVELS = (0.0, 1.0, 2.0, 4.0, 8.0)
#: the boosted trees: a few hundred shallow trees (HistGradientBoostingClassifier's defaults otherwise)
#: how the threshold and gain are chosen on the held-out arenas (--objective)
OBJECTIVES = {"lead": "the smallest lead over the classic model, in all or occupied, at any length",
              "goal": "the smallest of those leads and of all and occupied at 300 s above issue #13's goals, "
                      "0.98 and 0.97 (learners_onnx.protocol.GOALS)",
              "sum": "the mean of all + occupied over the lengths"}
OBJECTIVES_SHORT = {"lead": "smallest lead", "goal": "smallest margin", "sum": "mean all + occupied"}
#: the objectives scored against the classic model's maps of the held-out drives (classic must be an input)
AGAINST_CLASSIC = ("lead", "goal")
HGB = {"max_iter": 200, "learning_rate": 0.1, "early_stopping": False}
SCALE = 10.0  # log-odds are read up to the grid's clamp


def training_arenas(world: Path, n_random: int, seed: int, folder: Path):
    """The square (``world``) and ``random_world(seed + k)``, k = 1..n, written to ``folder``."""
    from irmap.framework.mapping.world import dump_world, load_world, random_world
    from irmap.learners_onnx.protocol import Arena

    arenas = [Arena(load_world(world).name, Path(world).resolve())]
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(1, n_random + 1):
        w = random_world(seed + k)
        path = folder / f"{w.name}.yaml"
        path.write_text(dump_world(w))
        arenas.append(Arena(w.name, path.resolve()))
    return arenas


def map_rows(maps, params, truth) -> tuple[np.ndarray, np.ndarray]:
    """The contract's rows of one (arena, length) and their labels, for the observed cells inside the world."""
    from irmap.framework.mapping.occupancy import origin_cell
    from irmap.learners_onnx.stage import common_lattice, window_features

    L, O, origin = common_lattice(maps, params.resolution)
    X, rc = window_features(L, O, params)
    i0, j0 = origin_cell(origin, params.resolution)
    cells = rc + np.array([i0, j0])
    keep = np.asarray(truth.inside(cells), dtype=bool).reshape(-1)
    return X[keep], np.asarray(truth.lookup(cells[keep]), dtype=bool).reshape(-1)


class Held(NamedTuple):
    """One held-out (arena, length) map: its cells' P(occupied) and truth, whether an anchor observed each
    (None: every cell is an anchor's), and how many cells the world has (0: unknown, no arena-wide score)."""

    t: float
    p: np.ndarray
    y: np.ndarray
    anchored: np.ndarray | None = None
    world_cells: int = 0


def held_scores(p_maps, threshold: float, gain: float, sure: float = 0.0) -> dict:
    """Per length, the mean all and occupied (equation 10) of the stage's maps at (threshold, gain), a cell no
    anchor observed left out where |log-odds| < ``sure``, and the mean arena-wide all (every world cell, one
    unobserved counted as p = 0.5; nan without ``world_cells``): {length: (all, occupied, arena-wide)};
    ``p_maps`` are :class:`Held` maps, or (length, P(occupied), truth) tuples."""
    return _means(per_map_scores(p_maps, threshold, gain, sure))


def _means(per: dict) -> dict:
    """{length: the mean of each score over the maps} of :func:`per_map_scores`."""
    return {t: tuple(float(v) for v in np.mean(s, axis=0)) for t, s in sorted(per.items())}


def _logodds(p: np.ndarray, threshold: float, gain: float) -> np.ndarray:
    """The stage's map log-odds of P(occupied) ``p`` at (threshold, gain), as ``ServedStage.apply`` makes them."""
    from irmap.framework.mapping.occupancy import DEFAULT_CLAMP

    q = np.clip(p, 1e-6, 1 - 1e-6)
    return np.clip(gain * (np.log(q / (1 - q)) - math.log(threshold / (1 - threshold))), *DEFAULT_CLAMP)


def _map_scores(h: Held, l: np.ndarray, sure: float) -> tuple[float, float, float]:
    """(all, occupied, arena-wide) of one held-out map whose cells have log-odds ``l``, a cell no anchor observed
    left out where |l| < ``sure``."""
    from irmap.framework.mapping.occupancy import fitness, probability

    keep = np.ones(len(l), bool) if h.anchored is None or sure <= 0 else h.anchored | (np.abs(l) >= sure)
    prob, y = probability(l[keep]), h.y[keep]
    # the world's other cells, unobserved or left out, count 0.5 each
    arena = (1.0 - (np.abs(prob - y).sum() + 0.5 * (h.world_cells - len(y))) / h.world_cells
             if h.world_cells else math.nan)
    return fitness(prob, y), fitness(prob[y], y[y]), arena


def _grouped(p_maps: list[Held], scores) -> dict:
    per: dict[float, list[tuple[float, float, float]]] = {}
    for h, s in zip(p_maps, scores, strict=True):
        per.setdefault(h.t, []).append(s)
    return per


def per_map_scores(p_maps, threshold: float, gain: float, sure: float = 0.0) -> dict:
    """:func:`held_scores` map by map, in ``p_maps`` order: {length: [(all, occupied, arena-wide), ...]}."""
    p_maps = [Held(*m) for m in p_maps]
    return _grouped(p_maps, [_map_scores(h, _logodds(h.p, threshold, gain), sure) for h in p_maps])


def arena_cost(kept: dict, left: dict) -> dict:
    """Per length, the arena-wide change of leaving cells out, map by map (``left`` minus ``kept``, both
    :func:`per_map_scores`): {length: (mean, 95 % half-width)}."""
    from irmap.learners_onnx.protocol import mean_ci

    return {t: mean_ci([b[2] - a[2] for a, b in zip(kept[t], left[t], strict=True)]) for t in kept}


def costs_nothing(cost: dict) -> bool:
    """Whether leaving the cells out costs nothing arena-wide that the held-out maps can tell from none: at every
    length the mean change is at least 0, or its 95 % interval holds 0 (one map: the mean alone)."""
    return all(m >= -1e-12 or (math.isfinite(ci) and m + ci >= 0) for m, ci in cost.values())


def objective_score(scores: dict, objective: str, reference: dict | None) -> float:
    """``sum``: the mean of all + occupied over the lengths (as ``irmap tune`` scores). ``lead``: the smallest
    lead over ``reference`` (the classic model's {length: (all, occupied)}), in either column, at any length.
    ``goal``: the smallest of those leads and of "all" and "occupied" at GOAL_LENGTH_S above issue #13's goals
    (``learners_onnx.protocol.GOALS``): positive when the held-out maps meet every goal a stage can meet in-world."""
    if objective == "sum":
        return float(np.mean([s[0] + s[1] for s in scores.values()]))
    assert reference is not None
    lead = min(min(s[0] - reference[t][0], s[1] - reference[t][1]) for t, s in scores.items() if t in reference)
    if objective == "lead":
        return lead
    from irmap.learners_onnx.protocol import GOAL_LENGTH_S, GOALS

    a, o = scores[GOAL_LENGTH_S][:2]
    return min(lead, a - GOALS["fitness_all"], o - GOALS["fitness_occupied"])


class Choice(NamedTuple):
    threshold: float
    gain: float
    score: float
    #: the level below which a cell no anchor observed is left unobserved (0: every cell kept)
    sure: float = 0.0


def choose(p_maps, objective: str = "sum", reference: dict | None = None,
           sure_levels: tuple[float, ...] = (0.0,)) -> Choice:
    """The (threshold, gain, sure) of the best ``objective`` over the held-out maps (ties: the first in search
    order, the lowest level first), and that score.

    A level above 0 leaves out cells no anchor observed, and the in-world scores count only the cells a map
    observed: so a level is allowed at a (threshold, gain) only where it costs nothing arena-wide
    (:func:`costs_nothing`: map by map against the same (threshold, gain) keeping every cell, at every length,
    no fall the held-out maps can tell from none). The cells it leaves out are then no better than a guess
    (issue #13: a map must not win by observing less).
    """
    from irmap.learners_onnx.protocol import ProtocolError

    p_maps = [Held(*m) for m in p_maps]
    p_maps = [m for m in p_maps if m.y.any()]  # a map with no occupied cell has no "occupied" score
    if not p_maps:
        raise ProtocolError("the held-out arenas' maps have no occupied cell observed: nothing to choose the "
                            "threshold and gain on", ["give longer --lengths or more --random-worlds"])
    levels = sorted(set(sure_levels) | {0.0})
    best = Choice(THRESHOLDS[0], GAINS[0], -math.inf)
    for t in THRESHOLDS:
        for g in GAINS:
            ls = [_logodds(h.p, t, g) for h in p_maps]  # once, whatever the levels
            kept = _grouped(p_maps, [_map_scores(h, l, 0.0) for h, l in zip(p_maps, ls)])
            for level in levels:
                maps = kept if level == 0 else _grouped(p_maps, [_map_scores(h, l, level) for h, l in zip(p_maps, ls)])
                if level and not costs_nothing(arena_cost(kept, maps)):
                    continue  # it would win by observing less
                score = objective_score(_means(maps), objective, reference)
                if score > best.score + 1e-12:
                    best = Choice(t, g, score, level)
    return best


def classic_scores(maps: list[tuple[float, object]], truth_of) -> dict:
    """The classic model's mean all and occupied per length over the held-out maps, each over its own observed
    cells inside the world, as the protocol scores it: {length: (all, occupied)}; ``maps`` are (length, DenseMap,
    arena index), ``truth_of`` the arena's ground truth."""
    from irmap.framework.mapping.occupancy import map_fitness

    per: dict[float, list[tuple[float, float]]] = {}
    for t, m, k in maps:
        truth = truth_of(k)
        s = map_fitness(m.logodds, m.observed, m.origin, m.resolution, truth.lookup, truth.inside)
        if math.isfinite(s["fitness_occupied"]):
            per.setdefault(t, []).append((s["fitness_all"], s["fitness_occupied"]))
    return {t: tuple(float(v) for v in np.mean(s, axis=0)) for t, s in sorted(per.items())}


def fit(X: np.ndarray, y: np.ndarray, seed: int):
    from sklearn.ensemble import HistGradientBoostingClassifier
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):  # the same trees on any machine: one thread
        return HistGradientBoostingClassifier(random_state=seed, **HGB).fit(X, y)


def export(clf, params, meta: dict[str, str], path: Path) -> None:
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType

    from irmap.learners_onnx.stage import INPUT_NAME, STAGE_KEY
    from irmap.learners_onnx.train import OPSET, _with_metadata

    onx = convert_sklearn(clf, initial_types=[(INPUT_NAME, FloatTensorType([None, params.n_features]))],
                          options={id(clf): {"zipmap": False}}, target_opset=OPSET)
    data = _with_metadata(onx.SerializeToString(), {**meta, STAGE_KEY: params.contract_json()}, meta["irmap.learner"],
                          doc="irmap map stage (learners_onnx.train_stage)")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def cmd_train_stage(args) -> int:
    from irmap.framework.mapping.occupancy import PAPER_RESOLUTION, load_npz
    from irmap.framework.mapping.robot import DEFAULT_ROBOT
    from irmap.framework.mapping.world import ground_truth, load_world
    from irmap.framework.progress import bar, info
    from irmap.learners_onnx.contract import load_model
    from irmap.sim_pybullet.controller import DEFAULT_CONTROLLER
    from irmap.learners_onnx.evaluate import MODELS_DIR
    from irmap.learners_onnx.protocol import GOAL_LENGTH_S, ProtocolError, ensure_run, run_manifest, run_name, scans_of
    from irmap.learners_onnx.stage import StageParams, load_stage

    import hashlib

    from pydantic import TypeAdapter, ValidationError

    from irmap.framework.messages import Name

    try:  # the training stack now, not after a quarter of an hour of drives
        import skl2onnx  # noqa: F401
        import sklearn  # noqa: F401
    except ImportError as exc:
        raise ProtocolError(f"irmap train-stage needs the training stack ({exc.name} is missing)",
                            ['install it: .venv/bin/pip install -e ".[train]"']) from None
    try:
        TypeAdapter(Name).validate_python(args.name)
    except ValidationError:
        raise ProtocolError(f"--name {args.name!r}: a stream name is lower-case letters, digits, _ and - "
                            "(64 at most), e.g. refined_plus") from None
    inputs = list(dict.fromkeys(args.inputs))
    from irmap.learners_onnx.evaluate import CLASSIC_HALVES

    halves = [m for m in inputs if m in CLASSIC_HALVES]
    models = [m for m in inputs if m != "classic" and m not in CLASSIC_HALVES]
    served = {m: load_model(MODELS_DIR / f"{m}.onnx") for m in models}
    lengths = sorted({float(t) for t in args.lengths})
    if not lengths or lengths[0] <= 0:
        raise ProtocolError("--lengths: give positive simulated times, e.g. --lengths 60 120 300")
    if args.random_worlds < HOLDOUT:
        raise ProtocolError(f"--random-worlds {args.random_worlds}: give at least {HOLDOUT} (the last "
                            f"{HOLDOUT} arenas choose the threshold and gain)")
    objective = args.objective or ("lead" if "classic" in inputs else "sum")
    if objective in AGAINST_CLASSIC and "classic" not in inputs:
        raise ProtocolError(f"--objective {objective}: the lead is over the classic model's maps, and classic is "
                            "not among --inputs", ["add classic to --inputs, or give --objective sum"])
    if objective == "goal" and GOAL_LENGTH_S not in lengths:
        raise ProtocolError(f"--objective goal: issue #13's goals are at {GOAL_LENGTH_S:g} s, and --lengths "
                            f"{' '.join(f'{t:g}' for t in lengths)} has no map then",
                            [f"add {GOAL_LENGTH_S:g} to --lengths"])
    anchors = list(dict.fromkeys(args.anchors or ()))
    if args.sure is not None and not anchors:
        raise ProtocolError("--sure: the levels leave out cells no anchor observed, and there is no --anchors",
                            ["add --anchors classic (the inputs whose cells are always kept), or leave out --sure"])
    levels = tuple(sorted({0.0, *(args.sure if args.sure is not None else SURE_LEVELS)})) if anchors else (0.0,)
    if not all(math.isfinite(v) and 0 <= v <= 100 for v in levels):
        raise ProtocolError(f"--sure {' '.join(f'{v:g}' for v in levels)}: give levels of log-odds from 0 to 100",
                            ["e.g. --sure 1 2 4 8 (the grid's log-odds are clamped to +-10)"])
    try:
        params = StageParams(inputs=inputs, radius=args.radius, scale=SCALE, threshold=0.5, gain=1.0,
                             resolution=PAPER_RESOLUTION, anchors=anchors, sure=0.0)
    except ValidationError as exc:
        raise ProtocolError("--inputs, --anchors or --radius cannot make a stage",
                            [f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()] +
                            ["give 1 to 8 stream names, anchors among them and a radius of 0 to 8"]) from None
    # a row's own cell's observed flag, per anchor (the contract's column layout)
    anchor_cols = [params.observed_column(inputs.index(a)) for a in anchors]
    arenas = training_arenas(args.world, args.random_worlds, args.seed, args.runs / "worlds")
    held_n = max(HOLDOUT, math.ceil(len(arenas) / 5))
    rows: list[list[tuple[np.ndarray, np.ndarray]]] = []  # per arena, per length
    classic_maps: list[tuple[float, object, int]] = []  # the held-out arenas' classic maps: the lead's reference
    truths = []
    with bar(total=len(arenas), desc="stage drives", unit="arena", quiet=args.quiet, leave=True) as progress:
        for k, arena in enumerate(arenas):
            sim_seed = STAGE_SIM_SEED + k
            run_dir = args.runs / "runs" / run_name(arena.name, sim_seed, args.controller)
            manifest = run_manifest(arena, max(lengths), sim_seed, models, lengths, halves=halves,
                                    controller=args.controller)
            manifest["session"] = "train-stage"
            # what the drive's maps depend on beyond its manifest's paths: a retrained model, an edited world
            run_inputs = {"models": {m: served[m].hash for m in models},
                          "world_sha256": hashlib.sha256(arena.path.read_bytes()).hexdigest()}
            done = ensure_run(arena, sim_seed, run_dir, manifest, run_inputs, inputs, lengths, quiet=args.quiet)
            if isinstance(done, int):
                return done
            truth = ground_truth(load_world(arena.path), params.resolution)
            truths.append(truth)
            per_length = []
            for t in lengths:
                maps = [load_npz(run_dir / "maps" / f"after_{scans_of(t)}" / f"{i}.npz") for i in inputs]
                per_length.append(map_rows(maps, params, truth))
                if "classic" in inputs and k >= len(arenas) - held_n:
                    classic_maps.append((t, maps[inputs.index("classic")], k))
            rows.append(per_length)
            progress.update(1)
    fit_part = [r for per in rows[:-held_n] for r in per]
    X, y = np.concatenate([r[0] for r in fit_part]), np.concatenate([r[1] for r in fit_part])
    info(f"fitting on {len(y)} cells of {len(arenas) - held_n} arenas ({y.mean():.3f} occupied)", quiet=args.quiet)
    clf = fit(X, y, args.seed)
    held = [Held(t, clf.predict_proba(Xh)[:, 1], yh, (Xh[:, anchor_cols] > 0.5).any(axis=1) if anchors else None,
                 truths[len(arenas) - held_n + k].occupied.size)
            for k, per in enumerate(rows[-held_n:]) for t, (Xh, yh) in zip(lengths, per)]
    reference = classic_scores(classic_maps, truths.__getitem__) if classic_maps else None
    if objective in AGAINST_CLASSIC and not set(reference or ()) & {h.t for h in held if h.y.any()}:
        raise ProtocolError(f"--objective {objective}: the classic model observed no occupied cell of the held-out arenas "
                            "at a length where the stage did, so there is no lead to measure",
                            ["give longer --lengths, or --objective sum"])
    if objective == "goal" and not any(h.t == GOAL_LENGTH_S and h.y.any() for h in held):
        raise ProtocolError(f"--objective goal: the held-out arenas' maps after {GOAL_LENGTH_S:g} s have no "
                            "occupied cell observed, so there is no \"occupied\" to hold to its goal",
                            ["give more --random-worlds, or --objective lead"])
    threshold, gain, score, sure = choose(held, objective, reference, levels)
    scored = [h for h in held if h.y.any()]
    kept_maps = per_map_scores(scored, threshold, gain)
    chosen_maps = per_map_scores(scored, threshold, gain, sure) if sure else kept_maps
    held_fit, kept_all = _means(chosen_maps), _means(kept_maps)
    unsure = (f", unsure below |log-odds| {sure:g} beyond {' '.join(anchors)}" if sure else
              f", every cell kept (--sure {' '.join(f'{v:g}' for v in levels)})" if anchors else "")
    info(f"chosen on {', '.join(a.name for a in arenas[-held_n:])}: threshold {threshold}, gain {gain}{unsure} "
         f"({OBJECTIVES[objective]} {score:.4f})", quiet=args.quiet)
    for t, (a, o, w) in held_fit.items():
        ref = f"; classic {reference[t][0]:.4f} / {reference[t][1]:.4f}" if reference and t in reference else ""
        kept = f" (every cell kept: {kept_all[t][0]:.4f} / {kept_all[t][1]:.4f} / {kept_all[t][2]:.4f})" if sure else ""
        info(f"  held out, {t:g} s: all {a:.4f} / occupied {o:.4f} / arena-wide {w:.4f}{kept}{ref}", quiet=args.quiet)
    for level in levels[1:]:  # what each level would do at the chosen threshold and gain: why it was taken or not
        maps = per_map_scores(scored, threshold, gain, level)
        s, cost = _means(maps), arena_cost(kept_maps, maps)
        info(f"  at |log-odds| < {level:g} left out: {OBJECTIVES_SHORT[objective]} "
             f"{objective_score(s, objective, reference):.4f}, all at {min(s):g} s {s[min(s)][0]:.4f}; "
             f"arena-wide {', '.join(f'{t:g} s {m:+.5f} ± {ci:.5f}' for t, (m, ci) in cost.items())}: "
             + ("no cost it can tell from none" if costs_nothing(cost) else "a cost: not allowed"), quiet=args.quiet)
    X, y = np.concatenate([r[0] for per in rows for r in per]), np.concatenate([r[1] for per in rows for r in per])
    clf = fit(X, y, args.seed)
    params = params.model_copy(update={"threshold": threshold, "gain": gain, "sure": sure,
                                       "anchors": anchors if sure else []})
    fit_report = {"cells": int(len(y)), "occupied": round(float(y.mean()), 6), "lengths_s": lengths,
                  "sim_seeds": [STAGE_SIM_SEED + k for k in range(len(arenas))],
                  "chosen_on": [a.name for a in arenas[-held_n:]], "objective": objective,
                  "chosen_score": round(score, 6),
                  "held_out": {f"{t:g}": {"all": round(s[0], 6), "occupied": round(s[1], 6)} for t, s in held_fit.items()},
                  "held_out_classic": ({f"{t:g}": {"all": round(a, 6), "occupied": round(o, 6)}
                                        for t, (a, o) in reference.items()} if reference else None),
                  "input_models": {m: served[m].hash for m in models}, "hgb": HGB, "seed": args.seed}
    if args.controller != DEFAULT_CONTROLLER:  # the default unsaid: a file trained before the option is the same
        fit_report["controller"] = args.controller
    if anchors:  # unsaid without: a file trained before the option is the same
        fit_report["sure_levels"] = list(levels)
        fit_report["held_out_arena"] = {f"{t:g}": round(s[2], 6) for t, s in held_fit.items()}
        fit_report["held_out_arena_every_cell"] = {f"{t:g}": round(s[2], 6) for t, s in kept_all.items()}
        chosen_cost = arena_cost(kept_maps, chosen_maps)
        fit_report["held_out_arena_change"] = {f"{t:g}": {"mean": round(m, 6), "ci95": round(ci, 6)}
                                               for t, (m, ci) in chosen_cost.items()}
    meta = {"irmap.version": "1", "irmap.learner": args.name, "irmap.robot": DEFAULT_ROBOT,
            "irmap.trained_on": ",".join(a.name for a in arenas), "irmap.stage_fit": json.dumps(fit_report)}
    export(clf, params, meta, args.out)
    stage = load_stage(args.out)  # what a grid will load: refused here, not in a session
    info(f"wrote {args.out} (stage {stage.name}, hash {stage.hash})", quiet=args.quiet)
    if args.json:
        print(json.dumps({"out": str(args.out), "hash": stage.hash, "params": json.loads(params.contract_json()),
                          **fit_report}))
    return ExitCode.OK


TRAIN_STAGE_DESCRIPTION = __doc__.split("\n\n", 1)[0].split(": ", 1)[1] + """

The stage reads the grid's maps of --inputs (learner streams; classic is the
hand-written model) in a window of 2R + 1 cells around each observed cell and
decides the cell again. Its file follows the contract of
learners_onnx/stages/README.md; a grid serves it with `stages: [{model: FILE}]`
(docs/architecture.md). About 15 minutes for the default 25 arenas on 2 cores."""


def register(sub: argparse._SubParsersAction) -> None:
    from irmap.framework.paths import shipped
    from irmap.sim_pybullet.cli import add_controller_option

    p = sub.add_parser("train-stage", help="train a map stage (a learned model over the maps) and export it as ONNX",
                       description=TRAIN_STAGE_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", default=DEFAULT_NAME, help=f"the stage's stream name (default {DEFAULT_NAME})")
    p.add_argument("--inputs", nargs="+", default=list(DEFAULT_INPUTS), metavar="STREAM",
                   help=f"the learner streams it reads: shipped models' names, classic, and the classic "
                        f"model's halves classic_hits and classic_free (default {' '.join(DEFAULT_INPUTS)})")
    p.add_argument("--world", type=Path, default=shipped("worlds/train_square.yaml"),
                   help="the first training arena (default the shipped train_square)")
    p.add_argument("--random-worlds", type=int, default=DEFAULT_RANDOM_WORLDS, metavar="N",
                   help=f"and random_world(seed + k), k = 1..N (default {DEFAULT_RANDOM_WORLDS}: the _plus "
                        "learners' six and more they have not seen)")
    p.add_argument("--seed", type=int, default=0, help="arena and training seed (default 0)")
    p.add_argument("--lengths", nargs="+", type=float, default=list(DEFAULT_LENGTHS), metavar="S",
                   help="simulated seconds: one drive of the longest, a map after each (default 60 120 300)")
    p.add_argument("--radius", type=int, default=2, help="the window's half width in cells (default 2: 5 x 5)")
    add_controller_option(p)
    p.add_argument("--runs", type=Path, default=Path("out/models/stage"),
                   help="where the drives go; finished ones are reused (default out/models/stage)")
    p.add_argument("--objective", choices=sorted(OBJECTIVES), default=None,
                   help="how the held-out arenas choose the threshold and gain: lead (the default when classic is "
                        "an input: the largest smallest lead over the classic model's maps of those arenas, in "
                        "all and occupied, at every length), goal (the same, and all and occupied at 300 s "
                        "above issue #13's 0.98 and 0.97: the largest smallest margin of them all) or sum "
                        "(the default otherwise: the best mean all + occupied, as irmap tune chooses)")
    p.add_argument("--anchors", nargs="+", metavar="STREAM", default=None,
                   help="inputs whose observed cells the stage always decides (e.g. classic); a cell none of them "
                        "observed is then left unobserved where the stage is unsure, |log-odds| below a level "
                        "chosen on the held-out arenas with the threshold and gain, among --sure (default none: "
                        "every cell kept)")
    p.add_argument("--sure", nargs="+", type=float, metavar="L", default=None,
                   help=f"the levels of log-odds searched with --anchors, 0 to 100 (default "
                        f"{' '.join(f'{v:g}' for v in SURE_LEVELS)}); a level is taken only where the held-out "
                        "arena-wide score, every world cell, shows no fall the held-out maps can tell from none, at "
                        "any length: the cells left out are no better than a guess")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    p.set_defaults(func=cmd_train_stage)
