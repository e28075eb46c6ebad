"""irmap.plugins.classic_ism: the hand-written inverse sensor model (Figure 9(a))."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pydantic
import pytest

from irmap.framework.messages import IsmPatch
from irmap.plugins.classic import Config, build_ism
from irmap.plugins.classic_ism import CLEAR_RANGE, INFORMATIVE_RANGE, L_FREE, L_OCC, MAX_RANGE_SIGMA, ClassicISM
from irmap.framework.mapping.range_model import load_range_model
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import shipped_robot

#: the shipped Khepera III's description (deploy/robots/khepera3.yaml)
K3 = shipped_robot()

RES = PAPER_RESOLUTION
FAR = 8.0  # between the table's last two values (10 and 7): nothing in range


def value_at(d):
    return float(np.interp(d, K3.ir_lookup[:, 0], K3.ir_lookup[:, 1]))


def sensor_ray(pose, k):
    x, y, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    sx, sy = K3.ir_xy[k]
    start = np.array([x + c * sx - s * sy, y + s * sx + c * sy])
    return start, np.array([np.cos(yaw + K3.ir_heading[k]), np.sin(yaw + K3.ir_heading[k])])


def cell_of(p):
    return (int(np.floor(p[1] / RES)), int(np.floor(p[0] / RES)))


def sampled_cells(start, u, length, step=1e-5):
    t = np.arange(0.0, length, step)
    return {cell_of(p) for p in start + t[:, None] * u}


def as_dict(cells, l):
    return {(int(i), int(j)): float(v) for (i, j), v in zip(cells, l)}


def test_table_inversion_and_limits():
    np.testing.assert_allclose(K3.range_from_value(K3.ir_lookup[:, 1]), K3.ir_lookup[:, 0])
    assert K3.range_from_value(5000.0) == 0.0 and K3.range_from_value(0.0) == K3.ir_lookup[-1, 0]
    assert K3.range_from_value(value_at(0.05)) == pytest.approx(0.05)
    assert 0 < CLEAR_RANGE < INFORMATIVE_RANGE < K3.ir_max_range


POSE = np.array([-1.234, 0.567, 0.3])


def test_obstacle_5cm_ahead_of_ds3():
    ir = np.full(9, FAR, np.float32)
    ir[3] = value_at(0.05)
    cells, l = ClassicISM().patch(ir, POSE)
    got = as_dict(cells, l)
    assert len(got) == len(cells)  # no duplicate cells

    start, u = sensor_ray(POSE, 3)
    hit = cell_of(start + 0.05 * u)
    occupied = [c for c, v in got.items() if v > 0]
    assert occupied == [hit] and got[hit] == pytest.approx(L_OCC)
    before = sampled_cells(start, u, 0.05) - {hit}
    assert before and all(got.get(c) == pytest.approx(L_FREE) for c in before)

    # the patch is exactly the cells the nine rays cross (fine sampling agrees)
    expect = {hit}
    for k in range(9):
        s, d = sensor_ray(POSE, k)
        expect |= sampled_cells(s, d, 0.05 if k == 3 else CLEAR_RANGE)
    assert set(got) == expect


def test_uninformative_reading_gives_only_free_cells():
    ir = np.full(9, FAR, np.float32)
    ir[5] = value_at(0.2)  # a far obstacle: its noise says nothing about where
    cells, l = ClassicISM().patch(ir, POSE)
    assert len(cells) and np.all(l == np.float32(L_FREE))
    starts = np.array([sensor_ray(POSE, k)[0] for k in range(9)])
    centres = (cells[:, ::-1] + 0.5) * RES
    nearest = np.min(np.linalg.norm(centres[:, None, :] - starts[None], axis=2), axis=1)
    assert nearest.max() < CLEAR_RANGE + RES


def test_rotating_the_robot_rotates_the_patch():
    ir = np.full(9, FAR, np.float32)
    ir[3], ir[1] = value_at(0.05), value_at(0.03)
    ism = ClassicISM()
    a = as_dict(*ism.patch(ir, np.array([0.0, 0.0, 0.3])))
    b = as_dict(*ism.patch(ir, np.array([0.0, 0.0, 0.3 + np.pi / 2])))
    # (x, y) -> (-y, x) about the grid corner: cell (i, j) -> (j, -i - 1)
    assert {(j, -i - 1): v for (i, j), v in a.items()} == b
    assert sum(v > 0 for v in a.values()) == 2


def test_patch_fits_the_ism_message():
    ir = np.full(9, FAR, np.float32)
    ir[0] = value_at(0.07)
    cells, l = ClassicISM().patch(ir, POSE)
    assert cells.dtype == np.int32 and cells.ndim == 2 and cells.shape[1] == 2
    assert l.dtype == np.float32 and l.shape == (len(cells),)
    msg = IsmPatch(
        robot="k3", seq=0, learner="classic", model_hash="none", resolution=RES, cells=cells, logodds=l
    )
    assert msg.cells.shape == cells.shape


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError):
        ClassicISM(l_occ=-1.0)
    with pytest.raises(ValueError):
        ClassicISM(clear_range=0.2)


def test_saturated_reading_marks_the_sensor_cell():
    ir = np.full(9, FAR, np.float32)
    ir[8] = 4095.0  # above the table's first value: obstacle touching ds8
    cells, l = ClassicISM().patch(ir, POSE)
    occupied = [tuple(c) for c, v in zip(cells.tolist(), l) if v > 0]
    assert occupied == [cell_of(sensor_ray(POSE, 8)[0])]


# -- ranges from a range model (irmap calibrate, docs/calibration.md) -----------------

RANGE_MODEL = Path(__file__).resolve().parents[2] / "deploy" / "range_model.json"


@pytest.fixture(scope="module")
def calibrated():
    return ClassicISM.from_range_model(RANGE_MODEL)


def test_range_model_ranges_are_mu_of_v_clamped_and_clipped(calibrated):
    model = load_range_model(RANGE_MODEL)
    lo, hi = model.polynomial.domain
    v = np.linspace(lo, hi, 9)
    expect = np.polynomial.polynomial.polyval(np.log(v + model.polynomial.offset), model.polynomial.coef)
    np.testing.assert_allclose(calibrated.ranges(v), np.clip(expect, 0.0, K3.ir_max_range))
    # outside its domain the polynomial holds its end values
    np.testing.assert_array_equal(calibrated.ranges([lo - 50, hi + 500]), calibrated.ranges([lo, hi]))
    # where the reading says where, the model agrees with the table to within a cell
    for d in (0.02, 0.03, 0.05, 0.07):
        assert float(calibrated.ranges(value_at(d))) == pytest.approx(d, abs=0.005)


def test_range_model_informative_limit_comes_from_sigma(calibrated):
    model = calibrated.range_model
    v_star = model.informative_value(MAX_RANGE_SIGMA)
    assert float(model.sigma(v_star)) == pytest.approx(MAX_RANGE_SIGMA)
    assert calibrated.informative_range == pytest.approx(float(model.range(v_star)))
    assert 0.08 < calibrated.informative_range < 0.13 and 0 < calibrated.clear_range < calibrated.informative_range
    # a looser threshold lets farther (vaguer) readings count
    assert ClassicISM(range_model=model, max_sigma=0.03).informative_range > calibrated.informative_range


def test_range_model_patch_hits_at_mu_of_v(calibrated):
    ir = np.full(9, FAR, np.float32)
    ir[3] = value_at(0.05)
    got = as_dict(*calibrated.patch(ir, POSE))
    start, u = sensor_ray(POSE, 3)
    hit = cell_of(start + float(calibrated.ranges(ir[3])) * u)
    assert [c for c, v in got.items() if v > 0] == [hit]
    # a far obstacle's reading is uninformative: free cells only, within the clear range
    ir[3] = value_at(0.2)
    cells, l = calibrated.patch(ir, POSE)
    assert len(cells) and np.all(l == np.float32(L_FREE))


def test_range_model_that_rises_is_refused(tmp_path):
    data = json.loads(RANGE_MODEL.read_text())
    data["polynomial"]["coef"] = [0.0, 0.01, 0.0, 0.0]  # mu grows with v
    bad = tmp_path / "rising.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="increases"):
        ClassicISM.from_range_model(bad)
    with pytest.raises(pydantic.ValidationError, match="increases"):
        Config(range_model=bad)


def test_classic_config_range_model_and_model_hash(tmp_path):
    table_ism, table_hash = build_ism(Config())
    assert table_ism.range_model is None and table_ism.informative_range == INFORMATIVE_RANGE
    ism, h = build_ism(Config(range_model=RANGE_MODEL))
    assert ism.range_model is not None and h != table_hash
    assert ism.params()["range_model"] == hashlib.sha256(RANGE_MODEL.read_bytes()).hexdigest()
    # same numbers, other bytes (another seed noted in the file): another hash
    data = json.loads(RANGE_MODEL.read_text())
    data["seed"] += 1
    other = tmp_path / "other.json"
    other.write_text(json.dumps(data))
    assert build_ism(Config(range_model=other))[1] not in (h, table_hash)
    assert build_ism(Config(range_model=RANGE_MODEL))[1] == h


def test_broken_range_model_is_a_config_error(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"version": 2}')
    with pytest.raises(pydantic.ValidationError, match="range model .* is invalid"):
        Config(range_model=bad)
    with pytest.raises(pydantic.ValidationError):
        Config(range_model=tmp_path / "missing.json")


def test_the_halves_of_the_evidence_split_the_patch_and_leave_the_models_hash(tmp_path):
    """``evidence: hits`` and ``free`` (inputs a map stage can read apart) are the model's patch split by sign: the
    same cells and log-odds, each in exactly one half; ``both``'s model hash is the one it always had."""
    ir = np.full(9, FAR, np.float32)
    ir[[2, 3, 6]] = [value_at(0.04), value_at(0.05), value_at(0.03)]
    whole = as_dict(*ClassicISM().patch(ir, POSE))
    hits = as_dict(*ClassicISM(evidence="hits").patch(ir, POSE))
    free = as_dict(*ClassicISM(evidence="free").patch(ir, POSE))
    assert hits and free and not set(hits) & set(free) and {**hits, **free} == whole
    assert all(v > 0 for v in hits.values()) and all(v < 0 for v in free.values())
    cfg = {"range_model": str(Path(__file__).resolve().parents[2] / "deploy/range_model.json")}
    (_, h_both), (_, h_hits) = build_ism(Config(**cfg)), build_ism(Config(**cfg, evidence="hits"))
    assert h_both != h_hits
    assert json.loads(json.dumps(ClassicISM().params())).keys() == {"l_occ", "l_free", "informative_range",
                                                                      "clear_range"}
    with pytest.raises(pydantic.ValidationError, match="'both', 'hits' or 'free'"):
        Config(evidence="all")
