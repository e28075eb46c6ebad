"""irmap.learners_onnx.train: each learner's ONNX file computes what the trained model computes, to the contract."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from irmap.learners_onnx.dataset import make_dataset, run_standalone
from irmap.learners_onnx.features import get_feature_set
from irmap.learners_onnx.train import LEARNERS, TrainError, fit_platt, onnx_proba, onnx_session, register, train_model

REPO = Path(__file__).resolve().parents[2]
SQUARE = REPO / "deploy" / "worlds" / "train_square.yaml"
KEYS = ("irmap.version", "irmap.learner", "irmap.feature_set", "irmap.feature_version", "irmap.feature_params",
        "irmap.class_prior", "irmap.heldout_mse", "irmap.dataset_sha256", "irmap.trained_on")


@pytest.fixture(scope="module")
def tiny():
    return make_dataset([SQUARE], duration_s=4.0, seed=0, every=4)


def _check_file(data: bytes, rep: dict, learner: str, fs_name: str):
    fs = get_feature_set(fs_name, 1)
    m = onnx.load_from_string(data)
    assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) <= 17
    (inp,) = m.graph.input
    assert inp.name == "features" and inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    dims = inp.type.tensor_type.shape.dim
    assert len(dims) == 2 and not dims[0].HasField("dim_value") and dims[1].dim_value == fs.n_inputs
    assert "probabilities" in [o.name for o in m.graph.output]
    props = {p.key: p.value for p in m.metadata_props}
    assert set(KEYS) <= set(props)
    assert props["irmap.version"] == "1" and props["irmap.learner"] == learner
    assert (props["irmap.feature_set"], props["irmap.feature_version"]) == (fs_name, "1")
    assert json.loads(props["irmap.feature_params"]) == rep["feature_params"]
    assert float(props["irmap.heldout_mse"]) == rep["heldout_mse"]
    assert props["irmap.trained_on"] == "train_square"
    # what ONNX Runtime serves is what sklearn / torch predict, on the same inputs
    x = rep["features"]
    got = onnx_proba(onnx_session(data), x)
    assert got.dtype == np.float32 and got.shape == (len(x), 2)
    np.testing.assert_allclose(got, rep["predict_proba"](x), atol=1e-5)
    assert np.isfinite(rep["heldout_mse"]) and rep["heldout_mse"] < 0.25
    assert 0 < rep["class_prior"] < 1


@pytest.mark.parametrize("learner", LEARNERS)
def test_paper_learner_exports_what_it_learnt(tiny, learner):
    data, rep = train_model(tiny, learner, "paper", seed=0, epochs=2)
    _check_file(data, rep, learner, "paper")
    if learner != "ada":  # ada is the slowest to fit; its bytes are checked by the CLI test's twin below
        again, _ = train_model(tiny, learner, "paper", seed=0, epochs=2)
        assert again == data  # same data and seed: same bytes


def test_nn_on_beam_features(tiny):
    data, rep = train_model(tiny, "nn", "beams", seed=1, epochs=2, learner_name="nn_plus")
    _check_file(data, rep, "nn_plus", "beams")


def test_contract_accepts_the_file(tiny, tmp_path):
    from irmap.learners_onnx.contract import load_model

    data, _ = train_model(tiny, "dt", "paper", seed=0)
    path = tmp_path / "dt.onnx"
    path.write_bytes(data)
    load_model(path)  # raises ModelError if the serving side would refuse it


def test_split_keeps_scans_together_and_is_seeded(tiny):
    _, a = train_model(tiny, "nb", "paper", seed=0)
    _, b = train_model(tiny, "nb", "paper", seed=5)
    n_test_scans = round(0.2 * tiny.n_scans)
    assert a["n_scans_test"] == b["n_scans_test"] == n_test_scans
    assert a["n_train"] + a["n_test"] == len(tiny.labels)
    assert a["heldout_mse"] != b["heldout_mse"]


def test_platt_fit_recovers_a_known_link():
    rng = np.random.default_rng(0)
    z = rng.normal(0, 2, 20000)
    p = 1 / (1 + np.exp(-z))
    y = rng.random(20000) < 1 / (1 + np.exp(-(0.5 * z - 1.0)))
    a, b = fit_platt(p, y)
    assert a == pytest.approx(0.5, abs=0.05) and b == pytest.approx(-1.0, abs=0.08)


def test_cli_trains_and_refuses_bad_input(tiny, tmp_path, capsys):
    npz = tmp_path / "d.npz"
    sha = tiny.save(npz)
    out = tmp_path / "ada.onnx"
    args = ["--learner", "ada", "--data", str(npz), "--seed", "0", "--out", str(out), "--quiet"]
    assert run_standalone(register, args) == 0
    assert "held-out MSE" in capsys.readouterr().out
    props = {p.key: p.value for p in onnx.load(out).metadata_props}
    assert props["irmap.dataset_sha256"] == sha and props["irmap.learner"] == "ada"
    first = out.read_bytes()
    assert run_standalone(register, args) == 0
    assert out.read_bytes() == first
    assert run_standalone(register, ["--learner", "nb", "--data", str(tmp_path / "no.npz"), "--out",
                                     str(tmp_path / "x.onnx")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(TrainError, match="unknown learner"):
        train_model(tiny, "svm", "paper")


def test_nn_hidden_widths_shape_the_exported_network(tiny):
    data, rep = train_model(tiny, "nn", "beams", seed=0, epochs=1, hidden=(8, 4, 6))
    m = onnx.load_from_string(data)
    widths = sorted(int(t.dims[0]) for t in m.graph.initializer if len(t.dims) == 1 and t.name.endswith("bias"))
    assert widths == [2, 4, 6, 8]  # three hidden layers and the two-class output
    _check_file(data, rep, "nn", "beams")


def test_the_same_bytes_from_two_processes_whatever_their_string_hashing(tiny, tmp_path):
    """Two `make models` runs once wrote nb.onnx with its operator sets in two orders: skl2onnx lists them
    from a set of strings, and each Python process hashes strings with its own seed. Two processes with
    other PYTHONHASHSEEDs now write the same bytes (train.canonical_opsets)."""
    import os
    import subprocess
    import sys

    npz = tmp_path / "d.npz"
    tiny.save(npz)
    outs = []
    for hash_seed in ("1", "2", "3"):
        out = tmp_path / f"dt_{hash_seed}.onnx"
        done = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "train", "--learner", "dt", "--data",
                               str(npz), "--seed", "0", "--out", str(out), "--quiet"],
                              env={**os.environ, "PYTHONHASHSEED": hash_seed}, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] == outs[2]
    assert [o.domain for o in onnx.load_from_string(outs[0]).opset_import] == sorted(
        o.domain for o in onnx.load_from_string(outs[0]).opset_import)
