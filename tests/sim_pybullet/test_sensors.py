"""The IR model reproduces Webots' lookup-table semantics (../shared/khepera3.md)."""

from __future__ import annotations

import numpy as np
import pytest

from irmap.framework.mapping.robot import shipped_robot
from irmap.sim_pybullet.sensors import IRCone, IRModel

#: the shipped Khepera III's description (deploy/robots/khepera3.yaml)
K3 = shipped_robot()

N = 10_000
M = IRModel(K3.ir_lookup)


@pytest.mark.parametrize("d", [0.0, 0.0135, 0.02, 0.045, 0.0855, 0.12, 0.30])
def test_sample_mean_and_relative_std(d):
    rng = np.random.default_rng(1)
    v = M.sample(np.full(N, d), np.ones(N), rng).astype(float)
    mean, rel = float(M.mean(d)), float(M.rel_noise(d))
    # Standard error of the mean is mean * rel / sqrt(N): 5 of them is a
    # tolerance this seed passes by far and a wrong table would not.
    assert abs(v.mean() - mean) <= 5 * mean * max(rel, 1e-3) / np.sqrt(N)
    # The relative std's own standard error is about rel / sqrt(2N); allow 5 %.
    assert v.std() / mean == pytest.approx(rel, rel=0.05, abs=2e-4)


def test_interpolation_between_rows_and_end_rows_hold():
    d0, v0, n0 = K3.ir_lookup[10]
    d1, v1, n1 = K3.ir_lookup[11]
    assert M.mean((d0 + d1) / 2) == pytest.approx((v0 + v1) / 2)
    assert M.rel_noise((d0 + d1) / 2) == pytest.approx((n0 + n1) / 2)
    assert M.mean(-0.01) == K3.ir_lookup[0, 1] and M.mean(1.0) == K3.ir_lookup[-1, 1]
    assert M.rel_noise(5.0) == K3.ir_lookup[-1, 2]


def test_red_scales_distance():
    # f = 0.2 + 0.8 * 0.5 = 0.6: a grey surface at d reads like white at d / 0.6.
    d = np.array([0.01, 0.03, 0.05, 0.1])
    a = M.sample(d, np.full(4, 0.5), np.random.default_rng(3))
    b = M.sample(d / 0.6, np.ones(4), np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)


def test_miss_reads_last_row_and_dtype():
    v = M.sample(np.full(N, np.inf), np.zeros(N), np.random.default_rng(0))
    assert v.dtype == np.float32
    assert v.mean() == pytest.approx(K3.ir_lookup[-1, 1], rel=0.05)


def test_invert_mean_is_the_inverse():
    d = np.linspace(0.0, K3.ir_lookup[-1, 0], 57)
    np.testing.assert_allclose(M.invert_mean(M.mean(d)), d, atol=1e-9)
    assert M.invert_mean(5000.0) == 0.0 and M.invert_mean(0.0) == K3.ir_lookup[-1, 0]


def test_read_is_sample_at_the_apparent_distance():
    d = np.array([0.0, 0.02, 0.07, 0.2, np.inf])
    red = np.array([1.0, 0.3, 0.8, 0.0, 0.5])
    table_d = np.where(np.isfinite(d), d / (0.2 + 0.8 * red), M.max_range)
    np.testing.assert_array_equal(M.sample(d, red, np.random.default_rng(4)),
                                  M.read(table_d, np.random.default_rng(4)))


def test_cone_offsets_and_weights_are_webots():
    c = IRCone(rays=5, aperture_deg=10)
    # Edge rays at half the aperture; v_i = exp(-(t_i / (a g))^2), normalised (Webots' setupRayWeights).
    np.testing.assert_allclose(np.degrees(c.offsets), [-5, -2.5, 0, 2.5, 5])
    v = np.exp(-np.array([0.5, 0.25, 0.0, 0.25, 0.5]) ** 2)
    np.testing.assert_allclose(c.weights, v / v.sum())
    # A wider gaussian flattens the weights; g -> inf gives the plain mean.
    assert np.ptp(IRCone(5, 10, gaussian_width=3).weights) < np.ptp(c.weights)
    np.testing.assert_allclose(IRCone(4, 10, gaussian_width=1e6).weights, 0.25)
    # One ray, or several with no aperture (Webots then casts one), is the axis alone.
    for single in (IRCone(), IRCone(rays=6, aperture_deg=0)):
        assert single.single and single.offsets.tolist() == [0.0] and single.weights.tolist() == [1.0]
    for bad in (dict(rays=0), dict(rays=3, aperture_deg=-1), dict(rays=3, aperture_deg=5, gaussian_width=0)):
        with pytest.raises(ValueError):
            IRCone(**bad)


def test_cone_distance_is_webots_weighted_mean_over_weighted_colour():
    c = IRCone(rays=3, aperture_deg=20)
    w = c.weights
    # Sensor 0: a white face 5 cm away for all rays; sensor 1: a grey one (red 0.5,
    # f = 0.6) for the centre ray, misses aside (the last row's distance, f = 1).
    dist = np.array([[0.05, 0.05, 0.05], [np.inf, 0.04, np.inf]])
    f = np.array([[1.0, 1.0, 1.0], [1.0, 0.6, 1.0]])
    got = c.table_distance(dist, f, M.max_range)
    assert got[0] == pytest.approx(0.05)
    want = (w[0] * M.max_range + w[1] * 0.04 + w[2] * M.max_range) / (w[0] + w[1] * 0.6 + w[2])
    assert got[1] == pytest.approx(want)
    # One ray: the single-ray rule, d / f, exactly.
    assert IRCone().table_distance(np.array([[0.03]]), np.array([[0.6]]), M.max_range)[0] == 0.03 / 0.6
