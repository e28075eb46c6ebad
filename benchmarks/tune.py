"""``irmap bench tune``: ``irmap tune``'s search, one candidate at a time against many fused in one pass.

    irmap bench tune                                   # 20 simulated s of train_square, dt_plus, every candidate
    irmap bench tune --duration 60 --lengths 20 40 60
    irmap bench tune --model nn --candidates 40 --rounds 5

``irmap tune`` (:mod:`learners_onnx.tune`) scores every candidate
inverse-sensor-model parameter set (:func:`~learners_onnx.tune.candidates`,
about 200) by fusing the dataset's scans with equation (8), clamped after
every scan, and scoring the map with equation (10) after each of the
``--lengths``. This benchmark times the two ways of doing that, on the same
data, the same model outputs and the same candidates:

* **one at a time**: what ``tune`` did before, per candidate
  :func:`~learners_onnx.ism.scan_logodds` over every row, then
  ``_Fusion.score_after``: one pass over the scans of each world per
  candidate, each scan's terms added with the grid's own
  :func:`~framework.mapping.occupancy.add_logodds`;
* **fused**: what ``tune`` does now (``learners_onnx.tune.fused_scores``):
  per world, the steps of ``scan_logodds`` (``finite_p``, ``prior_corrected``
  once, ``gained_logodds`` once per gain and clamp, ``kept`` per candidate)
  into [rows, C] log-odds and masks, in chunks of as many candidates as fit
  in tune's ``_CHUNK_BYTES``, each chunk through ``_Fusion.score_world`` (one
  pass over the world's scans for the whole chunk).

The dataset is recorded once (``make_dataset`` of ``--world``, ``--duration``
simulated seconds, ``--seed``, every scan), and the model's P(occupied) on
every row is computed once, as ``tune`` computes it (``load_model``,
``FeatureSet.compute_many``, ``predict``); neither is timed. Then the two
paths run ``--rounds`` times each in turns, the order rotating from round to
round (one at a time first, then fused; then fused first...), in one process
pinned to one CPU (``--no-pin`` to leave it free), so that a change of load on
a shared machine falls on both alike. Each run is timed whole, wall clock and
this process's CPU time; the table gives the median over the rounds,
candidates per second and the ratio of the medians.

The check: every run's scores (per candidate, world and length, fitness all
and fitness occupied) must be those of the first one-at-a-time run, bit for
bit (a NaN, a score with no cell of its kind seen, equal to a NaN). If not,
the results are printed and the exit status is 1.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from irmap.framework.bench import Benchmark, BenchError, Results, pin_one_cpu, progress_bar
from irmap.framework.mapping.robot import STEP_S

DEFAULT_WORLD = "train_square"
DEFAULT_MODEL = "dt_plus"
DEFAULT_DURATION_S = 20.0
DEFAULT_SEED = 0
DEFAULT_ROUNDS = 3
PATHS = ("one at a time", "fused")


def one_at_a_time(fusion, p: np.ndarray, prior: float, cands: list, at: list[float], bar) -> list:
    """Per candidate, per world, per length: (fitness all, fitness occupied), one candidate a pass."""
    from irmap.learners_onnx.ism import scan_logodds

    out = []
    for c in cands:
        l, keep, _ = scan_logodds(p, prior, c)
        out.append(fusion.score_after(l, keep, at))
        bar.update(1)
    return out


def fused(fusion, p: np.ndarray, prior: float, cands: list, at: list[float], bar) -> list:
    """The same scores as :func:`one_at_a_time`, as ``tune()`` computes them (``tune.fused_scores``)."""
    from irmap.learners_onnx.tune import fused_scores

    return fused_scores(fusion, p, prior, cands, at, bar.update)


def as_array(scores: list) -> np.ndarray:
    """[candidate][world][length] of (all, occupied) as float64[C, W, L, 2]."""
    return np.asarray(scores, dtype=np.float64)


def differences(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Where two score arrays differ, bit for bit, a NaN equal to any NaN: bool of their shape."""
    same = (a.view(np.uint64) == b.view(np.uint64)) | (np.isnan(a) & np.isnan(b))
    return ~same


def _check_args(args: argparse.Namespace) -> None:
    if not args.duration > 0:
        raise BenchError("bench tune: --duration must be > 0")
    if int(round(args.duration / STEP_S)) < 1:
        raise BenchError(f"bench tune: --duration {args.duration:g} is less than one control step ({STEP_S:g} s)")
    if args.rounds < 1:
        raise BenchError("bench tune: --rounds must be at least 1")
    if args.candidates is not None and args.candidates < 1:
        raise BenchError("bench tune: --candidates must be at least 1")
    if args.lengths is not None:
        bad = [x for x in args.lengths if not (0 < x <= args.duration and int(round(x / STEP_S)) >= 1)]
        if bad:
            raise BenchError(f"bench tune: --lengths {' '.join(f'{x:g}' for x in bad)}: give lengths in "
                             f"(0, {args.duration:g}] s (the drive), each at least one control step "
                             f"({STEP_S:g} s)")


