"""irmap.learners_onnx.features: cells in range, the paper's inputs by hand, one code for training and serving."""

from __future__ import annotations

import math

import numpy as np
import pytest

from irmap.learners_onnx.features import FEATURE_SETS, cells_in_range, get_feature_set, _frames
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import shipped_robot

#: the shipped Khepera III's description (deploy/robots/khepera3.yaml)
K3 = shipped_robot()

RES = PAPER_RESOLUTION
POSE = np.array([0.6, 0.5, 0.0])  # heading +x: the robot frame is the world frame shifted
PAPER_PARAMS = {"c": 0.05, "alpha": [1e-4, 2e-4, -3e-4, 4e-5]}


def _centre(cell):
    i, j = cell
    return np.array([(j + 0.5) * RES, (i + 0.5) * RES])


def _brute_in_range(pose, body=True):
    """Every cell of a wide window, tested one by one with plain Python."""
    x, y, yaw = pose
    out = []
    for i in range(int((y - 0.5) / RES), int((y + 0.5) / RES) + 1):
        for j in range(int((x - 0.5) / RES), int((x + 0.5) / RES) + 1):
            cx, cy = (j + 0.5) * RES, (i + 0.5) * RES
            if body and math.hypot(cx - x, cy - y) <= K3.body.radius:
                continue
            for (sx, sy), h in zip(K3.ir_xy, K3.ir_heading):
                wx = x + math.cos(yaw) * sx - math.sin(yaw) * sy
                wy = y + math.sin(yaw) * sx + math.cos(yaw) * sy
                dx, dy = cx - wx, cy - wy
                if math.hypot(dx, dy) <= K3.ir_max_range and dx * math.cos(yaw + h) + dy * math.sin(yaw + h) >= 0:
                    out.append((i, j))
                    break
    return sorted(out)


@pytest.mark.parametrize("pose", [POSE, np.array([0.313, 0.777, 2.1])])
def test_cells_in_range_matches_a_cell_by_cell_check(pose):
    cells = cells_in_range(pose, RES)
    assert cells.dtype == np.int32 and cells.shape[1] == 2
    assert [tuple(c) for c in cells] == _brute_in_range(pose)


def test_cells_in_range_excludes_the_body_and_keeps_the_beams():
    cells = {tuple(c) for c in cells_in_range(POSE, RES)}
    # Row i = 20 (y = 0.5125) at pose (0.6, 0.5, 0): ds3 sits at x = 0.6656, ds8 at x = 0.545.
    assert (20, 38) in cells  # x = 0.9625: 0.297 m ahead of ds3
    assert (20, 39) not in cells  # x = 0.9875: 0.322 m ahead of ds3, 0.324 m of ds4
    assert (20, 10) in cells  # x = 0.2625: 0.283 m behind the robot, in front of ds8
    assert (20, 9) not in cells  # x = 0.2375: 0.308 m from ds8
    assert (20, 24) not in cells  # under the robot
    # Cells a sensor faces but that lie inside the body disc are left out, and only those.
    removed = set(_brute_in_range(POSE, body=False)) - cells
    assert removed
    assert all(np.hypot(*(_centre(c) - POSE[:2])) <= K3.body.radius for c in removed)


def test_cells_in_range_sorted_unique():
    cells = cells_in_range(np.array([0.41, 0.23, -0.7]), RES)
    keys = cells[:, 0].astype(np.int64) * 100000 + cells[:, 1]
    assert np.all(np.diff(keys) > 0)


def test_paper_features_by_hand():
    fs = get_feature_set("paper", 1)
    ir = np.arange(100, 1000, 100, dtype=np.float32)  # ds_k reads 100 (k + 1)
    cell = (20, 30)  # centre (0.7625, 0.5125): straight ahead, 1 cm left of the axis
    (zt, d, theta), = fs.compute(ir, POSE, np.array([cell], np.int32), RES, PAPER_PARAMS)
    c = _centre(cell)
    sensors = POSE[:2] + K3.ir_xy  # yaw 0: the robot frame only shifted
    dist = np.hypot(*(c - sensors).T)
    near = np.argsort(dist)[:4]
    assert list(near) == [3, 4, 2, 5]  # front-left, front-right, left 45, right 45
    expect_zt = PAPER_PARAMS["c"] + sum(a * ir[k] for a, k in zip(PAPER_PARAMS["alpha"], near))
    assert zt == pytest.approx(expect_zt, rel=1e-6)
    assert d == pytest.approx(dist[3], rel=1e-6)
    # theta: bearing of the cell from ds3, relative to ds3's heading (13.3 deg)
    off = c - sensors[3]
    assert theta == pytest.approx(math.atan2(off[1], off[0]) - math.radians(13.3), abs=1e-6)


