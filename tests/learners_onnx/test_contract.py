"""The learner contract: tiny models built here (scikit-learn and torch), loaded or refused at load."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
torch = pytest.importorskip("torch")

from irmap.framework.errors import IrmapError, ModelError  # noqa: E402
from irmap.learners_onnx.contract import META_KEYS, file_hash, load_model, metadata  # noqa: E402
from irmap.learners_onnx.features import get_feature_set  # noqa: E402

# the legacy TorchScript exporter (no onnxscript here) warns that it is deprecated
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

REPO = Path(__file__).resolve().parents[2]
PAPER = get_feature_set("paper", 1)
#: the paper set's parameters (equation 6): c + alpha . z
PAPER_PARAMS = {"c": 0.05, "alpha": [2e-4, 1e-4, 5e-5, 2e-5]}


def meta(**overrides) -> dict[str, str]:
    """Valid metadata for the paper set; an override of None drops the key."""
    props = metadata(learner="test", feature_set="paper", feature_version=1, feature_params=PAPER_PARAMS,
                     class_prior=0.12, heldout_mse=0.08, dataset_sha256="0" * 64, trained_on="tests")
    for k, v in overrides.items():
        key = "irmap." + k
        if v is None:
            props.pop(key)
        else:
            props[key] = v
    return props


def save(model, path, props) -> object:
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, props)
    onnx.save(model, str(path))
    return path


def gaussian_nb(n_inputs=3, seed=0):
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType
    from sklearn.naive_bayes import GaussianNB

    rng = np.random.default_rng(seed)
    x = rng.normal(size=(400, n_inputs)).astype(np.float32)
    y = (x[:, 0] + 0.5 * rng.normal(size=400) > 1.0).astype(int)
    clf = GaussianNB().fit(x, y)
    model = convert_sklearn(clf, initial_types=[("features", FloatTensorType([None, n_inputs]))],
                            options={id(clf): {"zipmap": False}}, target_opset={"": 17, "ai.onnx.ml": 3})
    return clf, model


class _Linear(torch.nn.Module):
    def __init__(self, n_inputs: int, nan: bool = False):
        super().__init__()
        torch.manual_seed(0)
        self.fc = torch.nn.Linear(n_inputs, 2)
        self.nan = nan

    def forward(self, x):
        z = self.fc(x)
        if self.nan:
            z = z / (x[:, :1] - x[:, :1])  # 0 / 0 for every row: the bug the load-time inference must catch
        return torch.softmax(z, dim=1)


def torch_model(n_inputs=3, *, nan=False, output="probabilities", dynamic=True):
    buf = io.BytesIO()
    torch.onnx.export(_Linear(n_inputs, nan).eval(), (torch.zeros(1, n_inputs),), buf, dynamo=False,
                      input_names=["features"], output_names=[output],
                      dynamic_axes={"features": {0: "N"}, output: {0: "N"}} if dynamic else None)
    return onnx.load_from_string(buf.getvalue())


def refused(path) -> str:
    with pytest.raises(ModelError) as info:
        load_model(path)
    text = str(info.value)
    assert str(path) in text, text
    return text


def test_a_valid_sklearn_model_loads_and_predicts_what_sklearn_does(tmp_path):
    clf, model = gaussian_nb()
    path = save(model, tmp_path / "nb.onnx", meta())
    served = load_model(path)
    assert served.hash == file_hash(path.read_bytes()) and len(served.hash) == 16
    assert served.feature_set is PAPER and served.feature_params == PAPER_PARAMS
    assert served.class_prior == 0.12 and served.learner == "test"
    assert served.meta["irmap.trained_on"] == "tests"
    x = np.random.default_rng(1).normal(size=(257, 3)).astype(np.float32)
    p = served.predict(x)
    assert p.dtype == np.float32 and p.shape == (257,)
    np.testing.assert_allclose(p, clf.predict_proba(x)[:, 1], atol=1e-5)
    assert served.predict(np.zeros((0, 3), np.float32)).shape == (0,)
    with pytest.raises(ValueError, match="takes"):
        served.predict(np.zeros((4, 5), np.float32))


def test_a_valid_torch_model_loads_and_predicts_its_softmax(tmp_path):
    path = save(torch_model(), tmp_path / "lin.onnx", meta())
    served = load_model(path)
    x = np.random.default_rng(2).normal(size=(31, 3)).astype(np.float32)
    with torch.no_grad():
        want = _Linear(3)(torch.from_numpy(x))[:, 1].numpy()
    np.testing.assert_allclose(served.predict(x), want, atol=1e-6)


def test_real_features_of_a_scan_go_through(tmp_path):
    from irmap.learners_onnx.features import cells_in_range

    path = save(gaussian_nb()[1], tmp_path / "nb.onnx", meta())
    served = load_model(path)
    pose = np.array([0.4, 0.3, 0.7])
    cells = cells_in_range(pose, 0.025)
    x = served.feature_set.compute(np.full(9, 300, np.float32), pose, cells, 0.025, served.feature_params)
    p = served.predict(x)
    assert p.shape == (len(cells),) and np.all((p >= 0) & (p <= 1))


def test_wrong_input_width_is_refused_naming_both_widths(tmp_path):
    text = refused(save(torch_model(5), tmp_path / "w5.onnx", meta()))
    assert "input has 5 columns but feature set paper v1 has 3 (z_t, d, theta)" in text
    assert "retrain with `irmap train --features paper`" in text


def test_unknown_feature_set_is_refused_naming_the_known_ones(tmp_path):
    text = refused(save(gaussian_nb()[1], tmp_path / "fs.onnx", meta(feature_set="sonar")))
    assert "feature set sonar v1 is unknown" in text and "'paper', 1" in text and "'beams', 1" in text
    text = refused(save(gaussian_nb()[1], tmp_path / "fv.onnx", meta(feature_version="7")))
    assert "feature set paper v7 is unknown" in text


def test_missing_metadata_is_refused_naming_every_missing_key(tmp_path):
    text = refused(save(gaussian_nb()[1], tmp_path / "m.onnx", meta(class_prior=None, dataset_sha256=None)))
    assert "irmap.class_prior, irmap.dataset_sha256 missing" in text
    text = refused(save(gaussian_nb()[1], tmp_path / "none.onnx", {}))
    assert all(k in text for k in META_KEYS)


@pytest.mark.parametrize("key, value, reason", [
    ("class_prior", "1.5", "irmap.class_prior is '1.5', not a float in (0, 1)"),
    ("class_prior", "often", "irmap.class_prior is 'often', not a float in (0, 1)"),
    ("feature_version", "1.0", "irmap.feature_version is '1.0', not an integer"),
    ("feature_params", "[1, 2]", "irmap.feature_params is '[1, 2]', not a JSON object"),
    ("heldout_mse", "nan", "irmap.heldout_mse is 'nan', not a finite float"),
    ("version", "2", "irmap.version is '2', this irmap reads '1'"),
])
def test_mistyped_metadata_is_refused(tmp_path, key, value, reason):
    assert reason in refused(save(gaussian_nb()[1], tmp_path / "t.onnx", meta(**{key: value})))


def test_feature_params_the_feature_set_cannot_use_are_refused(tmp_path):
    text = refused(save(gaussian_nb()[1], tmp_path / "p.onnx", meta(feature_params='{"c": 0.1}')))
    assert "feature set paper v1 cannot compute features with irmap.feature_params" in text and "alpha" in text


def test_an_output_other_than_probabilities_is_refused(tmp_path):
    text = refused(save(torch_model(output="probs"), tmp_path / "o.onnx", meta()))
    assert "no output named 'probabilities' (outputs: 'probs')" in text and "zipmap" in text


def test_a_fixed_batch_dimension_is_refused(tmp_path):
    text = refused(save(torch_model(dynamic=False), tmp_path / "b.onnx", meta()))
    assert "fixed batch dimension 1" in text and "dynamic_axes" in text


@pytest.mark.parametrize("how", ["truncated", "garbage", "empty"])
def test_a_file_that_is_not_onnx_is_refused(tmp_path, how):
    good = save(gaussian_nb()[1], tmp_path / "good.onnx", meta()).read_bytes()
    data = {"truncated": good[: len(good) // 2], "garbage": b"\x00irmap, but not a model\xff" * 40, "empty": b""}[how]
    bad = tmp_path / f"{how}.onnx"
    bad.write_bytes(data)
    text = refused(bad)
    assert "not a valid ONNX model" in text and "irmap train" in text


def test_a_missing_file_is_refused(tmp_path):
    assert "cannot read it" in refused(tmp_path / "nowhere.onnx")


def test_a_model_whose_test_inference_gives_nan_is_refused(tmp_path):
    text = refused(save(torch_model(nan=True), tmp_path / "nan.onnx", meta()))
    assert "test inference" in text and "non-finite probabilities" in text


def test_the_error_is_an_irmap_error_with_no_chained_cause(tmp_path):
    """The runner turns IrmapError into exit 2 and one message: the reason must be in str(), not a chain."""
    with pytest.raises(IrmapError) as info:
        load_model(tmp_path / "nowhere.onnx")
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_every_metadata_problem_is_reported_at_once_each_naming_its_key(tmp_path):
    path = save(gaussian_nb()[1], tmp_path / "many.onnx", meta(class_prior="1.5", feature_version="one", learner=" ",
                                                                  heldout_mse=None, ism='{"gain": 7}'))
    text = refused(path)
    for reason in ("metadata irmap.heldout_mse missing", "irmap.class_prior is '1.5', not a float in (0, 1)",
                   "irmap.feature_version is 'one', not an integer", "irmap.learner is ' ', not a non-empty name",
                   "irmap.ism is '{\"gain\": 7}', not a JSON object of valid"):
        assert reason in text, (reason, text)
    assert len(text.splitlines()) == 1 + 5  # the headline, then one line per problem
    # the feature set is still looked up when other props are broken: a wrong width is in the same refusal
    text = refused(save(torch_model(5), tmp_path / "w.onnx", meta(class_prior="0")))
    assert "irmap.class_prior is '0'" in text and "input has 5 columns but feature set paper v1 has 3" in text


def test_the_robot_a_model_was_trained_for_is_read_and_one_without_it_is_refused_saying_how_to_add_it(tmp_path):
    assert load_model(save(gaussian_nb()[1], tmp_path / "k3.onnx", meta())).robot == "khepera3"
    served = load_model(save(gaussian_nb()[1], tmp_path / "epuck.onnx", meta(robot="epuck")))
    assert served.robot == served.metadata.robot == "epuck" and served.meta["irmap.robot"] == "epuck"
    assert "irmap.robot is 'two words', not a robot name" in refused(
        save(gaussian_nb()[1], tmp_path / "bad.onnx", meta(robot="two words")))
    old = save(gaussian_nb()[1], tmp_path / "old.onnx", meta(robot=None))
    text = refused(old)
    assert "metadata irmap.robot missing: the robot the model was trained for" in text
    assert "missing (has:" not in text  # the other keys are all there: only the robot's line
    # the command the message gives adds the key, and the model then loads
    command = text.split('python -c "', 1)[1].split('"', 1)[0]
    done = subprocess.run([sys.executable, "-c", command], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert load_model(old).robot == "khepera3"


def test_train_writes_the_robot_its_dataset_was_recorded_with_by_default_the_khepera3(tmp_path):
    from irmap.framework.mapping.robot import shipped_robot
    from irmap.learners_onnx.dataset import make_dataset
    from irmap.learners_onnx.train import train_model

    world = REPO / "deploy" / "worlds" / "train_square.yaml"
    k3 = make_dataset([world], duration_s=1.0, seed=0, every=4)
    ep = make_dataset([world], duration_s=6.0, seed=0, every=4, robot=shipped_robot("epuck"))
    assert "robot" not in k3.meta and ep.meta["robot"] == "epuck" and ep.ir.shape[1] == 8
    got = {}
    for name, ds in (("k3", k3), ("epuck", ep), ("described", ep)):
        if name == "described":  # a robot given as a description with a name
            ds.meta["robot"] = {"name": "epuck", "sha256": "0" * 64}
        data, rep = train_model(ds, "dt", "paper", seed=0)
        (tmp_path / "m.onnx").write_bytes(data)
        got[name] = (load_model(tmp_path / "m.onnx").robot, rep["robot"])
    assert list(got.values()) == [("khepera3", "khepera3"), ("epuck", "epuck"), ("epuck", "epuck")]


def test_every_shipped_model_names_its_robot():
    shipped = sorted((REPO / "learners_onnx" / "models").glob("*.onnx"))
    assert len(shipped) == 8
    assert {p.stem: load_model(p).robot for p in shipped} == {p.stem: "khepera3" for p in shipped}


def test_metadata_refuses_what_load_model_would_refuse():
    with pytest.raises(ValueError, match="class_prior"):
        metadata(learner="x", feature_set="paper", feature_version=1, feature_params={}, class_prior=0.0,
                 heldout_mse=0.1, dataset_sha256="a", trained_on="b")
    with pytest.raises(ValueError, match="irmap.robot"):
        metadata(learner="x", feature_set="paper", feature_version=1, feature_params={}, class_prior=0.1,
                 heldout_mse=0.1, dataset_sha256="a", trained_on="b", robot="")


# -- size and speed: what a swapped-in model must also meet (plugins/onnx_learner.py checks them) ----------------


class _Counting:
    """A served model whose predict counts its calls and the rows it was given."""

    def __init__(self, served):
        self.served, self.calls, self.rows = served, 0, []
        self.feature_set, self.feature_params, self.robot = served.feature_set, served.feature_params, served.robot

    def predict(self, x):
        self.calls += 1
        self.rows.append(len(x))
        return self.served.predict(x)


def test_step_ms_times_one_scans_cells_in_range_and_keeps_the_best_of_its_runs(tmp_path):
    from irmap.learners_onnx.contract import STEP_PROBE_RUNS, step_ms
    from irmap.learners_onnx.features import cells_in_range

    served = load_model(save(gaussian_nb()[1], tmp_path / "nb.onnx", meta()))
    n_cells = len(cells_in_range(np.zeros(3), 0.025))
    model = _Counting(served)
    ms, rows = step_ms(model, 0.025)
    assert (model.calls, rows, model.rows) == (STEP_PROBE_RUNS, n_cells, [n_cells] * STEP_PROBE_RUNS)
    assert STEP_PROBE_RUNS == 5 and ms > 0
    # a model that has taken give_up_ms in all is timed no further: a slow one costs one run, not five
    model = _Counting(served)
    step_ms(model, 0.025, give_up_ms=0.0)
    assert model.calls == 1
    coarse = _Counting(served)
    assert step_ms(coarse, 0.05)[1] == len(cells_in_range(np.zeros(3), 0.05)) < n_cells