def cmd_bench_tune(args: argparse.Namespace) -> Results:
    from irmap.benchmarks.learners import resolve_models
    from irmap.benchmarks.sim import resolve_world
    from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
    from irmap.framework.progress import enabled
    from irmap.learners_onnx.contract import load_model
    from irmap.learners_onnx.dataset import make_dataset
    from irmap.learners_onnx.tune import _CHUNK_BYTES, _Fusion, candidates, chunk_size, model_outputs

    _check_args(args)
    (model_name, model_path), = resolve_models([args.model])
    world_path = resolve_world(args.world)
    lengths = sorted(set(args.lengths)) if args.lengths else [args.duration * k / 3 for k in (1, 2, 3)]
    model = load_model(model_path, resolution=PAPER_RESOLUTION)  # make_dataset's resolution
    prior = model.class_prior
    every = candidates(prior)
    if args.candidates is not None and args.candidates > len(every):
        raise BenchError(f"bench tune: --candidates {args.candidates}: the search has {len(every)} for "
                         f"{model_name} (class prior {prior:g})", [f"give 1 to {len(every)}"])
    cands = every[:args.candidates] if args.candidates is not None else every
    cpu = pin_one_cpu() if args.pin else None

    ds = make_dataset([world_path], duration_s=args.duration, seed=args.seed, every=1,
                      resolution=PAPER_RESOLUTION, progress=enabled(args.quiet))
    t0 = time.perf_counter()
    p = model_outputs(model, ds, PAPER_RESOLUTION)
    predict_s = time.perf_counter() - t0
    fusion = _Fusion(ds)

    runs = {name: [] for name in PATHS}  # per path, per round: {"wall_s", "cpu_s"}
    scored = {name: [] for name in PATHS}  # per path, per round: the candidates its run returned scores for
    reference, mismatch = None, None
    funcs = {"one at a time": one_at_a_time, "fused": fused}
    with progress_bar(2 * args.rounds * len(cands), "bench tune", "candidate", quiet=args.quiet) as bar:
        for r in range(args.rounds):
            for name in (PATHS if r % 2 == 0 else PATHS[::-1]):
                w0, c0 = time.perf_counter(), time.process_time()
                scores = funcs[name](fusion, p, prior, cands, lengths, bar)
                wall, cpu_s = time.perf_counter() - w0, time.process_time() - c0
                runs[name].append({"round": r, "wall_s": wall, "cpu_s": cpu_s})
                scored[name].append(len(scores))
                got = as_array(scores)
                if reference is None:  # round 0 runs one at a time first: the reference
                    reference = got
                    continue
                diff = differences(reference, got) if got.shape == reference.shape else None
                if mismatch is None and (diff is None or diff.any()):
                    if diff is None:
                        mismatch = {"path": name, "round": r, "differ": None, "first": None,
                                    "what": f"{got.shape} scores, not {reference.shape}"}
                    else:
                        c, w, k, q = (int(i) for i in np.argwhere(diff)[0])
                        mismatch = {"path": name, "round": r, "differ": int(diff.sum()),
                                    "first": {"candidate": c, "params": cands[c].as_dict(), "world": w,
                                              "length_s": lengths[k], "score": ("all", "occupied")[q],
                                              "one_at_a_time": float(reference[c, w, k, q]),
                                              "this": float(got[c, w, k, q])}}

    paths = {}
    for name in PATHS:
        walls = [x["wall_s"] for x in runs[name]]
        med = float(np.median(walls))
        paths[name] = {"median_s": med, "candidates_per_s": len(cands) / med if med > 0 else math.inf,
                       "cpu_median_s": float(np.median([x["cpu_s"] for x in runs[name]])), "runs": runs[name]}
    a, b = paths["one at a time"]["median_s"], paths["fused"]["median_s"]
    chunks = [{"world": w, "rows": int(r1 - r0), "chunk": chunk_size(len(cands), r1 - r0),
               "passes": math.ceil(len(cands) / chunk_size(len(cands), r1 - r0))}
              for w, (r0, r1, *_) in enumerate(fusion.worlds)]
    f = {"world": world_path.stem, "duration_s": args.duration, "seed": args.seed, "scans": ds.n_scans,
         "rows": int(len(ds.cells)), "model": model_name, "model_file": str(model_path), "class_prior": prior,
         "candidates": len(cands), "candidates_in_search": len(every), "lengths_s": lengths,
         "rounds": args.rounds, "pinned_cpu": cpu, "cpus": os.cpu_count(), "predict_s": predict_s,
         "chunk_bytes": _CHUNK_BYTES, "fused_chunks": chunks,
         "paths": paths, "ratio": a / b if b > 0 else math.inf,
         "check": {"identical": mismatch is None, "scores": int(reference.size),
                   "scored": scored, "mismatch": mismatch}}
    return Results(f, table(f), _failure(mismatch))


def _failure(mismatch: dict | None) -> str | None:
    if mismatch is None:
        return None
    if mismatch["differ"] is None:
        return f"the {mismatch['path']} run of round {mismatch['round']} gave {mismatch['what']}"
    d = mismatch["first"]
    return (f"the {mismatch['path']} run of round {mismatch['round']} differs from one at a time in "
            f"{mismatch['differ']} scores; the first: candidate {d['candidate']} ({d['params']}), world "
            f"{d['world']}, after {d['length_s']:g} s, fitness {d['score']}: {d['this']!r} against "
            f"{d['one_at_a_time']!r}")


