"""Map pictures: a learner's map beside the ground truth, as a PNG a person can look at.

Dependency-free (zlib + struct): the serving path stays free of plotting
libraries. Rows are flipped so that +y is up, as in the ROS image.
"""

from __future__ import annotations

import numpy as np

from irmap.framework.mapping.occupancy import dense_cells, probability

#: colour of cells that never received an update (a blue-grey, distinct from p = 0.5)
UNOBSERVED = (150, 160, 185)
GAP = 4  # pixels between panels


def map_rgb(logodds: np.ndarray, observed: np.ndarray, unobserved: tuple[int, int, int] = UNOBSERVED) -> np.ndarray:
    """Occupancy probability as grey (white free, black occupied), unobserved cells tinted; +y up."""
    grey = np.round(255 * (1.0 - probability(logodds))).astype(np.uint8)
    rgb = np.repeat(grey[..., None], 3, axis=2)
    rgb[~np.asarray(observed, dtype=bool)] = unobserved
    return rgb[::-1]


def side_by_side(panels: list[np.ndarray], scale: int = 4) -> np.ndarray:
    """Panels (``H x W x 3``, +y up, same cell size) scaled and laid out left to right on white."""
    big = [np.kron(p, np.ones((scale, scale, 1), dtype=np.uint8)) for p in panels]
    h = max(p.shape[0] for p in big)
    w = sum(p.shape[1] for p in big) + GAP * (len(big) - 1)
    out = np.full((h, w, 3), 255, np.uint8)
    x = 0
    for p in big:
        out[h - p.shape[0]:, x:x + p.shape[1]] = p
        x += p.shape[1] + GAP
    return out


def truth_on(shape: tuple[int, int], origin, resolution: float, lookup) -> np.ndarray:
    """The ground truth rendered on a map's own lattice (``lookup``: global cells -> occupied)."""
    occ = lookup(dense_cells(np.ones(shape, bool), origin, resolution)).reshape(shape)
    grey = np.where(occ, 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)[::-1]
