"""irmap.framework.mapping.occupancy: equations 7-10, the tiled grid, map files."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from irmap.framework.mapping.occupancy import (
    DEFAULT_CLAMP,
    PIXEL_FREE,
    PIXEL_OCCUPIED,
    PIXEL_UNKNOWN,
    TiledGrid,
    fitness,
    fuse,
    load_npz,
    logodds,
    map_fitness,
    probability,
    save_npz,
    save_ros_map,
)
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION

RES = PAPER_RESOLUTION


def cells(*ij):
    return np.array(ij, dtype=np.int32).reshape(-1, 2)


def test_eq7_and_eq9_are_inverse():
    p = np.linspace(0.001, 0.999, 101)
    np.testing.assert_allclose(probability(logodds(p)), p, rtol=1e-12)
    l = np.linspace(-20, 20, 81)
    np.testing.assert_allclose(logodds(probability(l)), l, atol=1e-9)
    assert logodds(0.5) == 0.0
    assert logodds(0.8) == pytest.approx(np.log(4.0))


def test_eq7_and_eq9_are_safe_at_the_ends():
    with np.errstate(all="raise"):
        assert np.all(np.isfinite(logodds([0.0, 1.0])))
        assert probability(1e6) == 1.0 and 0.0 <= probability(-1e6) < 1e-15


def test_integration_adds_and_clamps():
    g = TiledGrid(RES, clamp=(-2.0, 3.0))
    c = cells((1, 2), (5, 7))
    g.integrate(c, np.array([0.5, -0.75], np.float32))
    g.integrate(c, np.array([0.5, -0.75], np.float32))
    np.testing.assert_array_equal(g.values(c), [1.0, -1.5])
    for _ in range(10):
        g.integrate(c, np.array([0.5, -0.75], np.float32))
    np.testing.assert_array_equal(g.values(c), [3.0, -2.0])
    # clamped cells answer at once when the evidence turns
    g.integrate(c, np.array([-1.0, 1.0], np.float32))
    np.testing.assert_array_equal(g.values(c), [2.0, -1.0])
    assert g.n_observed == 2
    np.testing.assert_array_equal(g.values(cells((0, 0))), [0.0])


def test_duplicates_in_one_patch_each_apply():
    g = TiledGrid(RES)
    g.integrate(cells((3, 3), (3, 3), (3, 3), (4, 4)), np.array([0.5, 0.5, -0.25, 1.0], np.float32))
    np.testing.assert_array_equal(g.values(cells((3, 3), (4, 4))), [0.75, 1.0])
    assert g.n_observed == 2


def test_tiles_follow_the_area_seen():
    g = TiledGrid(RES, tile=32)
    g.integrate(cells((0, 0), (1, 1), (31, 31)), np.ones(3, np.float32))
    # 100 m away in both axes at 2.5 cm
    g.integrate(cells((4000, 4000), (4001, 4002)), -np.ones(2, np.float32))
    assert g.n_tiles == 2
    assert g.tiles() == [(0, 0), (125, 125)]
    assert g.tile_bounds() == (0, 0, 126 * 32, 126 * 32)
    lo, ob, origin = g.dense()
    assert lo.shape == ob.shape == (126 * 32, 126 * 32)
    assert lo.dtype == np.float32 and ob.dtype == bool
    assert origin == (0.0, 0.0)
    assert ob.sum() == 5 and lo[0, 0] == 1.0 and lo[4001, 4002] == -1.0


def test_fuse_adds_the_robots_maps_and_clamps_once():
    a, b = TiledGrid(0.025, tile=4, clamp=(-2.0, 2.0)), TiledGrid(0.025, tile=4, clamp=(-2.0, 2.0))
    a.integrate(np.array([[0, 0], [1, 1], [9, 9]]), np.array([1.5, -1.0, 0.5], np.float32))
    b.integrate(np.array([[0, 0], [1, 1], [-3, 2]]), np.array([1.5, 0.25, -0.5], np.float32))
    f = fuse([a, b])
    cells = np.array([[0, 0], [1, 1], [9, 9], [-3, 2], [5, 5]])
    np.testing.assert_array_equal(f.values(cells), np.array([2.0, -0.75, 0.5, -0.5, 0.0], np.float32))
    assert f.n_observed == 4 and fuse([a]) is a
    np.testing.assert_array_equal(a.values(cells[:1]), [1.5])  # the parts are left as they were
    with pytest.raises(ValueError):
        fuse([a, TiledGrid(0.05, tile=4)])


def test_negative_indices():
    g = TiledGrid(RES, tile=8)
    g.integrate(cells((-1, -1), (-8, 0), (-9, 3)), np.array([1.0, 2.0, 3.0], np.float32))
    assert g.tiles() == [(-2, 0), (-1, -1), (-1, 0)]
    np.testing.assert_array_equal(g.values(cells((-1, -1), (-8, 0), (-9, 3), (-9, 4))), [1, 2, 3, 0])
    lo, ob, (ox, oy) = g.dense()
    assert (ox, oy) == pytest.approx((-8 * RES, -16 * RES))
    # element [r, c] is global cell (round(oy/res) + r, round(ox/res) + c)
    r, c = -9 - round(oy / RES), 3 - round(ox / RES)
    assert lo[r, c] == 3.0 and ob[r, c]
    assert ob.sum() == 3


def test_empty_map():
    g = TiledGrid(RES)
    lo, ob, origin = g.dense()
    assert lo.shape == ob.shape == (0, 0) and origin == (0.0, 0.0)
    assert g.n_tiles == 0 and g.n_observed == 0 and g.tile_bounds() is None
    g.integrate(np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
    assert g.n_tiles == 0


def test_bad_input_is_refused():
    g = TiledGrid(RES)
    with pytest.raises(ValueError):
        g.integrate(np.zeros((3, 3), np.int32), np.zeros(3, np.float32))
    with pytest.raises(ValueError):
        g.integrate(cells((0, 0)), np.zeros(2, np.float32))
    with pytest.raises(ValueError):
        g.integrate(cells((0, 0)), np.array([np.nan], np.float32))


def test_default_clamp_keeps_eq10_error_small():
    lo, hi = DEFAULT_CLAMP
    assert 1 - probability(hi) < 0.003 and probability(lo) < 0.003


def test_fitness_by_hand():
    # errors 0.1, 0.2, 0.5, 0.0 -> 1 - 0.8 / 4
    prob = np.array([0.9, 0.2, 0.5, 0.0])
    truth = np.array([True, False, True, False])
    assert fitness(prob, truth) == pytest.approx(0.8)
    assert np.isnan(fitness([], []))
    assert fitness([1.0, 0.0], [False, True]) == 0.0


def test_map_fitness_scores_observed_cells():
    # 2 x 3 map with origin at cell (i=10, j=-2)
    origin = (-2 * RES, 10 * RES)
    lo = np.array([[6.0, -6.0, 0.0], [0.0, 6.0, -6.0]], np.float32)
    ob = np.array([[True, True, False], [True, True, True]])
    occupied = {(10, -2), (11, -1), (11, 0)}

    def truth(c):
        return np.array([(int(i), int(j)) in occupied for i, j in c])

    m = map_fitness(lo, ob, origin, RES, truth)
    p_hi = probability(6.0)
    err = [1 - p_hi, 1 - p_hi, 0.5, 1 - p_hi, p_hi]  # (10,-2) (10,-1) (11,-2) (11,-1) (11,0)
    assert m["cells_scored"] == 5 and m["occupied_scored"] == 3
    assert m["fitness_all"] == pytest.approx(1 - sum(err) / 5)
    assert m["fitness_occupied"] == pytest.approx(1 - (2 * (1 - p_hi) + p_hi) / 3)


def test_npz_round_trip(tmp_path):
    lo = np.arange(12, dtype=np.float32).reshape(3, 4) - 6
    ob = lo > 0
    save_npz(tmp_path / "m.npz", lo, ob, RES, (-0.5, 0.25))
    back = load_npz(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.logodds, lo)
    np.testing.assert_array_equal(back.observed, ob)
    assert back.logodds.dtype == np.float32 and back.observed.dtype == bool
    assert back.resolution == RES
    assert back.origin.dtype == np.float64
    np.testing.assert_array_equal(back.origin, [-0.5, 0.25])
    lo2, ob2, res2, origin2 = back
    assert res2 == RES


def read_pgm(path):
    data = path.read_bytes()
    magic, w, h, maxval, rest = data.split(maxsplit=4)
    assert magic == b"P5" and maxval == b"255"
    w, h = int(w), int(h)
    assert len(rest) == w * h
    return np.frombuffer(rest, np.uint8).reshape(h, w)


def test_ros_map_orientation_and_values(tmp_path):
    lo = np.zeros((3, 4), np.float32)
    ob = np.zeros((3, 4), bool)
    lo[2, 1], ob[2, 1] = 5.0, True  # occupied, highest row (highest y)
    lo[0, 3], ob[0, 3] = -5.0, True  # free, lowest row
    lo[1, 0], ob[1, 0] = 0.2, True  # observed but undecided
    lo[1, 2] = 5.0  # not observed: unknown whatever its value
    pgm, yml = save_ros_map(tmp_path / "map", lo, ob, RES, (-0.1, 0.05))
    img = read_pgm(pgm)
    assert img.shape == (3, 4)
    expect = np.full((3, 4), PIXEL_UNKNOWN)
    expect[0, 1] = PIXEL_OCCUPIED
    expect[2, 3] = PIXEL_FREE
    np.testing.assert_array_equal(img, expect)
    meta = yaml.safe_load(yml.read_text())
    assert meta["image"] == "map.pgm"
    assert meta["resolution"] == RES and meta["origin"] == [-0.1, 0.05, 0.0]
    assert meta["negate"] == 0 and meta["mode"] == "trinary"
    # map_server reads pixel v as (255 - v) / 255: each value must land in its class
    shade = lambda v: (255 - v) / 255  # noqa: E731
    assert shade(PIXEL_OCCUPIED) > meta["occupied_thresh"]
    assert shade(PIXEL_FREE) < meta["free_thresh"]
    assert meta["free_thresh"] <= shade(PIXEL_UNKNOWN) <= meta["occupied_thresh"]


def test_ros_map_refuses_empty(tmp_path):
    with pytest.raises(ValueError):
        save_ros_map(tmp_path / "m", np.zeros((0, 0), np.float32), np.zeros((0, 0), bool), RES, (0, 0))


patch_rows = st.lists(
    st.tuples(st.integers(-70, 70), st.integers(-70, 70), st.integers(-8, 8)), min_size=0, max_size=60
)


@settings(max_examples=60, deadline=None)
@given(rows=patch_rows, cuts=st.lists(st.integers(0, 60), max_size=5))
def test_any_split_gives_the_same_map(rows, cuts):
    unclamped = (-np.inf, np.inf)
    c = np.array([r[:2] for r in rows], np.int32).reshape(-1, 2)
    # quarters are exact in float32, so the order of additions cannot matter
    l = np.array([r[2] / 4 for r in rows], np.float32)
    whole = TiledGrid(RES, tile=16, clamp=unclamped)
    whole.integrate(c, l)
    split = TiledGrid(RES, tile=16, clamp=unclamped)
    bounds = sorted({0, len(rows), *(min(k, len(rows)) for k in cuts)})
    for a, b in zip(bounds[:-1], bounds[1:]):
        split.integrate(c[a:b], l[a:b])
    for got, want in zip(split.dense(), whole.dense()):
        np.testing.assert_array_equal(got, want)
    assert split.tiles() == whole.tiles()


def test_map_fitness_scores_only_cells_inside_the_world():
    from irmap.framework.mapping.occupancy import map_fitness

    logodds = np.array([[6.0, -6.0, 6.0]], np.float32)  # occupied, free, occupied
    observed = np.ones((1, 3), bool)
    truth = lambda cells: cells[:, 1] == 0  # noqa: E731  only cell j=0 is occupied
    inside = lambda cells: cells[:, 1] < 2  # noqa: E731  j=2 lies beyond the walls
    all_cells = map_fitness(logodds, observed, (0.0, 0.0), 0.025, truth)
    in_world = map_fitness(logodds, observed, (0.0, 0.0), 0.025, truth, inside)
    assert all_cells["cells_scored"] == 3 and in_world["cells_scored"] == 2
    assert in_world["fitness_all"] > all_cells["fitness_all"]
    assert in_world["fitness_all"] == pytest.approx(1 - 0.0024726, abs=1e-6)  # both cells 0.0025 off