def table(f: dict) -> list[str]:
    """The printed text, made from the figures."""
    cpu = f["pinned_cpu"]
    worlds = len(f["fused_chunks"])
    lines = [f"irmap bench tune: {f['model']} (class prior {f['class_prior']:g}) on {f['scans']} scans of "
             f"{f['world']} ({f['duration_s']:g} simulated s, seed {f['seed']}, {f['rows']} rows), "
             f"{f['candidates']} of the search's {f['candidates_in_search']} candidates, maps scored after "
             f"{', '.join(f'{x:g}' for x in f['lengths_s'])} s; {f['rounds']} rounds in turns; "
             f"{'pinned to CPU ' + str(cpu) if cpu is not None else 'not pinned'}, {f['cpus']} CPUs on this "
             f"machine", "",
             f"{'':<14} {'median':>9} {'CPU':>9} {'candidates':>11}  rounds",
             f"{'':<14} {'wall s':>9} {'s':>9} {'/s':>11}  wall s"]
    for name, p in f["paths"].items():
        rounds = " ".join(f"{x['wall_s']:.3f}" for x in sorted(p["runs"], key=lambda x: x["round"]))
        lines.append(f"{name:<14} {p['median_s']:>9.3f} {p['cpu_median_s']:>9.3f} {p['candidates_per_s']:>11.2f}  "
                     f"{rounds}")
    passes = ", ".join(f"{c['passes']} pass{'es' if c['passes'] > 1 else ''} of {c['chunk']}" for c in
                       f["fused_chunks"])
    lines += ["", f"one at a time / fused: {f['ratio']:.2f}x (ratio of the median wall times); fused: {passes} "
                  f"candidates per world; P(occupied) of every row took {f['predict_s']:.2f} s (once, not timed)"]
    c = f["check"]
    if c["identical"]:
        lines.append(f"check: every run gave the same {c['scores']} scores ({f['candidates']} candidates x "
                     f"{worlds} world{'s' if worlds > 1 else ''} x {len(f['lengths_s'])} lengths x all, occupied), "
                     f"bit for bit")
    else:
        lines.append(f"check: FAILED: {_failure(c['mismatch'])}")
    return lines


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--world", default=DEFAULT_WORLD,
                   help=f"world the dataset is recorded in: a name in deploy/worlds/ or a file (default "
                        f"{DEFAULT_WORLD})")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                   help=f"simulated seconds of the drive, every {STEP_S * 1e3:g} ms scan recorded (default "
                        f"{DEFAULT_DURATION_S:g})")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"simulation seed (default {DEFAULT_SEED})")
    p.add_argument("--model", default=DEFAULT_MODEL,
                   help=f"a shipped model's name or an .onnx file (default {DEFAULT_MODEL}: "
                        f"learners_onnx/models/{DEFAULT_MODEL}.onnx)")
    p.add_argument("--candidates", type=int, metavar="N",
                   help="the first N candidates of irmap tune's search (default: all of them)")
    p.add_argument("--lengths", type=float, nargs="+", metavar="S",
                   help="score the maps after these simulated seconds (default: a third, two thirds and all of "
                        "--duration)")
    p.add_argument("--rounds", type=int, default=DEFAULT_ROUNDS,
                   help=f"runs of each path, in turns (default {DEFAULT_ROUNDS}); the table shows the median")
    p.add_argument("--no-pin", dest="pin", action="store_false", help="do not pin the process to one CPU")


#: ``irmap bench tune`` (the ``irmap.benchmarks`` entry point ``tune``; framework/bench.py)
BENCHMARK = Benchmark(
    help="irmap tune's search: candidates one at a time against many fused in one pass, side by side",
    description="""\
    irmap bench tune                                   # 20 simulated s of train_square, dt_plus, every candidate
    irmap bench tune --duration 60 --lengths 20 40 60
    irmap bench tune --model nn --candidates 40 --rounds 5

irmap tune scores each candidate inverse-sensor-model parameter set by fusing the dataset's scans (equation 8)
and scoring the map (equation 10) after each of the lengths. This times two ways of doing it on the same data,
model outputs and candidates: "one at a time" (scan_logodds, then _Fusion.score_after, per candidate: what tune
did before) and "fused" (tune's loop now: the steps of scan_logodds computed once per world and gain, and the
candidates in chunks through _Fusion.score_world, one pass over the scans per chunk).

The dataset (--world, --duration, --seed, every scan) and the model's P(occupied) on every row are computed
once and not timed. Each path then runs --rounds times, in turns with the order rotating, in one process pinned
to one CPU, so that the load of a shared machine falls on both alike: median wall and CPU seconds, candidates
per second, and the ratio one at a time / fused. Every run's scores must equal the first's bit for bit (NaN
equal to NaN), else the exit status is 1. See benchmarks/README.md.""",
    add_arguments=add_arguments, run=cmd_bench_tune)
