"""Occupancy-grid arithmetic: log-odds (the paper's equations 7-9), a sparse
tiled map, the fitness score (equation 10), and map files.

Pure numpy, no bus: the grid node, the benchmarks and the tests share it.

Cell convention (framework.messages.IsmPatch): global cell (i, j) covers
x in [j*res, (j+1)*res), y in [i*res, (i+1)*res). A dense array with origin
(ox, oy) has element [r, c] = global cell (round(oy/res) + r, round(ox/res) + c):
:func:`origin_cell` is that offset, :func:`dense_cells` the cells of a mask.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator, NamedTuple, Sequence

import numpy as np
import yaml

#: Grid cell size used by the paper (2.5 cm): every grid's default resolution.
PAPER_RESOLUTION = 0.025
#: Default log-odds clamp. Equation (10) scores *probabilities*, so a clamp is
#: a floor on the per-cell error a perfectly observed cell can reach:
#: 1/(1+e^10) = 4.5e-5, whereas OctoMap's -2.0 would leave 0.12 per free
#: cell. A wide clamp is also a longer memory: a cell seen free for a hundred
#: scans needs 12 classic hits (0.85 each) to turn occupied from -10, where 8
#: turn it from -6; one bad angle held for a few scans does less harm. Measured on test_unstructured
#: (120 s, seed 1, docs/results.md): the classic model gives 0.9735 / 0.8631
#: (all / occupied) at +-6 and 0.9777 / 0.8708 at +-10, the tuned nn_plus
#: 0.9047 / 0.9523 and 0.9130 / 0.9617; +-15 adds 0.001. The clamp stays
#: finite so the map can still change its mind (a wrongly saturated cell is
#: undone by ~25 contrary hits at -0.4), and float32 keeps full precision of
#: additions at this magnitude.
DEFAULT_CLAMP = (-10.0, 10.0)
#: Cells of a tile side: 32 x 32 cells of 2.5 cm = 0.8 m, about seven robot
#: diameters, so one scan (30 cm of range) touches one to four tiles.
DEFAULT_TILE = 32
#: add_logodds() clips an array of at most this many elements whole (a tile): cheaper than
#: gathering the touched ones, and the same result, as the others are within the clamp already.
_CLIP_WHOLE = 4096
#: Probability bound for logodds(): keeps p = 0 or 1 finite (|l| <= 27.6).
_P_EPS = 1e-12


def logodds(p):
    """Equation (7): l = log(p / (1 - p)); p is clipped away from 0 and 1."""
    p = np.clip(np.asarray(p, dtype=np.float64), _P_EPS, 1.0 - _P_EPS)
    return np.log(p) - np.log1p(-p)


def cell_bounds(cells: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """``((min row, min column), (max row, max column))`` of a non-empty ``(N, 2)`` array of cells.

    Column by column: numpy reduces a two-column array along its rows about five times slower than
    each column on its own (10 us against 2 for a patch of ~640 cells), the same numbers.
    """
    r, c = cells[:, 0], cells[:, 1]
    return (int(r.min()), int(c.min())), (int(r.max()), int(c.max()))


def add_logodds(logodds: np.ndarray, index, l, clamp: tuple[float, float] = DEFAULT_CLAMP) -> None:
    """Equation (8) with l(m_i) = 0, in place: ``logodds[index] = clamp(logodds[index] + l)``.

    ``logodds`` is a float32 array (a tile, or a dense map) whose every element
    is within ``clamp`` (true of a map only ever changed by this function),
    ``index`` anything that indexes it (a tuple of row and column arrays, or
    flat indices). An element indexed several times gets every one of its
    terms (np.add.at, not fancy-index assignment, which would keep only the
    last); the clamp is applied once after all of them, so the result does not
    depend on the order of the terms. The grid (:meth:`TiledGrid.integrate`)
    and ``irmap tune``'s reference fusion (``_Fusion.score_after``) both fuse
    with it; tune's search fuses many candidates at once with the same float32
    terms and clamp (``_Fusion.score_world``, tested against the reference bit
    for bit), so what is tuned is what the grid computes.
    """
    np.add.at(logodds, index, l)
    if logodds.size <= _CLIP_WHOLE:
        np.clip(logodds, clamp[0], clamp[1], out=logodds)
    else:
        touched = logodds[index]
        np.clip(touched, clamp[0], clamp[1], out=touched)
        logodds[index] = touched


def probability(l):
    """Equation (9): p = 1 - 1 / (1 + e^l), the inverse of equation (7).

    Written as a logistic on clipped l: exp() of a large log-odds would
    overflow, and |l| = 40 is already 1 to double precision.
    """
    l = np.clip(np.asarray(l, dtype=np.float64), -40.0, 40.0)
    return 1.0 / (1.0 + np.exp(-l))


class DenseMap(NamedTuple):
    """A map as arrays; unpacks as (logodds, observed, resolution, origin)."""

    logodds: np.ndarray
    observed: np.ndarray
    resolution: float
    origin: np.ndarray


class TiledGrid:
    """A sparse log-odds map that grows in square tiles allocated on demand.

    Memory follows the area seen, not its bounding box: a robot that saw
    2 m^2 of a 100 m x 100 m world holds a few tiles. Every cell starts at
    probability 0.5, i.e. l(m_i) = 0, so equation (8)'s prior term vanishes.
    """

    def __init__(self, resolution: float, tile: int = DEFAULT_TILE, clamp: tuple[float, float] = DEFAULT_CLAMP):
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        if tile < 1:
            raise ValueError(f"tile must be >= 1, got {tile}")
        lo, hi = float(clamp[0]), float(clamp[1])
        if not lo < 0 < hi:
            raise ValueError(f"clamp must satisfy lo < 0 < hi, got {clamp}")
        self.resolution = float(resolution)
        self.tile = int(tile)
        self.clamp = (lo, hi)
        self._logodds: dict[tuple[int, int], np.ndarray] = {}
        self._observed: dict[tuple[int, int], np.ndarray] = {}

    # -- bookkeeping ------------------------------------------------------

    @property
    def n_tiles(self) -> int:
        return len(self._logodds)

    @property
    def n_observed(self) -> int:
        return int(sum(int(o.sum()) for o in self._observed.values()))

    def tiles(self) -> list[tuple[int, int]]:
        """Allocated tile indices (tile row along y, tile column along x), sorted."""
        return sorted(self._logodds)

    def tile_bounds(self) -> tuple[int, int, int, int] | None:
        """Cell bounds (i0, j0, i1, j1), end-exclusive, of the allocated tiles; None if empty."""
        if not self._logodds:
            return None
        t = np.array(list(self._logodds), dtype=np.int64)
        (ti0, tj0), (ti1, tj1) = t.min(axis=0), t.max(axis=0) + 1
        s = self.tile
        return int(ti0 * s), int(tj0 * s), int(ti1 * s), int(tj1 * s)

    def _groups(self, cells: np.ndarray) -> Iterator[tuple[tuple[int, int], np.ndarray, np.ndarray, np.ndarray]]:
        """Yield (tile key, indices into cells, local rows, local cols) per touched tile."""
        s = self.tile
        # floor division, so negative indices land in negative tiles
        t = np.floor_divide(cells, s)
        local = cells - t * s
        lo, hi = cell_bounds(t)
        if lo == hi:  # one tile: every row, in order
            yield lo, np.arange(len(cells)), local[:, 0], local[:, 1]
            return
        # by tile row, then tile column, each tile's rows in their order (a stable sort of one key:
        # the groups and their order that np.lexsort((t[:, 1], t[:, 0])) gives)
        key = (t[:, 0] - lo[0]) * (hi[1] - lo[1] + 1) + (t[:, 1] - lo[1])
        order = np.argsort(key, kind="stable")
        ks = key[order]
        starts = np.flatnonzero(np.concatenate(([True], ks[1:] != ks[:-1])))
        ends = np.append(starts[1:], len(order))
        for a, b in zip(starts, ends):
            idx = order[a:b]
            i = idx[0]
            yield (int(t[i, 0]), int(t[i, 1])), idx, local[idx, 0], local[idx, 1]

    @staticmethod
    def _check(cells, l=None):
        cells = np.asarray(cells)
        if cells.ndim != 2 or cells.shape[1] != 2 or (cells.size and cells.dtype.kind not in "iu"):
            raise ValueError(f"cells must be an integer array of shape (N, 2), got {cells.dtype} {cells.shape}")
        cells = cells.astype(np.int64, copy=False)
        if l is None:
            return cells
        l = np.asarray(l, dtype=np.float32)
        if l.shape != (cells.shape[0],):
            raise ValueError(f"logodds shape {l.shape} does not match {cells.shape[0]} cells")
        return cells, l

    # -- equation (8) -----------------------------------------------------

    def integrate(self, cells, l) -> None:
        """Equation (8) with l(m_i) = 0, tile by tile (:func:`add_logodds`): l_new = clamp(l_old + l) per cell.

        A cell listed several times in one patch gets every one of its terms,
        and the clamp is applied once after the whole patch, so the result
        does not depend on the order of rows within a patch.
        """
        cells, l = self._check(cells, l)
        if not len(cells):
            return
        if not np.all(np.isfinite(l)):
            raise ValueError("logodds must be finite")
        s = self.tile
        for key, idx, r, c in self._groups(cells):
            tile = self._logodds.get(key)
            if tile is None:
                tile = self._logodds[key] = np.zeros((s, s), np.float32)
                self._observed[key] = np.zeros((s, s), bool)
            add_logodds(tile, (r, c), l[idx], self.clamp)
            self._observed[key][r, c] = True

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The tiles as three arrays (keys int64[N, 2], logodds float32[N, T, T], observed bool[N, T, T]): a checkpoint."""
        keys = self.tiles()
        s = self.tile
        return {
            "keys": np.asarray(keys, dtype=np.int64).reshape(-1, 2),
            "logodds": np.stack([self._logodds[k] for k in keys]) if keys else np.zeros((0, s, s), np.float32),
            "observed": np.stack([self._observed[k] for k in keys]) if keys else np.zeros((0, s, s), bool),
        }

    def load_arrays(self, keys: np.ndarray, logodds: np.ndarray, observed: np.ndarray) -> None:
        """Replace the tiles with those of :meth:`to_arrays` (bit for bit)."""
        s = self.tile
        if logodds.shape != (len(keys), s, s) or observed.shape != (len(keys), s, s):
            raise ValueError(f"tiles of shape {logodds.shape} / {observed.shape} for {len(keys)} keys of {s} x {s}")
        self._logodds = {(int(a), int(b)): logodds[n].astype(np.float32, copy=True) for n, (a, b) in enumerate(keys)}
        self._observed = {(int(a), int(b)): observed[n].astype(bool, copy=True) for n, (a, b) in enumerate(keys)}

    def values(self, cells) -> np.ndarray:
        """Log-odds of each cell; 0 (p = 0.5) where never observed."""
        cells = self._check(cells)
        out = np.zeros(len(cells), np.float32)
        if len(cells):
            for key, idx, r, c in self._groups(cells):
                tile = self._logodds.get(key)
                if tile is not None:
                    out[idx] = tile[r, c]
        return out

    def dense(self) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        """(logodds float32[H, W], observed bool[H, W], origin (ox, oy)) over the allocated tiles."""
        bounds = self.tile_bounds()
        if bounds is None:
            return np.zeros((0, 0), np.float32), np.zeros((0, 0), bool), (0.0, 0.0)
        i0, j0, i1, j1 = bounds
        lo = np.zeros((i1 - i0, j1 - j0), np.float32)
        ob = np.zeros((i1 - i0, j1 - j0), bool)
        s = self.tile
        for (ti, tj), tile in self._logodds.items():
            r, c = ti * s - i0, tj * s - j0
            lo[r : r + s, c : c + s] = tile
            ob[r : r + s, c : c + s] = self._observed[(ti, tj)]
        return lo, ob, (j0 * self.resolution, i0 * self.resolution)


