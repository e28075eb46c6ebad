"""The paper's Figure 9(a) baseline, "no learner": a hand-written inverse
sensor model that turns one IR scan into log-odds for the cells in range.

Each beam's raw value becomes a range in one of two ways:

- by default, inverted through the robot's lookup table's mean curve (its
  description, framework/mapping/robot.py; ../shared/khepera3.md for the
  Khepera III), with the table's relative noise deciding which ranges are
  informative;
- with a range model (``range_model.json`` of ``irmap calibrate``, see
  docs/calibration.md), as the paper's section III-B does: the range is mu(v),
  the mean distance given the value, from the fitted polynomial (v clamped to
  the polynomial's domain, the range clipped to [0, 0.30] m), and a reading is
  informative where sigma(v), the spread of the distance given the value, is
  below ``max_sigma``.

An informative range marks the cell at the range occupied and the cells
before it free; an uninformative one marks free only the stretch of beam where
a (white) obstacle would surely have been seen. The output is the
l(m_i | z_t, x_t) term of equation (8), in the paper's log-odds of equation
(7). Pure numpy.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.range_model import CLEAR_SIGMAS, RangeModel, content_hash, load_range_model
from irmap.framework.mapping.robot import RobotDescription, shipped_robot

#: Relative noise above which a table row no longer tells distance: up to
#: 0.1035 m the Khepera III's table noise stays within 0.27, the next row (0.153 m)
#: has 0.52, where one sigma spans 0.12 to 0.25 m of inverted range.
_MAX_REL_NOISE = 0.3
#: Sigmas an obstacle's reading may fall below its mean before we would miss it.
_CLEAR_SIGMAS = CLEAR_SIGMAS
#: With a range model: a reading is informative where sigma(v) < this (m). The
#: measured sigma(v) (docs/calibration.md) is 0.038-0.046 m for v <= 50, where
#: readings of everything from 9 to 30 cm mix, and at most 0.009 m for
#: v >= 100; 0.02 m, under one 2.5 cm cell, falls in the gap (v about 80, a
#: range of about 0.11 m, near the table rule's 0.1035 m).
MAX_RANGE_SIGMA = 0.02


def table_informative_range(robot: RobotDescription) -> float:
    """The last table distance before the relative noise first exceeds _MAX_REL_NOISE
    (the table's last distance when it never does), within the robot's useful range."""
    dist, noise = robot.ir_lookup[:, 0], robot.ir_lookup[:, 2]
    bad = noise > _MAX_REL_NOISE
    last = float(dist[int(np.argmax(bad)) - 1]) if bad.any() else float(dist[-1])
    return min(last, robot.ir_max_range)


def table_clear_range(robot: RobotDescription, informative: float) -> float:
    """Farthest distance up to which every white obstacle reads informative
    (value above the informative value) at _CLEAR_SIGMAS below its mean."""
    dist, value, noise = robot.ir_lookup.T
    d = np.linspace(0.0, informative, 2001)
    v = np.interp(d, dist, value)
    s = np.interp(d, dist, noise)
    seen = v * (1.0 - _CLEAR_SIGMAS * s) > np.interp(informative, dist, value)
    return float(d[np.argmin(seen) - 1]) if not seen.all() else informative


#: The Khepera III's: 0.1035 m from the table (not the paper's 30 cm: above ~12 cm
#: the relative noise is 50-100%, the reading says "nothing near" and not where).
INFORMATIVE_RANGE = table_informative_range(shipped_robot())
#: The Khepera III's: about 0.087 m from the table. It holds for white surfaces only:
#: a black one (khepera3.md: f = 0.2) looks five times farther and is freed when near.
CLEAR_RANGE = table_clear_range(shipped_robot(), INFORMATIVE_RANGE)
#: Log-odds of a hit and of a pass-through (p = 0.70 and 0.40). Scans come every
#: 16 ms while the robot moves ~2 mm, so a cell is seen by tens of scans whose
#: errors are strongly correlated (same surface, same colour, same geometry):
#: weak evidence per scan keeps one bad glance from saturating the map; 3
#: agreeing hits reach p = 0.93, 12 the default clamp (framework/mapping/occupancy.py). Free is weaker than
#: occupied because a beam frees many cells but hits one, and because the free
#: claim rests on the white-obstacle assumption above.
L_OCC = 0.85
L_FREE = -0.4
#: Segments shorter than this (m) are grazed corners, not traversed cells.
_MIN_SEGMENT = 1e-9
#: Shortest beam traced (m), so an obstacle touching the sensor marks its cell.
_MIN_HIT = 1e-6


#: the halves of the evidence a classic node may publish (its config's ``evidence``): map stages read them apart
EVIDENCE = ("both", "hits", "free")

class ClassicISM:
    """Inverse sensor model of a robot's IR beams (its description's), one ray each.

    A real TCRT5000 beam has a few degrees of width; like Webots' default
    sensor we keep one ray per beam, so cells beside the ray get nothing.
    """

    def __init__(
        self,
        resolution: float = PAPER_RESOLUTION,
        l_occ: float = L_OCC,
        l_free: float = L_FREE,
        informative_range: float | None = None,
        clear_range: float | None = None,
        range_model: RangeModel | None = None,
        max_sigma: float = MAX_RANGE_SIGMA,
        robot: RobotDescription | None = None,
        evidence: str = "both",
    ):
        """Without ``range_model``, ranges invert the robot's table and the two ranges default to
        :func:`table_informative_range` and :func:`table_clear_range` of it (INFORMATIVE_RANGE and CLEAR_RANGE for
        the Khepera III); with it, they come from the model: informative below mu(v*) where
        sigma(v) < ``max_sigma`` for all v > v*, clear where a white plate reads above v* at
        _CLEAR_SIGMAS below its mean. ``robot`` defaults to the shipped Khepera III; a range model
        calibrated for another robot is refused."""
        if evidence not in EVIDENCE:
            raise ValueError(f"evidence must be one of {', '.join(EVIDENCE)}, got {evidence!r}")
        #: which cells a patch holds: both (the model), hits (only where a beam ended), free (only those it crossed)
        self.evidence = evidence
        self.robot = robot = robot or shipped_robot()
        if range_model is not None and range_model.robot != robot.name:
            raise ValueError(f"the range model was calibrated for the {range_model.robot}, not the {robot.name}: "
                             f"calibrate one on it (docs/robots.md) or map without one")
        self.range_model = range_model
        #: sha256 of the range model file's bytes, set by from_range_model
        self.range_model_sha256: str | None = None
        if range_model is None:
            if informative_range is None:
                informative_range = table_informative_range(robot)
            if clear_range is None:
                clear_range = table_clear_range(robot, informative_range)
        else:
            if not range_model.is_monotone():
                # informative = (range < informative range) needs mu(v) not to rise
                raise ValueError("the range model's polynomial increases somewhere on its domain")
            v_star = range_model.informative_value(max_sigma)
            if informative_range is None:
                informative_range = float(range_model.range(v_star))
            if clear_range is None:
                clear_range = min(range_model.clear_range(v_star, _CLEAR_SIGMAS), informative_range)
        self.max_sigma = float(max_sigma)
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        if not (l_occ > 0 > l_free):
            raise ValueError(f"need l_occ > 0 > l_free, got {l_occ}, {l_free}")
        if not (0 < clear_range <= informative_range):
            raise ValueError(f"need 0 < clear_range <= informative_range, got {clear_range}, {informative_range}")
        self.resolution = float(resolution)
        self.l_occ = float(l_occ)
        self.l_free = float(l_free)
        self.informative_range = float(informative_range)
        self.clear_range = float(clear_range)
        # most grid-line crossings per axis along the longest beam
        self._k = int(np.ceil(self.informative_range / self.resolution)) + 2

    @classmethod
    def from_range_model(cls, path: str | Path, resolution: float = PAPER_RESOLUTION, **kw) -> ClassicISM:
        """The model with ranges from a range-model file (``irmap calibrate``); ``kw`` as ``__init__``."""
        ism = cls(resolution, range_model=load_range_model(path), **kw)
        ism.range_model_sha256 = content_hash(path)
        return ism

    def params(self) -> dict[str, float | str]:
        """The numbers that define this model (hashed into its model id)."""
        out: dict[str, float | str] = {"l_occ": self.l_occ, "l_free": self.l_free,
                                       "informative_range": self.informative_range, "clear_range": self.clear_range}
        if self.range_model is not None:
            # the file's bytes when it came from one, else the model's canonical JSON
            out["range_model"] = self.range_model_sha256 or hashlib.sha256(
                self.range_model.model_dump_json().encode()).hexdigest()
            out["max_sigma"] = self.max_sigma
        if self.evidence != "both":  # the model's own hash stays what it was
            out["evidence"] = self.evidence
        return out

    def ranges(self, ir) -> np.ndarray:
        """Range (m) of each raw value: mu(v) of the range model, or the table inverted."""
        if self.range_model is not None:
            return self.range_model.range(ir)
        return self.robot.range_from_value(ir)

    def beams(self, ir, pose):
        """Per beam: start xy (m, world), unit direction, inverted range, informative flag."""
        xy = self.robot.ir_xy
        ir = np.asarray(ir, dtype=np.float64).reshape(len(xy))
        x, y, yaw = np.asarray(pose, dtype=np.float64).reshape(3)
        c, s = np.cos(yaw), np.sin(yaw)
        start = np.stack([x + c * xy[:, 0] - s * xy[:, 1], y + s * xy[:, 0] + c * xy[:, 1]], axis=1)
        heading = yaw + self.robot.ir_heading
        direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        rng = self.ranges(ir)
        return start, direction, rng, rng < self.informative_range

    def patch(self, ir, pose) -> tuple[np.ndarray, np.ndarray]:
        """(cells int32[N, 2] as (i, j), logodds float32[N]) for one scan.

        A cell crossed by several beams appears once: occupied wins over free,
        since a thin obstacle that one ray hits inside a 2.5 cm cell is
        exactly what a neighbouring ray through the same cell can miss.
        """
        start, u, rng, informative = self.beams(ir, pose)
        # a saturated reading (range 0) still needs a segment to hold its hit
        length = np.maximum(np.where(informative, rng, self.clear_range), _MIN_HIT)
        cells, seg_end = self._traverse(start, u, length)
        last = seg_end == length[:, None]  # the segment that holds the range end
        occ = last & informative[:, None]
        valid = cells[..., 0] != np.iinfo(np.int64).min
        l = np.where(occ, self.l_occ, self.l_free)[valid]
        cells = cells[valid]
        if not len(cells):
            return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
        # one row per cell, the largest log-odds (occupied) winning
        order = np.lexsort((-l, cells[:, 1], cells[:, 0]))
        cs, ls = cells[order], l[order]
        first = np.r_[True, np.any(cs[1:] != cs[:-1], axis=1)]
        cs, ls = cs[first], ls[first]
        if self.evidence != "both":  # one half of the evidence: a map of hits, or of the cells crossed
            keep = ls > 0 if self.evidence == "hits" else ls < 0
            cs, ls = cs[keep], ls[keep]
        return cs.astype(np.int32), ls.astype(np.float32)

    def _traverse(self, start, u, length):
        """Exact grid traversal of rays start + t u, t in [0, length], all beams at once.

        The cells a ray crosses are delimited by its crossings of the grid
        lines (Amanatides-Woo visits the same ones); the cell of each segment
        is the floor of its midpoint. Returns cells int64[B, S, 2] (int64 min
        where a slot is empty) and each segment's end distance float[B, S].
        """
        res, k = self.resolution, np.arange(self._k)
        ts = [np.zeros((len(start), 1)), length[:, None]]
        for ax in (0, 1):
            p0, d = start[:, ax : ax + 1], u[:, ax : ax + 1]
            base = np.where(d >= 0, np.floor(p0 / res) + 1, np.ceil(p0 / res) - 1)
            line = (base + np.where(d >= 0, k, -k)) * res
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (line - p0) / d
            ts.append(np.nan_to_num(t, nan=np.inf))
        t = np.sort(np.clip(np.concatenate(ts, axis=1), 0.0, length[:, None]), axis=1)
        t0, t1 = t[:, :-1], t[:, 1:]
        mid = start[:, None, :] + (0.5 * (t0 + t1))[..., None] * u[:, None, :]
        # (row i along y, column j along x): the framework's cell convention
        cells = np.floor(mid[..., ::-1] / res).astype(np.int64)
        cells[(t1 - t0) <= _MIN_SEGMENT] = np.iinfo(np.int64).min
        return cells, t1