def test_paper_fit_recovers_a_linear_label():
    fs = get_feature_set("paper", 1)
    rng = np.random.default_rng(3)
    ir = rng.uniform(7, 4000, (20, 9))
    pose = np.column_stack([rng.uniform(0.3, 0.9, 20), rng.uniform(0.3, 0.9, 20), rng.uniform(-3, 3, 20)])
    parts = [cells_in_range(p, RES) for p in pose]
    si = np.concatenate([np.full(len(c), k) for k, c in enumerate(parts)])
    cells = np.concatenate(parts)
    z, _, _ = fs._nearest(ir[si], tuple(f[si] for f in _frames(pose, K3)), cells, RES, K3)
    y = 0.2 + z @ np.array([1e-4, -2e-4, 3e-5, 5e-5])
    params = fs.fit(ir, pose, si, cells, y, RES)
    assert params["c"] == pytest.approx(0.2, abs=1e-9)
    assert np.allclose(params["alpha"], [1e-4, -2e-4, 3e-5, 5e-5], atol=1e-12)


@pytest.mark.parametrize("name", sorted(FEATURE_SETS))
def test_compute_many_equals_compute_per_scan(name):
    fs = FEATURE_SETS[name]
    params = PAPER_PARAMS if name == "paper" else {}
    rng = np.random.default_rng(7)
    s = 12
    ir = rng.uniform(7, 4000, (s, 9)).astype(np.float32)
    pose = np.column_stack([rng.uniform(0.2, 1.0, s), rng.uniform(0.2, 1.0, s), rng.uniform(-np.pi, np.pi, s)])
    parts = [cells_in_range(p, RES) for p in pose]
    si = np.concatenate([np.full(len(c), k) for k, c in enumerate(parts)])
    many = fs.compute_many(ir, pose, si, np.concatenate(parts), RES, params)
    one = np.concatenate([fs.compute(ir[k], pose[k], parts[k], RES, params) for k in range(s)])
    assert many.dtype == np.float32 and many.shape == (len(si), fs.n_inputs)
    assert np.array_equal(many, one)
    assert np.all(np.isfinite(many))


def test_beam_features_by_hand():
    fs = get_feature_set("beams", 1)
    ir = np.full(9, 7.0, np.float32)  # nothing seen: the table's last row, 0.4455 m
    ir[3] = 420.0  # ds3 sees something at the table's 0.0495 m
    cell = (20, 30)  # centre (0.7625, 0.5125)
    row = fs.compute(ir, POSE, np.array([cell], np.int32), RES, {})[0].reshape(3, 5)
    # Off-axis angles of the cell: ds3 15.1 deg, ds4 29.5, ds2 58.9, ds5 69.9, the rest more.
    for got, k, r in zip(row, (3, 4, 2), (0.0495, 0.4455, 0.4455)):
        off = _centre(cell) - (POSE[:2] + K3.ir_xy[k])
        h = K3.ir_heading[k]
        along = off[0] * math.cos(h) + off[1] * math.sin(h)
        across = abs(-off[0] * math.sin(h) + off[1] * math.cos(h))
        assert got == pytest.approx([math.log1p(ir[k]), r, along, across, along - r], abs=1e-6)


def test_get_feature_set_names_the_known_pairs():
    assert get_feature_set("paper", 1).input_names == ["z_t", "d", "theta"]
    with pytest.raises(KeyError, match=r"\('paper', 1\)"):
        get_feature_set("paper", 2)
    with pytest.raises(KeyError, match="beams"):
        get_feature_set("nope", 1)


def test_serving_imports_neither_torch_nor_sklearn():
    import subprocess
    import sys

    code = ("import sys, learners_onnx.features, learners_onnx.dataset, learners_onnx.train; "
            "bad = [m for m in ('torch', 'sklearn', 'skl2onnx') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def test_beam1_is_the_first_beam_of_beams():
    """The nearest-beam set (for naive Bayes) is the first five columns of beams v1, on the same inputs."""
    rng = np.random.default_rng(3)
    ir = rng.uniform(7, 4000, 9).astype(np.float32)
    cells = cells_in_range(POSE, RES)
    one = get_feature_set("beam1", 1).compute(ir, POSE, cells, RES, {})
    three = get_feature_set("beams", 1).compute(ir, POSE, cells, RES, {})
    assert one.shape == (len(cells), 5) and np.array_equal(one, three[:, :5])