def fuse(grids: Sequence[TiledGrid]) -> TiledGrid:
    """Several robots' maps of one learner as one: per cell, l = clamp(sum of the robots' l), in the given order.

    Each robot's map is equation (8) over its own scans; their evidence is
    independent, so it adds in log-odds (the paper's equation 9 over all the
    scans). Summing whole maps in a fixed order, rather than interleaving the
    robots' patches as they arrive, makes the fused map independent of arrival
    order: the same seed gives the same map bit for bit. One grid is returned as is.
    """
    if len(grids) == 1:
        return grids[0]
    first = grids[0]
    out = TiledGrid(first.resolution, first.tile, first.clamp)
    lo, hi = first.clamp
    for g in grids:
        if (g.resolution, g.tile) != (first.resolution, first.tile):
            raise ValueError("fuse: grids of different resolutions or tiles")
        for key, tile in g._logodds.items():
            acc = out._logodds.get(key)
            if acc is None:
                out._logodds[key] = tile.copy()
                out._observed[key] = g._observed[key].copy()
            else:
                acc += tile
                out._observed[key] |= g._observed[key]
    for tile in out._logodds.values():
        np.clip(tile, lo, hi, out=tile)
    return out


# -- equation (10) ---------------------------------------------------------


def fitness(prob, truth) -> float:
    """Equation (10): 1 - sum |M(c) - M_truth(c)| / N_cells; nan when N_cells = 0."""
    prob = np.asarray(prob, dtype=np.float64).ravel()
    truth = np.asarray(truth, dtype=bool).ravel()
    if prob.shape != truth.shape:
        raise ValueError(f"prob has {prob.size} cells but truth has {truth.size}")
    if not prob.size:
        return float("nan")
    return float(1.0 - np.abs(prob - truth).sum() / prob.size)


