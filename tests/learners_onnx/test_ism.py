"""learners_onnx/ism.py: one scan's log-odds from P(occupied), as served and as tuned."""

from __future__ import annotations

import numpy as np
import pytest

from irmap.learners_onnx.ism import DEFAULT_GAIN, IsmParams, scan_logodds
from irmap.framework.mapping.occupancy import DEFAULT_CLAMP, TiledGrid, probability

RES = 0.025


def test_a_posterior_equal_to_the_training_prior_adds_nothing():
    l, keep, bad = scan_logodds(np.array([0.1, 0.1]), 0.1, IsmParams(gain=0.5))
    assert bad == 0 and l.dtype == np.float32 and keep.all()
    np.testing.assert_allclose(l, 0.0, atol=1e-6)


def test_gain_scales_and_the_clamp_bounds_one_scan():
    l, keep, _ = scan_logodds(np.array([0.5, 0.9, 1.0, 0.0]), None, IsmParams(gain=0.5, max_abs_logodds=2.0))
    np.testing.assert_allclose(l, [0.0, 0.5 * np.log(9), 2.0, -2.0], rtol=1e-6)
    assert keep.all()


def test_non_finite_probabilities_become_no_information_and_are_counted():
    l, keep, bad = scan_logodds(np.array([np.nan, 0.7, np.inf]), 0.2, IsmParams(gain=1.0, max_abs_logodds=5.0))
    assert bad == 2 and l[0] == 0.0 and l[2] == 0.0 and l[1] > 0
    assert keep.tolist() == [False, True, False]


def test_the_dead_zone_leaves_unsure_cells_out_and_keeps_its_bounds():
    p = np.array([0.01, 0.05, 0.06, 0.3, 0.49, 0.5, 0.9])
    l, keep, _ = scan_logodds(p, 0.1, IsmParams(free_below=0.05, occupied_above=0.5))
    assert keep.tolist() == [True, True, False, False, False, True, True]
    assert (l[~keep] == 0).all() and l[0] < l[1] < 0 < l[5] < l[6]


def test_params_refuse_what_would_not_serve():
    for bad in (dict(gain=0), dict(gain=1.5), dict(max_abs_logodds=0), dict(free_below=0.2),
                dict(free_below=0.6, occupied_above=0.5), dict(free_below=-0.1, occupied_above=0.5)):
        with pytest.raises(ValueError):
            IsmParams(**bad)


def test_the_training_prior_trap():
    """A wall cell seen by 170 scans (~2.7 s in range at cruise speed) with P(occ) = 0.3 from a classifier
    trained where 10% of cells are occupied: evidence *for* occupied. Fused raw (the prior counted once per
    scan) the wall ends up free; relative to the training prior it ends up occupied, and a cell the
    features say nothing about (p = prior) stays unknown."""
    prior, scans = 0.1, 170
    cells = np.array([[0, 0], [0, 1]], np.int32)  # a wall cell, an uninformative cell
    p = np.array([0.3, prior])
    for use_prior, want in ((None, (False, False)), (prior, (True, None))):
        grid = TiledGrid(RES, clamp=DEFAULT_CLAMP)
        for _ in range(scans):
            grid.integrate(cells, scan_logodds(p, use_prior, IsmParams(gain=DEFAULT_GAIN))[0])
        wall, silent = probability(grid.values(cells))
        assert (wall > 0.5) == want[0]
        if want[1] is None:
            assert abs(silent - 0.5) < 1e-6
        else:
            assert silent < 0.01  # raw: every cell drifts to free


def test_the_dead_zone_keeps_a_consistently_unsure_neighbour_of_a_wall_from_growing_the_wall():
    """The cell before a wall gets p = 0.3 from every pose (above the prior 0.1, below the zone's top), the wall
    cell p = 0.8, and a third pose sees the neighbour as free (p = 0.02). Without the zone the neighbour
    becomes wall; with it, only the free glances count."""
    prior = 0.1
    cells = np.array([[0, 0], [0, 1]], np.int32)  # neighbour, wall
    out = {}
    for zone in (None, (0.05, 0.5)):
        params = IsmParams(free_below=zone and zone[0], occupied_above=zone and zone[1])
        grid = TiledGrid(RES, clamp=DEFAULT_CLAMP)
        for k in range(170):
            p = np.array([0.02 if k % 10 == 0 else 0.3, 0.8])
            l, keep, _ = scan_logodds(p, prior, params)
            grid.integrate(cells[keep], l[keep])
        out[zone] = probability(grid.values(cells))
    assert out[None][0] > 0.5 and out[None][1] > 0.5  # two cells of wall
    assert out[(0.05, 0.5)][0] < 0.5 and out[(0.05, 0.5)][1] > 0.5  # one


def test_the_zone_is_tested_on_p_as_said_not_on_the_clipped_p():
    """A zone that starts at 0 keeps a leaf's exact 0 (free evidence), and one that ends at 1 keeps an exact 1."""
    l, keep, _ = scan_logodds(np.array([0.0, 0.3, 1.0]), 0.1, IsmParams(free_below=0.0, occupied_above=1.0))
    assert keep.tolist() == [True, False, True] and l[0] < 0 < l[2]
