"""``irmap calibrate``: the paper's section III-B range model (equations 1 to 5) from the simulator."""

from __future__ import annotations

import contextlib
import io
import math
from pathlib import Path

import numpy as np
import pytest

from irmap.framework.cli import main
from irmap.sim_pybullet import calibrate
from irmap.framework.mapping.robot import shipped_robot
from irmap.framework.mapping.range_model import load_range_model
from irmap.sim_pybullet.sensors import IRModel
from irmap.framework.mapping.world import load_world

#: the shipped Khepera III's description (deploy/robots/khepera3.yaml)
K3 = shipped_robot()
REPO = Path(__file__).resolve().parents[2]
WORLD = REPO / "deploy" / "worlds" / "calibration.yaml"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def run_cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["calibrate", *argv])
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def command(tmp_path_factory):
    out = tmp_path_factory.mktemp("calibration")
    rc, text = run_cli("--out", str(out), "--samples", "2000", "--world", str(WORLD))
    return rc, text, out


def test_command_writes_figures_and_model(command):
    rc, text, out = command
    assert rc == 0
    for name in ("calibration_histogram.png", "calibration_range_model.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 1000
    model = load_range_model(out / "range_model.json")
    assert (model.sensor, model.seed, model.samples) == ("ds3", 0, 2000)
    assert model.measurements.distance_m == pytest.approx(np.arange(31) / 100)
    assert f"R^2 = {model.polynomial.r2:.4f}" in text and "range_model.json" in text
    # the fitted mu(v) never rises over its domain, and fits as well as the paper's (0.9888) or near
    v = np.linspace(*model.polynomial.domain, 5001)
    assert np.all(np.diff(model.range(v)) <= 1e-12)
    assert model.polynomial.r2 >= 0.95
    assert 0 < model.exponential.r2 < model.polynomial.r2
    assert model.polynomial.domain == (0.0, 4000.0)
    r = model.range(v)
    assert r.min() >= 0.0 and r.max() <= K3.ir_max_range


def test_table_skips_empty_windows_and_tells_near_from_far(command):
    model = load_range_model(command[2] / "range_model.json")
    t = model.table
    assert all(n > 0 for n in t.n) and set(t.v) <= set(calibrate.VALUE_CENTRES.tolist())
    # a high value means a near plate, known to a few mm; a value near 0 says only "far"
    assert model.sigma(3800) < 0.005 and model.sigma(0) > 0.03
    assert float(model.range(3800)) < 0.02 < 0.15 < float(model.range(0))


@pytest.mark.parametrize("d", [0.0, 0.02, 0.05, 0.10, 0.20, 0.30])
def test_measured_readings_follow_the_ir_model(d):
    n = 10_000
    r = calibrate.measure(load_world(WORLD), "ds3", n, seed=3, distances=[d], progress=False)
    assert r.ray_distance[0] == pytest.approx(d, abs=1e-9)  # the plate is where it was put
    assert r.red == 1.0
    x = r.values[0].astype(np.float64)
    m = IRModel(K3.ir_lookup)
    mean, rel = float(m.mean(d)), float(m.rel_noise(d))
    # 5 standard errors of the mean; the relative std within 5 % (its own s.e. is about rel / sqrt(2 n))
    assert abs(x.mean() - mean) <= 5 * mean * rel / math.sqrt(n)
    assert x.std() / mean == pytest.approx(rel, rel=0.05)


def test_rect_function_equation_2():
    np.testing.assert_array_equal(calibrate.rect([-0.6, -0.5, -0.2, 0.0, 0.49, 0.5, 3.0]),
                                  [0, 0.5, 1, 1, 1, 0.5, 0])


def test_window_stats_equations_3_to_5_by_hand():
    v = [0.0, 10.0, 20.0, 25.0, 50.0, 100.0, 120.0]
    d = [0.30, 0.20, 0.10, 0.05, 0.04, 0.01, 0.03]
    n, mu, sigma = calibrate.window_stats(v, d, [0.0, 50.0, 100.0, 200.0], 40.0)
    # v = 0: points 0 and 10 inside (Pi = 1), 20 on the edge (Pi = 1/2), 25 outside.
    #   N = 2.5; mu = (0.3 + 0.2 + 0.05) / 2.5 = 0.22;
    #   sigma^2 = (0.08^2 + 0.02^2 + 0.5 * 0.12^2) / 2.5 = 0.014 / 2.5 = 0.0056
    # v = 50: only 50 itself.  v = 100: 100 inside, 120 on the edge:
    #   N = 1.5; mu = (0.01 + 0.015) / 1.5 = 1/60; sigma^2 = ((1/150)^2 + 0.5 (2/150)^2) / 1.5 = 1/11250
    # v = 200: N = 0, no mu or sigma.
    np.testing.assert_allclose(n, [2.5, 1.0, 1.5, 0.0])
    np.testing.assert_allclose(mu[:3], [0.22, 0.04, 1 / 60])
    np.testing.assert_allclose(sigma[:3], [math.sqrt(0.0056), 0.0, math.sqrt(1 / 11250)])
    assert np.isnan(mu[3]) and np.isnan(sigma[3])


def test_ensemble_equation_1():
    rng = np.random.default_rng(0)
    v, d = calibrate.ensemble([0.0, 0.1], [1000.0, 50.0], [10.0, 5.0], 4000, rng)
    assert v.shape == d.shape == (8000,)
    np.testing.assert_array_equal(d, np.repeat([0.0, 0.1], 4000))
    assert v[:4000].mean() == pytest.approx(1000, abs=1.0) and v[4000:].std() == pytest.approx(5.0, rel=0.05)


def test_fits_recover_known_curves():
    v = np.arange(0.0, 4001.0, 50.0)
    coef = [0.5, -0.1, 0.004, -0.0001]
    got, r2 = calibrate.fit_polynomial(v, np.polynomial.polynomial.polyval(np.log(v + 40), coef), 3, 40.0)
    np.testing.assert_allclose(got, coef, rtol=1e-6, atol=1e-9)
    assert r2 == pytest.approx(1.0)
    a, b, c, r2 = calibrate.fit_exponential(v, 0.2 * np.exp(-0.005 * v) + 0.02)
    assert (a, b, c) == pytest.approx((0.2, 0.005, 0.02), rel=1e-4)
    assert r2 == pytest.approx(1.0)


def test_same_seed_same_model(tmp_path):
    files = []
    for name, seed in (("a", "5"), ("b", "5"), ("c", "6")):
        out = tmp_path / name
        assert run_cli("--out", str(out), "--samples", "300", "--seed", seed, "--world", str(WORLD))[0] == 0
        files.append((out / "range_model.json").read_bytes())
    assert files[0] == files[1] != files[2]


def test_a_world_without_a_plate_is_refused(tmp_path, capsys):
    world = tmp_path / "empty.yaml"
    world.write_text("name: empty\narena: {size: [2.0, 2.0]}\nstart: {pose: [1.0, 1.0, 0]}\n")
    rc = main(["calibrate", "--out", str(tmp_path / "out"), "--samples", "10", "--world", str(world)])
    assert rc == 2
    assert "ds3 sees no surface" in capsys.readouterr().err
    assert not (tmp_path / "out" / "range_model.json").exists()