def origin_cell(origin, resolution: float) -> tuple[int, int]:
    """The global cell (i, j) of element [0, 0] of a dense array whose outer corner is ``origin`` (x, y).

    The origin is a multiple of the resolution (:meth:`TiledGrid.dense` and the
    ground truth write it so); rounding absorbs the float error of the division.
    """
    return int(round(origin[1] / resolution)), int(round(origin[0] / resolution))


def on_lattice(logodds, observed, origin, resolution: float, i0: int, j0: int, shape) -> tuple[np.ndarray, np.ndarray]:
    """A dense map's cells copied into an array of ``shape`` whose element [0, 0] is global cell (i0, j0): its
    log-odds (float64, 0 elsewhere) and observed flags (False elsewhere); cells outside ``shape`` are left out."""
    h, w = shape
    l = np.zeros((h, w), np.float64)
    o = np.zeros((h, w), bool)
    mi, mj = origin_cell(origin, resolution)
    di, dj = mi - i0, mj - j0
    mh, mw = np.shape(observed)
    r0, r1 = max(0, di), min(h, di + mh)
    c0, c1 = max(0, dj), min(w, dj + mw)
    if r0 < r1 and c0 < c1:
        l[r0:r1, c0:c1] = logodds[r0 - di:r1 - di, c0 - dj:c1 - dj]
        o[r0:r1, c0:c1] = observed[r0 - di:r1 - di, c0 - dj:c1 - dj]
    return l, o


