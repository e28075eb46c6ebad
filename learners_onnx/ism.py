"""From a classifier's P(occupied) to one scan's log-odds: the learned inverse sensor model's last step.

Pure numpy (and :mod:`framework.mapping.occupancy`'s equation 7): the ``onnx_learner`` node serves with it and ``irmap tune``
(:mod:`learners_onnx.tune`) fits its parameters with it, so what is tuned is
what is served. ``plugins/onnx_learner.py`` explains why each term exists;
``docs/results.md`` ("What each choice does") shows what each does to the
fitness.

One scan's term for a cell with P(occupied) = p, for a model trained under a
class prior pi::

    l = clamp(gain * (logit(p) - logit(pi)), +-max_abs)    (Thrun's correction)
    l = 0 (the cell is left out of the patch)  when free_below < p < occupied_above

The **dead zone** ``(free_below, occupied_above)`` is where a classifier is
unsure, and unsure the same way scan after scan: a free cell just before a
wall gets p = 0.3 from every pose that sees the wall (is the surface in this
cell or the next?), above pi = 0.1, and equation (8) sums that small positive
term a hundred times into a wall two cells thick. A cell whose p lies in the
zone gets no term at all, and only evidence outside it (p clearly below the
prior, or clearly high) moves the map. The bounds depend on how each model is
calibrated, so they are fitted per model on training arenas
(:mod:`learners_onnx.tune`) and stored in its metadata (``irmap.ism``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from irmap.framework.mapping.occupancy import logodds as logit  # equation (7), clipped away from 0 and 1

#: ~7 scans per cell moved at cruise speed count as one observation (plugins/onnx_learner.py).
DEFAULT_GAIN = 0.15
#: One scan moves a fresh cell to at most p = 0.73.
DEFAULT_MAX_ABS_LOGODDS = 1.0


@dataclass(frozen=True)
class IsmParams:
    """The parameters of :func:`scan_logodds` one model is served with.

    ``free_below`` / ``occupied_above`` of ``None`` and ``None``: no dead zone.
    """

    gain: float = DEFAULT_GAIN
    max_abs_logodds: float = DEFAULT_MAX_ABS_LOGODDS
    free_below: float | None = None
    occupied_above: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"gain {self.gain} is not in (0, 1]")
        if not self.max_abs_logodds > 0.0:
            raise ValueError(f"max_abs_logodds {self.max_abs_logodds} is not > 0")
        lo, hi = self.free_below, self.occupied_above
        if (lo is None) != (hi is None):
            raise ValueError("free_below and occupied_above come together (both or neither)")
        if lo is not None and not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"dead zone ({lo}, {hi}) is not 0 <= free_below <= occupied_above <= 1")

    def as_dict(self) -> dict:
        return asdict(self)


def scan_logodds(p: np.ndarray, prior: float | None, params: IsmParams) -> tuple[np.ndarray, np.ndarray, int]:
    """One scan's l(m_i | z_t, x_t) from P(occupied) ``p`` (float[N]).

    Returns the log-odds (float32[N]), a mask of the cells that carry a term
    (outside the dead zone and finite: the patch holds these only), and how
    many p were non-finite (they get 0 and are left out). ``prior`` None
    subtracts nothing (the paper's raw logit).
    """
    p, bad = finite_p(p)
    l = gained_logodds(prior_corrected(p, prior), params)
    keep = kept(p, bad, params)
    l[~keep] = 0.0
    return l, keep, int(bad.sum())


# scan_logodds in its three steps, for ``irmap tune``, which computes each once for many candidates; the same
# operations in the same precision, so that the parts give scan_logodds' values bit for bit.

def finite_p(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``p`` as float64 with its non-finite values set to 0.5, and a mask of those."""
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    bad = ~np.isfinite(p)
    return np.where(bad, 0.5, p), bad


def prior_corrected(p: np.ndarray, prior: float | None) -> np.ndarray:
    """logit(p) - logit(prior) in float64 (``p`` from :func:`finite_p`; logit clips p itself)."""
    l = logit(p)
    return l - float(logit(prior)) if prior is not None else l


def gained_logodds(corrected: np.ndarray, params: IsmParams) -> np.ndarray:
    """The gain and the per-scan clamp, as float32 (the dead zone not applied)."""
    return np.clip(params.gain * corrected, -params.max_abs_logodds, params.max_abs_logodds).astype(np.float32)


def kept(p: np.ndarray, bad: np.ndarray, params: IsmParams) -> np.ndarray:
    """The cells that carry a term: finite, and outside the dead zone tested on ``p`` as the model said it (a
    tree's leaf says exactly 0, which is outside a zone that starts at 0)."""
    keep = ~bad
    if params.free_below is not None:
        keep &= ~((p > params.free_below) & (p < params.occupied_above))
    return keep
