"""``irmap tune``: fit a learned model's inverse-sensor-model parameters on training arenas, into its metadata.

    irmap dataset --world deploy/worlds/train_square.yaml --duration 120 --every 1 --seed 0 --out tune.npz
    irmap tune --model learners_onnx/models/nn.onnx --data tune.npz

A classifier's P(occupied) becomes one scan's log-odds through
:func:`learners_onnx.ism.scan_logodds`: Thrun's prior correction, a gain for
correlated scans, a per-scan clamp, and a dead zone ``(free_below,
occupied_above)`` where the model is unsure. The best values depend on how
the model is calibrated, so this command drives them from data: it runs the
model on every scan of the dataset (recorded with ``--every 1``: the gain
weighs scans 16 ms apart, so the scan rate must be the served one), fuses
each candidate exactly as the grid does (equation 8, clamped after every
scan), scores each world's map with equation (10), and keeps the candidate
with the best mean of "fitness all" plus "fitness occupied" over the worlds
(ties: the first in the search order). The winner goes into the model's
``irmap.ism`` metadata with where it was tuned; the node then serves the model
with it (``plugins/onnx_learner.py``: ``dead_zone``, ``gain`` and
``max_abs_logodds`` default to ``"model"``). ``--lengths 60 120 300`` scores
the maps after those simulated seconds of each drive instead (the first part
of each, as a shorter drive makes it) and maximises the mean over them.

Tune on training arenas only, never on the arena you report: the fitness is
what the search maximises. ``make models`` tunes each shipped model on the
arenas it was trained in.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
from pathlib import Path

import numpy as np

from irmap.framework.errors import IrmapError
from irmap.learners_onnx.dataset import Dataset, run_standalone
from irmap.learners_onnx.ism import DEFAULT_MAX_ABS_LOGODDS, IsmParams, finite_p, gained_logodds, kept, prior_corrected
from irmap.framework.mapping.occupancy import DEFAULT_CLAMP, add_logodds, fitness, probability
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import STEP_S

#: The search: free_below as a multiple of the model's class prior, occupied_above, gain.
FREE_BELOW_X_PRIOR = (0.0, 0.25, 0.5, 0.75, 1.0)
OCCUPIED_ABOVE = (0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7, 0.8)
GAINS = (0.05, 0.1, 0.15, 0.3)
_BATCH = 1 << 18
#: What the search maximises (tune's docstring): the sum, or the sum among the candidates whose "all" rises.
OBJECTIVES = ("sum", "rising")
#: Memory for the log-odds (4 bytes) and masks (1) of the candidates fused in one pass (_Fusion.score_world).
_CHUNK_BYTES = 1 << 31


class TuneError(IrmapError):
    """The model or the data cannot be tuned as asked."""


class _Fusion:
    """Equation (8) over a dataset, per world, as the grid computes it (clamped after each scan), but dense.

    The dataset's rows are (scan, cell) pairs with the cell's true label, in
    scan order, world after world; each world's cells are numbered once, and
    one scan's update is equation (8) on those numbers, its score the grid's
    :func:`~framework.mapping.occupancy.fitness` (equation 10).
    :meth:`score_after` fuses one candidate with the grid's own
    :func:`~framework.mapping.occupancy.add_logodds`; :meth:`score_world`, what
    ``tune()`` uses, fuses many candidates in one pass over a world's scans,
    with the same float32 terms and the clamp after each scan, so the same maps
    bit for bit (the tests check the one against the other, and
    ``irmap bench tune`` times them).
    """

    def __init__(self, ds: Dataset, clamp: tuple[float, float] = DEFAULT_CLAMP):
        self.clamp = clamp
        self.ds = ds
        row_world = ds.world[ds.scan_index]
        if np.any(np.diff(ds.scan_index) < 0) or np.any(np.diff(row_world) < 0):
            raise TuneError("the dataset's rows are not in scan order: record it again with `irmap dataset`")
        self.worlds = []
        for k in range(len(ds.meta.get("worlds", [])) or 1):
            r0, r1 = np.searchsorted(row_world, [k, k + 1])
            if r0 == r1:
                continue
            cells, scans = ds.cells[r0:r1], ds.scan_index[r0:r1]
            key = cells[:, 0].astype(np.int64) << 32 | (cells[:, 1].astype(np.int64) & 0xFFFFFFFF)
            uniq, flat = np.unique(key, return_inverse=True)
            truth = np.zeros(len(uniq), bool)
            truth[flat] = ds.labels[r0:r1].astype(bool)
            # a scan's terms are added by fancy index (score_world), so a scan must list each cell once
            order = np.lexsort((flat, scans))
            twice = (np.diff(flat[order]) == 0) & (np.diff(scans[order]) == 0)
            if twice.any():
                raise TuneError(f"scan {scans[order][np.flatnonzero(twice)[0]]} lists a cell twice: "
                                "record the data again with `irmap dataset`")
            bounds = np.flatnonzero(np.r_[True, scans[1:] != scans[:-1], True])
            # each scan counted from the world's first: scan n was recorded after n + 1 control steps
            first = int(np.flatnonzero(ds.world == k)[0])
            ordinals = scans[bounds[:-1]].astype(np.int64) - first
            self.worlds.append((int(r0), int(r1), flat, truth, bounds, ordinals))

    def score(self, l: np.ndarray, keep: np.ndarray) -> list[tuple[float, float]]:
        """(fitness all, fitness occupied) per world for per-row log-odds ``l`` (only ``keep`` rows sent)."""
        return [per[-1] for per in self.score_after(l, keep, [math.inf])]

    def score_after(self, l: np.ndarray, keep: np.ndarray, lengths_s) -> list[list[tuple[float, float]]]:
        """Per world, per length in ``lengths_s`` (ascending): the scores of the map after that many simulated seconds
        (the scans of the world's first ``round(S / STEP_S)`` control steps; the dataset must be ``--every 1``)."""
        limits = _limits(lengths_s)
        out = []
        for r0, _, flat, truth, bounds, ordinals in self.worlds:
            acc = np.zeros(len(truth), np.float32)
            seen = np.zeros(len(truth), bool)
            per, at = [], 0
            for a, b, n in zip(bounds[:-1] + r0, bounds[1:] + r0, ordinals):
                while at < len(limits) and n >= limits[at]:
                    per.append(self._scores(acc, seen, truth))
                    at += 1
                k = keep[a:b]
                idx = flat[a - r0:b - r0][k]
                if len(idx):
                    add_logodds(acc, idx, l[a:b][k], self.clamp)
                    seen[idx] = True
            per += [self._scores(acc, seen, truth)] * (len(limits) - at)
            out.append(per)
        return out

    def score_world(self, w: int, l: np.ndarray, keep: np.ndarray, lengths_s) -> list[list[tuple[float, float]]]:
        """World ``w``'s scores (as :meth:`score_after`'s) for C candidates at once, in one pass over its scans:
        ``l`` (float32) and ``keep`` are [rows of the world, C], ``l`` 0 where ``keep`` is False (as
        :func:`~learners_onnx.ism.scan_logodds` gives it); per candidate, per length. The same maps as C passes of
        :meth:`score_after`, bit for bit: a row left out adds 0.0 to its cell, which changes no float32 value and
        no clamp, and does not mark the cell observed."""
        if l.dtype != np.float32:
            raise TypeError(f"score_world adds float32 terms, as the grid does; got {l.dtype}")
        _, _, flat, truth, bounds, ordinals = self.worlds[w]
        limits = _limits(lengths_s)
        n_cand = l.shape[1]
        lo, hi = np.float32(self.clamp[0]), np.float32(self.clamp[1])
        acc = np.zeros((len(truth), n_cand), np.float32)  # a cell's candidates side by side: one gather per scan
        seen = np.zeros((len(truth), n_cand), bool)
        per = [[] for _ in range(n_cand)]
        at = 0
        for a, b, n in zip(bounds[:-1], bounds[1:], ordinals):
            while at < len(limits) and n >= limits[at]:
                for c in range(n_cand):
                    per[c].append(self._scores(acc[:, c], seen[:, c], truth))
                at += 1
            idx = flat[a:b]
            acc[idx] = np.clip(acc[idx] + l[a:b], lo, hi)
            seen[idx] |= keep[a:b]
        for c in range(n_cand):
            per[c] += [self._scores(acc[:, c], seen[:, c], truth)] * (len(limits) - at)
        return per

    @staticmethod
    def _scores(acc: np.ndarray, seen: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
        p, t = probability(acc[seen]), truth[seen]
        return fitness(p, t), fitness(p[t], t[t])


def model_outputs(model, ds: Dataset, resolution: float) -> np.ndarray:
    """The model's P(occupied), float32[N], on every row of ``ds``, in batches of :data:`_BATCH` rows."""
    p = np.empty(len(ds.cells), np.float32)
    for a in range(0, len(ds.cells), _BATCH):
        scans = ds.scan_index[a:a + _BATCH]
        s0, s1 = int(scans.min()), int(scans.max()) + 1  # only this batch's scans: their frames are computed per call
        x = model.feature_set.compute_many(ds.ir[s0:s1], ds.pose[s0:s1], scans - s0, ds.cells[a:a + _BATCH],
                                           resolution, model.feature_params)
        p[a:a + _BATCH] = model.predict(x)
    return p


def chunk_size(n_cands: int, rows: int) -> int:
    """How many candidates :func:`fused_scores` fuses in one pass over a world of ``rows`` rows."""
    return max(1, min(n_cands, _CHUNK_BYTES // (5 * rows)))


def fused_scores(fusion: _Fusion, p: np.ndarray, prior: float | None, cands: list[IsmParams], lengths_s,
                 done=lambda n: None) -> list[list[list[tuple[float, float]]]]:
    """Every candidate's scores, [candidate][world][length], from P(occupied) ``p`` of every row: what
    :func:`scan_logodds` and :meth:`_Fusion.score_after` give per candidate, computed as ``tune()`` does, each step
    of scan_logodds once per world (the gain's once per gain) and the candidates fused in chunks of as many as
    fit in about :data:`_CHUNK_BYTES` (``irmap bench tune`` times the two ways). ``done(n)``: n more maps scored."""
    per_world = [[] for _ in cands]
    for w, (r0, r1, *_) in enumerate(fusion.worlds):
        chunk = chunk_size(len(cands), r1 - r0)
        pw, bad = finite_p(p[r0:r1])
        corrected, gained = prior_corrected(pw, prior), {}
        for i in range(0, len(cands), chunk):
            part = cands[i:i + chunk]
            # one candidate's row written at a time, contiguous; score_world reads the [rows, C] view of them
            l = np.empty((len(part), r1 - r0), np.float32)
            keep = np.empty((len(part), r1 - r0), bool)
            for j, c in enumerate(part):
                g = (c.gain, c.max_abs_logodds)
                if g not in gained:
                    gained[g] = gained_logodds(corrected, c)
                keep[j] = kept(pw, bad, c)
                l[j] = np.where(keep[j], gained[g], np.float32(0.0))  # scan_logodds' 0 outside the kept
            for j, per in enumerate(fusion.score_world(w, l.T, keep.T, lengths_s)):
                per_world[i + j].append(per)
            done(len(part))
    return per_world


def _limits(lengths_s) -> list[float]:
    """Each length in control steps (inf: the end of the drives)."""
    return [math.inf if not math.isfinite(s) else int(round(s / STEP_S)) for s in lengths_s]


def _finite_mean(values: list[float]) -> float:
    """Mean over the worlds where the score is defined; nan when it is nowhere (no cell of that kind seen)."""
    v = [x for x in values if np.isfinite(x)]
    return float(np.mean(v)) if v else float("nan")


def candidates(prior: float, gains=GAINS) -> list[IsmParams]:
    """No dead zone at the default gain first (what an untuned model is served with), then the search over the
    dead zones and ``gains``."""
    out = [IsmParams()]
    for x in FREE_BELOW_X_PRIOR:
        for hi in OCCUPIED_ABOVE:
            lo = x * prior
            if hi <= lo:
                continue
            for g in gains:
                out.append(IsmParams(gain=g, max_abs_logodds=DEFAULT_MAX_ABS_LOGODDS, free_below=round(lo, 6),
                                     occupied_above=hi))
    return out


def tune(model_path: Path, ds: Dataset, *, progress: bool = False, lengths_s: list[float] | None = None,
         objective: str = "sum", gains=GAINS) -> tuple[IsmParams, list[dict]]:
    """The best candidate for the model on the dataset, and every candidate's scores (best first).

    ``lengths_s``: score the map after each of these simulated seconds of every drive, and maximise the mean over
    the lengths (each row's ``by_length``: ``[(S, fitness all, fitness occupied), ...]``; its ``fitness_all`` and
    ``fitness_occupied`` are then the means over the lengths). None: the map at the end of the drives only.
    Each row's ``per_world`` holds the scores per world and length. ``objective`` (:data:`OBJECTIVES`): "sum"
    maximises that mean of "all" + "occupied"; "rising" maximises it among the candidates whose "all" (the mean
    over the worlds) does not fall from one length to the next (``rising`` in each row), and needs two lengths.
    ``gains``: the gains searched (:data:`GAINS` by default).
    """
    from tqdm import tqdm

    from irmap.learners_onnx.contract import load_model

    if objective not in OBJECTIVES:
        raise TuneError(f"objective {objective!r}: give one of {', '.join(OBJECTIVES)}")
    if objective == "rising" and (lengths_s is None or len(set(lengths_s)) < 2):
        raise TuneError("the objective 'rising' compares the maps after several lengths: give two or more "
                        "--lengths, e.g. --lengths 60 120 300")
    if lengths_s is not None:
        lengths_s = sorted(set(float(x) for x in lengths_s))
        if int(ds.meta.get("every", 1)) != 1:
            raise TuneError("lengths count control steps: record the tuning data with `irmap dataset ... --every 1`")
        if not lengths_s or int(round(lengths_s[0] / STEP_S)) < 1:
            raise TuneError(f"lengths {lengths_s}: give at least one, each at least one control step ({STEP_S:g} s)")
    res = float(ds.meta.get("resolution", PAPER_RESOLUTION))
    m = load_model(model_path, resolution=res)
    fusion = _Fusion(ds)  # refuses data out of scan order before the long part, the model on every row
    p = model_outputs(m, ds, res)
    cands = candidates(m.class_prior, gains)
    at = lengths_s or [math.inf]  # none: the map at the end of the drives only
    with tqdm(total=len(cands) * len(fusion.worlds), desc=f"tune {model_path.name}", unit="map",
              disable=not progress) as bar:
        per_world = fused_scores(fusion, p, m.class_prior, cands, at, bar.update)
    rows = []
    for c, pw in zip(cands, per_world):
        by_length = [(s, *(_finite_mean([w[j][k] for w in pw]) for k in (0, 1))) for j, s in enumerate(at)]
        fa, fo = (float(np.mean([b[k] for b in by_length])) for k in (1, 2))
        score = fa + fo if np.isfinite(fa + fo) else -np.inf
        alls = [b[1] for b in by_length]
        rising = (bool(np.all(np.isfinite(alls))) and np.isfinite(score)
                  and all(b >= a for a, b in zip(alls, alls[1:])))
        rows.append({"params": c, "score": score, "fitness_all": fa, "fitness_occupied": fo, "per_world": pw,
                     "rising": rising, **({"by_length": by_length} if lengths_s else {})})
    # best first; "rising": the candidates that rise before the others; ties keep the search order
    order = sorted(range(len(rows)),
                   key=lambda i: (objective == "rising" and not rows[i]["rising"], -rows[i]["score"], i))
    rows = [rows[i] for i in order]
    if not np.isfinite(rows[0]["score"]):
        raise TuneError("no candidate has a score: no world's map had both free and occupied cells"
                        + (f" after {lengths_s[0]:g} s (give longer --lengths)" if lengths_s else
                           " (record longer drives with `irmap dataset --duration`)"))
    if objective == "rising" and not rows[0]["rising"]:
        raise TuneError(f"every candidate's mean fitness all falls somewhere from one of the lengths "
                        f"{', '.join(f'{x:g}' for x in lengths_s)} s to the next on this data: tune with "
                        "--objective sum, or on more worlds")
    return rows[0]["params"], rows


def with_ism(data: bytes, ism: dict) -> bytes:
    """The model's bytes with ``irmap.ism`` set (every other prop kept)."""
    import onnx

    from irmap.learners_onnx.contract import ISM_KEY

    model = onnx.load_from_string(data)
    props = {p.key: p.value for p in model.metadata_props}
    props[ISM_KEY] = json.dumps(ism, sort_keys=True)
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, props)
    return model.SerializeToString()


def cmd_tune(args: argparse.Namespace) -> int:
    if not args.data.is_file():
        raise TuneError(f"dataset {args.data} does not exist (record one with `irmap dataset ... --every 1`)")
    if not args.model.is_file():
        raise TuneError(f"model {args.model} does not exist (train one with `irmap train`)")
    gains = tuple(sorted(set(args.gains))) if args.gains else GAINS
    for g in gains:  # the range is IsmParams' own
        try:
            IsmParams(gain=g)
        except ValueError as exc:
            raise TuneError(f"--gains {g:g}: {exc}; a gain weighs one scan's log-odds, e.g. --gains 0.0125 0.025 "
                            "0.05") from None
    raw = args.data.read_bytes()
    ds = Dataset.load(args.data)
    if int(ds.meta.get("every", 1)) != 1:
        raise TuneError(f"{args.data} records every {ds.meta['every']}th scan: the gain weighs scans 16 ms apart, "
                        f"so record the tuning data with `irmap dataset ... --every 1`")
    lengths = sorted(set(args.lengths)) if args.lengths else None
    duration = float(ds.meta.get("duration_s", math.inf))
    if lengths and not (lengths[0] > 0 and lengths[-1] <= duration):
        raise TuneError(f"--lengths {' '.join(f'{x:g}' for x in args.lengths)}: give lengths in (0, {duration:g}] s, "
                        f"the drives of {args.data} (or record longer ones with `irmap dataset --duration`)")
    from irmap.framework.progress import enabled

    best, rows = tune(args.model, ds, progress=enabled(args.quiet), lengths_s=lengths, objective=args.objective,
                      gains=gains)
    top = rows[0]
    worlds = ",".join(w["name"] for w in ds.meta.get("worlds", []))
    objective = "mean over worlds of fitness_all + fitness_occupied"
    if lengths:
        objective = f"mean over the maps after {', '.join(f'{x:g}' for x in lengths)} s and the worlds of " \
                    "fitness_all + fitness_occupied"
    if args.objective == "rising":
        objective += ", among the candidates whose mean fitness_all does not fall from one length to the next"
    if gains != GAINS:
        objective += f"; gains searched {', '.join(f'{g:g}' for g in gains)}"
    if "controller" in ds.meta:  # irmap dataset --controller: not the wanderer's drives
        objective += f"; drives of the {ds.meta['controller']} controller"
    ism = {**best.as_dict(), "tuned_on": worlds, "dataset_sha256": hashlib.sha256(raw).hexdigest(),
           "objective": objective,
           "fitness_all": round(top["fitness_all"], 6), "fitness_occupied": round(top["fitness_occupied"], 6)}
    out = args.out or args.model
    out.write_bytes(with_ism(args.model.read_bytes(), ism))
    untuned = next(r for r in rows if r["params"] == IsmParams())
    rises = sum(r["rising"] for r in rows) if args.objective == "rising" else None
    zone = "no dead zone" if best.free_below is None else f"dead zone ({best.free_below:g}, {best.occupied_above:g})"
    print(f"{out}: tuned on {worlds} ({ds.n_scans} scans): gain {best.gain:g}, {zone}; "
          f"fitness all {top['fitness_all']:.4f}, occupied "
          f"{top['fitness_occupied']:.4f} (untuned: {untuned['fitness_all']:.4f}, {untuned['fitness_occupied']:.4f})"
          + (f"; 'all' does not fall with the length for {rises} of {len(rows)} candidates" if rises is not None else ""))
    if args.show:
        per = "".join(f" {f'all {x:g} s':>10}" for x in lengths or [])
        print(f"{'gain':>6} {'free_below':>10} {'occ_above':>9} {'all':>7} {'occupied':>8}{per}")
        for r in rows[:args.show]:
            c = r["params"]
            zone = ("-", "-") if c.free_below is None else (f"{c.free_below:.4f}", f"{c.occupied_above:g}")
            per = "".join(f" {fa:>10.4f}" for _, fa, _ in r.get("by_length", []))
            print(f"{c.gain:>6g} {zone[0]:>10} {zone[1]:>9} {r['fitness_all']:>7.4f} {r['fitness_occupied']:>8.4f}{per}")
    return 0


TUNE_DESCRIPTION = """\
Fit a learned model's inverse-sensor-model parameters on training arenas and
store them in the model file's irmap.ism metadata; the onnx_learner node then
serves the model with them. A classifier's P(occupied) becomes one scan's
log-odds with Thrun's prior correction, a gain for correlated scans, a
per-scan clamp and a dead zone (free_below, occupied_above) where the model
is unsure. This command runs the model on every scan of the dataset, fuses
each candidate gain and dead zone exactly as the grid does (equation 8,
clamped after every scan), scores each world's map with equation (10), and
keeps the candidate with the best mean of "fitness all" plus "fitness
occupied" over the worlds (ties: the first in the search order). With
--lengths, the maps after each of those simulated seconds are scored and the
mean over the lengths is maximised (and --show prints "all" at each);
--objective rising keeps the best of the candidates whose "all" (the mean
over the worlds) does not fall from one length to the next, so that a longer
drive does not make the map worse where the model is tuned."""

TUNE_EPILOG = """\
Record the data with --every 1: the gain weighs scans one control step
apart, so the scan rate must be the one served. Tune on training arenas only, never on the
arena you report: the fitness is what the search maximises. make models
tunes each shipped model on the arenas it was trained in.

example:
  irmap dataset --world deploy/worlds/train_square.yaml --duration 120 --every 1 --seed 0 --out tune.npz
  irmap tune --model learners_onnx/models/nn.onnx --data tune.npz --show 5

A progress bar is drawn on a terminal only.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="fit a model's inverse-sensor-model parameters on training arenas",
                       description=TUNE_DESCRIPTION, epilog=TUNE_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, required=True, help="the .onnx file to tune")
    p.add_argument("--data", type=Path, required=True, help="npz from `irmap dataset ... --every 1` (training arenas)")
    p.add_argument("--out", type=Path, help="where to write the tuned model (default: over --model)")
    p.add_argument("--show", type=int, default=0, metavar="N", help="print the N best candidates")
    p.add_argument("--lengths", type=float, nargs="+", metavar="S",
                   help="score the map after each of these simulated seconds of every drive and maximise the mean "
                        "over them (default: the map at the end of the drives only)")
    p.add_argument("--objective", choices=OBJECTIVES, default="sum",
                   help="sum: the best mean of fitness all + occupied (default); rising: the best of the candidates "
                        "whose fitness all does not fall from one of --lengths to the next")
    p.add_argument("--gains", type=float, nargs="+", metavar="G",
                   help=f"the gains to search (default {' '.join(f'{g:g}' for g in GAINS)}); a smaller one weighs "
                        "each scan less, so that fewer cells sit at the grid's clamp and a map weighs more of "
                        "the passes over a cell (make models searches nb_plus's from 0.00625)")
    p.set_defaults(func=cmd_tune)  # --quiet: every command has it (irmap.framework.progress.add_quiet)


if __name__ == "__main__":
    raise SystemExit(run_standalone(register, None))