def dense_cells(mask: np.ndarray, origin, resolution: float) -> np.ndarray:
    """Global (i, j) cells, int64[N, 2], of the True elements of a dense array, in row-major order."""
    r, c = np.nonzero(mask)
    i0, j0 = origin_cell(origin, resolution)
    return np.stack([r + i0, c + j0], axis=1).astype(np.int64)


def map_fitness(
    logodds: np.ndarray,
    observed: np.ndarray,
    origin,
    resolution: float,
    truth_lookup: Callable[[np.ndarray], np.ndarray],
    truth_inside: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict[str, float]:
    """The paper's two scores (Table 2): over all observed cells, and over the
    observed cells that are truly occupied. truth_lookup maps int[N, 2] global
    cells to bool[N] occupancy; truth_inside, when given, keeps only the cells
    of the world (the arena and its walls): beyond the walls is not free space."""
    observed = np.asarray(observed, dtype=bool)
    cells = dense_cells(observed, origin, resolution)
    prob = probability(np.asarray(logodds)[observed])
    if truth_inside is not None:
        keep = np.asarray(truth_inside(cells), dtype=bool).reshape(-1)
        cells, prob = cells[keep], prob[keep]
    truth = np.asarray(truth_lookup(cells), dtype=bool).reshape(-1)
    return {
        "fitness_all": fitness(prob, truth),
        "fitness_occupied": fitness(prob[truth], truth[truth]),
        "cells_scored": int(len(cells)),
        "occupied_scored": int(truth.sum()),
    }


# -- files -----------------------------------------------------------------


def save_npz(path, logodds, observed, resolution: float, origin) -> None:
    np.savez_compressed(
        path,
        logodds=np.asarray(logodds, dtype=np.float32),
        observed=np.asarray(observed, dtype=bool),
        resolution=np.float64(resolution),
        origin=np.asarray(origin, dtype=np.float64).reshape(2),
    )


def load_npz(path) -> DenseMap:
    with np.load(path, allow_pickle=False) as z:
        return DenseMap(z["logodds"], z["observed"], float(z["resolution"]), z["origin"])


#: Our classification of a cell for the trinary image (the brief's thresholds).
OCCUPIED_P = 0.65
FREE_P = 0.25
#: Trinary pixel values, as ROS map_saver writes them.
PIXEL_OCCUPIED, PIXEL_FREE, PIXEL_UNKNOWN = 0, 254, 205
#: Thresholds written to the YAML: they tell map_server how to read *pixels*,
#: not our probabilities. The unknown pixel 205 reads as (255-205)/255 = 0.196,
#: so free_thresh must not exceed 0.196 or every unknown cell loads as free
#: (ROS 1 map_saver writes 0.196; nav2 fixed the same bug, navigation2#5278).
YAML_OCCUPIED_THRESH = 0.65
YAML_FREE_THRESH = 0.196


def save_ros_map(stem, logodds, observed, resolution: float, origin) -> tuple[Path, Path]:
    """Write stem.pgm (binary P5) and stem.yaml for ROS map_server, trinary mode.

    The image's top row is the highest y: array row 0 is the lowest y, so rows
    are flipped. Returns the two paths.
    """
    logodds = np.asarray(logodds)
    observed = np.asarray(observed, dtype=bool)
    if logodds.shape != observed.shape or logodds.ndim != 2:
        raise ValueError(f"logodds {logodds.shape} and observed {observed.shape} must be the same 2-D shape")
    if not logodds.size:
        raise ValueError("cannot save an empty map as an image")
    p = probability(logodds)
    img = np.full(logodds.shape, PIXEL_UNKNOWN, np.uint8)
    img[observed & (p < FREE_P)] = PIXEL_FREE
    img[observed & (p > OCCUPIED_P)] = PIXEL_OCCUPIED
    img = np.ascontiguousarray(img[::-1])
    stem = Path(stem)
    pgm, yml = stem.with_name(stem.name + ".pgm"), stem.with_name(stem.name + ".yaml")
    h, w = img.shape
    pgm.write_bytes(b"P5\n%d %d\n255\n" % (w, h) + img.tobytes())
    meta = {
        "image": pgm.name,
        "resolution": float(resolution),
        "origin": [float(origin[0]), float(origin[1]), 0.0],
        "negate": 0,
        "occupied_thresh": YAML_OCCUPIED_THRESH,
        "free_thresh": YAML_FREE_THRESH,
        "mode": "trinary",
    }
    yml.write_text(yaml.safe_dump(meta, sort_keys=False))
    return pgm, yml
