"""learners_onnx/samme.py: AdaBoost's graph fused into one tree ensemble serves the same probabilities."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from irmap.learners_onnx.samme import SammeError, fuse_samme
from irmap.learners_onnx.train import _export_sklearn, _Platt, fit_platt, onnx_proba, onnx_session


@pytest.fixture(scope="module")
def unfused() -> tuple[bytes, np.ndarray]:
    """skl2onnx's SAMME graph of a small AdaBoost with train.py's Platt stage, and inputs to try it on."""
    from sklearn.ensemble import AdaBoostClassifier
    from sklearn.tree import DecisionTreeClassifier

    rng = np.random.default_rng(0)
    x = rng.standard_normal((4000, 3)).astype(np.float32)
    y = ((x[:, 0] + 0.5 * x[:, 1] ** 2 + 0.3 * rng.standard_normal(4000)) > 1.0).astype(np.int64)
    model = AdaBoostClassifier(DecisionTreeClassifier(max_depth=3, random_state=0), n_estimators=12, random_state=0)
    model.fit(x, y)
    platt = _Platt(model, *fit_platt(model.predict_proba(x)[:, 1], y))
    return platt.append(_export_sklearn(model, 3)), rng.standard_normal((5000, 3)).astype(np.float32) * 2


def test_the_fused_graph_serves_the_same_probabilities_with_one_ensemble(unfused):
    data, x = unfused
    fused = fuse_samme(data)
    before, after = onnx.load_from_string(data), onnx.load_from_string(fused)
    assert sum(n.op_type == "TreeEnsembleClassifier" for n in before.graph.node) == 12
    assert [n.op_type for n in after.graph.node] == ["TreeEnsembleRegressor", "Sigmoid", "Sub", "Concat"]
    p0, p1 = onnx_proba(onnx_session(data), x), onnx_proba(onnx_session(fused), x)
    assert p1.shape == (len(x), 2) and p1.dtype == np.float32
    np.testing.assert_allclose(p1, p0, atol=1e-6)  # float32 sums of another order, nothing more
    assert 0.05 < float(np.mean(p1[:, 1] > 0.5)) < 0.95  # both classes are predicted: the votes' signs matter


def test_a_graph_that_is_not_samme_with_platt_is_refused(unfused):
    data, _ = unfused
    with pytest.raises(SammeError, match="not a SAMME AdaBoost graph"):
        fuse_samme(fuse_samme(data))  # already fused: no tree classifiers left
    model = onnx.load_from_string(data)  # an older skl2onnx's vote: 0 for the other class, not -1
    (other,) = {n.input[2] for n in model.graph.node if n.op_type == "Where"}
    for init in model.graph.initializer:
        if init.name == other:
            init.CopyFrom(onnx.numpy_helper.from_array(np.zeros(onnx.numpy_helper.to_array(init).shape,
                                                                np.float32), other))
    with pytest.raises(SammeError, match=r"not Where\(\.\., 1, -1\)"):
        fuse_samme(model.SerializeToString())
