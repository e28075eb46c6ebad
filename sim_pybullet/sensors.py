"""The infra-red sensor model, with Webots' DistanceSensor semantics.

Pure numpy. The semantics are those listed in ../shared/khepera3.md ("How a
reading is made from the table"): value and relative noise interpolated
linearly in distance from the robot description's lookup table, end rows held outside the
table, reading ``v * (1 + noise * N(0, 1))``, and the surface's red level
scaling the distance by ``1 / (0.2 + 0.8 * red)`` before the lookup.
:class:`IRCone` is the option of several rays per sensor, weighted as Webots does.
"""

from __future__ import annotations

import numpy as np

from irmap.framework.mapping.robot import range_from_value

#: Webots' infra-red colour rule (khepera3.md): f = RED_BASE + RED_GAIN * red.
RED_BASE = 0.2
RED_GAIN = 0.8


class IRModel:
    """Lookup-table sensor: ``mean``/``rel_noise`` of a distance, ``sample`` a reading."""

    def __init__(self, table: np.ndarray):
        table = np.asarray(table, float)
        if np.any(np.diff(table[:, 0]) <= 0):
            raise ValueError("lookup table distances must increase")
        self.dist = table[:, 0].copy()
        self.value = table[:, 1].copy()
        self.noise = table[:, 2].copy()
        #: What a ray that hits nothing reads: the last row (Webots).
        self.max_range = float(self.dist[-1])

    def mean(self, d) -> np.ndarray:
        """Noise-free value at distance ``d`` (np.interp holds the end rows, as Webots does)."""
        return np.interp(d, self.dist, self.value)

    def rel_noise(self, d) -> np.ndarray:
        return np.interp(d, self.dist, self.noise)

    @staticmethod
    def apparent_distance(dist, red) -> np.ndarray:
        """The distance the table is read at: a dark surface looks farther away."""
        return np.asarray(dist, float) / (RED_BASE + RED_GAIN * np.asarray(red, float))

    def read(self, d, rng: np.random.Generator) -> np.ndarray:
        """One noisy reading per table input ``d``: a hit's apparent distance, ``max_range`` for a miss."""
        d = np.asarray(d, float)
        v = np.interp(d, self.dist, self.value)
        out = v * (1.0 + np.interp(d, self.dist, self.noise) * rng.standard_normal(d.shape))
        return out.astype(np.float32)

    def sample(self, dist: np.ndarray, red: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One noisy reading per ray; pass ``dist = inf`` (or >= max_range) for a miss.

        A miss reads the last row whatever ``red`` says: there is no surface.
        """
        dist = np.asarray(dist, float)
        hit = np.isfinite(dist)
        return self.read(np.where(hit, self.apparent_distance(np.where(hit, dist, 0.0), red), self.max_range), rng)

    def invert_mean(self, v) -> np.ndarray:
        """Distance whose mean reading is ``v``, for a white surface; clipped to the table.

        The mean curve strictly decreases with distance, so the inverse is the
        same piecewise-linear table read the other way.
        """
        return range_from_value(v, np.column_stack([self.dist, self.value]))


class IRCone:
    """Several rays per sensor, averaged as Webots' "infra-red" DistanceSensor does (khepera3.md: an option).

    What is implemented, exactly:

    - ``rays`` rays per sensor, in the floor plane (a fan, not Webots' 3-D
      cone: the world is extruded 2-D and the floor is no IR target here), at
      heading offsets ``t_i = a (i / (n - 1) - 1/2)``, ``i = 0 .. n-1``, from
      ``-a/2`` to ``+a/2`` where ``a`` is the aperture (Webots' ``aperture`` is
      the full opening angle: its edge rays are at ``a/2``); one ray is the
      sensor's axis, ``t = 0``;
    - weights as Webots' ``setupRayWeights``: ``v_i = exp(-(t_i / (a g))^2)``,
      ``w_i = v_i / sum_j v_j``, ``g`` the ``gaussianWidth`` (default 1);
    - the distance the table is read at as Webots' ``computeValue`` for
      "infra-red": ``D = sum_i w_i d_i / sum_i w_i f_i``, with ``d_i`` the hit
      distance, or the table's last distance for a miss, and ``f_i = 0.2 + 0.8
      red_i`` of the surface hit, or 1 for a miss;
    - then one lookup and one noise draw per sensor, as for a single ray.

    With one ray ``D = d / f`` for a hit and the last row's distance for a
    miss: the single-ray model of :class:`IRModel`.
    """

    def __init__(self, rays: int = 1, aperture_deg: float = 0.0, gaussian_width: float = 1.0):
        if rays < 1:
            raise ValueError("an IR cone has at least one ray")
        if not aperture_deg >= 0.0 or not gaussian_width > 0.0:
            raise ValueError("aperture_deg must be >= 0 and gaussian_width > 0")
        self.rays, self.aperture_deg, self.gaussian_width = int(rays), float(aperture_deg), float(gaussian_width)
        a = np.radians(self.aperture_deg)
        # Webots casts one ray when the aperture is zero, whatever the count.
        if self.rays == 1 or a == 0.0:
            self.offsets, self.weights = np.zeros(1), np.ones(1)
        else:
            self.offsets = a * (np.arange(self.rays) / (self.rays - 1) - 0.5)
            v = np.exp(-((self.offsets / (a * self.gaussian_width)) ** 2))
            self.weights = v / v.sum()

    @property
    def single(self) -> bool:
        return len(self.offsets) == 1

    def table_distance(self, dist: np.ndarray, factor: np.ndarray, max_range: float) -> np.ndarray:
        """``D`` per sensor from ``dist`` and ``factor`` (``f``), both ``sensors x rays``; a miss is ``inf``."""
        hit = np.isfinite(dist)
        w = self.weights
        return (np.where(hit, dist, max_range) @ w) / (np.where(hit, factor, 1.0) @ w)

    def __repr__(self) -> str:
        return f"IRCone(rays={self.rays}, aperture_deg={self.aperture_deg:g}, gaussian_width={self.gaussian_width:g})"
