"""``onnx_learner``: the log-odds it sends, and real sessions over real Zenoh with a model trained here."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from irmap.plugins.onnx_learner import DEFAULT_GAIN, Config

REPO = Path(__file__).resolve().parents[2]
RES = 0.025
#: 5 simulated seconds at one scan per 16 ms control step
DURATION_S = 5.0
N_SCANS = round(DURATION_S / 0.016)


# -- config (learners_onnx/ism.py has the arithmetic's tests) --------------------------------------------------


def test_config_refuses_out_of_range_calibration(tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    assert Config(model=model).prior == "training"
    assert Config(model=model, prior=None).prior is None and Config(model=model, prior=0.2).prior == 0.2
    assert Config(model=model).dead_zone == "model" and Config(model=model, dead_zone=None).dead_zone is None
    assert Config(model=model, dead_zone=[0.05, 0.5]).dead_zone == (0.05, 0.5)
    # a swapped-in model's limits: 10 ms a scan, 16 MiB, a minute to commit
    c = Config(model=model)
    assert (c.max_step_ms, c.max_model_bytes, c.prepare_ttl_s) == (10.0, 16 * 1024 * 1024, 60.0)
    for bad in ({"gain": 0}, {"gain": 1.5}, {"prior": 1.0}, {"prior": "uniform"}, {"max_abs_logodds": 0},
                {"model": tmp_path / "missing.onnx"}, {"threads": 2}, {"dead_zone": [0.5, 0.2]},
                {"dead_zone": [0.1, 1.5]}, {"dead_zone": "none"}, {"max_step_ms": 0}, {"max_step_ms": float("inf")},
                {"max_model_bytes": 0}, {"max_model_bytes": 1.5}, {"prepare_ttl_s": -1}, {"prepare_ttl_s": float("nan")}):
        with pytest.raises(ValueError):
            Config(**{"model": model, **bad})


# -- real sessions ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """Naive Bayes on the beams features of 4 simulated seconds of the training arena (a weak model: the
    session tests check the plumbing, not the map)."""
    onnx = pytest.importorskip("onnx")
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType
    from sklearn.naive_bayes import GaussianNB

    from irmap.learners_onnx.contract import metadata
    from irmap.learners_onnx.dataset import make_dataset
    from irmap.learners_onnx.features import get_feature_set

    ds = make_dataset([REPO / "deploy/worlds/train_square.yaml"], duration_s=4.0, every=4, resolution=RES)
    fs = get_feature_set("beams", 1)
    x = fs.compute_many(ds.ir, ds.pose, ds.scan_index, ds.cells, RES, {})
    clf = GaussianNB().fit(x, ds.labels.astype(np.int64))  # skl2onnx fails on uint8 classes
    model = convert_sklearn(clf, initial_types=[("features", FloatTensorType([None, fs.n_inputs]))],
                            options={id(clf): {"zipmap": False}}, target_opset={"": 17, "ai.onnx.ml": 3})
    onnx.helper.set_model_props(model, metadata(
        learner="naive_bayes", feature_set=fs.name, feature_version=fs.version, feature_params={},
        class_prior=float(ds.labels.mean()), heldout_mse=0.1, dataset_sha256="0" * 64, trained_on="test"))
    path = tmp_path_factory.mktemp("model") / "nb.onnx"
    onnx.save(model, str(path))
    return path


def kind_env(tmp_path: Path) -> dict[str, str]:
    """The environment of a launch; declares the kind's entry point if the installed metadata predates it
    (an editable install keeps the entry points of its last `pip install -e .`)."""
    from irmap.framework.plugins import known_kinds

    env = dict(os.environ)
    if "onnx_learner" not in known_kinds():
        dist = tmp_path / "kinds" / "irmap_onnx_kind-0.dist-info"
        dist.mkdir(parents=True, exist_ok=True)
        (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: irmap-onnx-kind\nVersion: 0\n")
        (dist / "entry_points.txt").write_text('[irmap.nodes]\nonnx_learner = irmap.plugins.onnx_learner\n')
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(dist.parent), env.get("PYTHONPATH")]))
    return env


def launch(tmp_path: Path, model: Path, session: str) -> tuple[subprocess.CompletedProcess, Path]:
    manifest = tmp_path / "session.yaml"
    manifest.write_text(textwrap.dedent(f"""\
        session: {session}
        nodes:
          sim:
            kind: sim
            ends_session: true
            config: {{world: {REPO}/deploy/worlds/demo.yaml, duration_s: {DURATION_S}, seed: 1, consumers: [learned, grid]}}
          learned:
            kind: onnx_learner
            config: {{model: {json.dumps(str(model))}}}
          grid:
            kind: grid
            config: {{learners: [learned], world: {REPO}/deploy/worlds/demo.yaml}}
    """))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(out)],
                          capture_output=True, text=True, timeout=170, cwd=REPO, env=kind_env(tmp_path))
    return proc, out


def test_a_session_integrates_every_scan_with_the_files_hash(tmp_path, trained):
    from irmap.learners_onnx.contract import file_hash

    proc, out = launch(tmp_path, trained, "onnx-ok")
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans_published"] == N_SCANS
    s = m["streams"]["learned"]
    assert s["scans_integrated"] == N_SCANS and s["scans_lost"] == 0 and s["scans_duplicated"] == 0, s
    assert s["patches_rejected"] == 0 and s["cells_observed"] > 0
    want = file_hash(trained.read_bytes())
    assert s["models"] == {want: {"first_seq": 0, "last_seq": N_SCANS - 1}}
    lm = m["learners"]["learned"]
    assert lm["model"] == want and lm["scans"] == N_SCANS and lm["nonfinite_cells"] == 0
    assert 0 < lm["step_ms_median"] <= lm["step_ms_p99"]
    assert lm["prior"] == lm["class_prior"] and lm["gain"] == DEFAULT_GAIN
    assert f"learned: integrated {N_SCANS}, lost 0" in log and "Traceback" not in log


def test_a_broken_model_fails_the_launch_fast_with_the_reason_and_no_traceback(tmp_path, trained):
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(trained.read_bytes()[:200])
    proc, out = launch(tmp_path, broken, "onnx-broken")
    log = proc.stdout + proc.stderr
    assert proc.returncode == 1, log
    assert f"{broken}: not a usable irmap model" in log and "not a valid ONNX model" in log, log
    assert "learned failed (code 2)" in log and "Traceback" not in log, log
    # fast: the launcher saw the node exit, it did not wait out the 60 s for every node to be alive
    assert "session failed: learned" in log and "not alive after" not in log, log


def test_serving_imports_neither_torch_nor_sklearn(trained):
    code = textwrap.dedent(f"""\
        import sys
        import numpy as np
        import irmap.plugins.onnx_learner
        from irmap.learners_onnx.contract import load_model
        m = load_model({str(trained)!r})
        m.predict(np.zeros((3, m.n_inputs), np.float32))
        bad = sorted(k for k in sys.modules if k.split('.')[0] in ('torch', 'sklearn', 'skl2onnx', 'onnx'))
        assert not bad, bad
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stderr


def test_a_model_is_served_with_its_tuned_ism_unless_the_config_says_otherwise(tmp_path):
    """_ism_of: the model's irmap.ism, field by field overridden by the config; defaults for an untuned model."""
    from irmap.learners_onnx.ism import IsmParams
    from irmap.plugins.onnx_learner import OnnxLearnerNode

    class Model:
        ism = IsmParams(gain=0.05, max_abs_logodds=2.0, free_below=0.02, occupied_above=0.6)

    class Untuned:
        ism = None

    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")

    def ism(m, **cfg):
        node = OnnxLearnerNode.__new__(OnnxLearnerNode)
        node.config = Config(model=model, **cfg)
        return node._ism_of(m)

    assert ism(Model) == Model.ism
    assert ism(Untuned) == IsmParams()
    assert ism(Model, gain=0.3) == IsmParams(gain=0.3, max_abs_logodds=2.0, free_below=0.02, occupied_above=0.6)
    assert ism(Model, dead_zone=None) == IsmParams(gain=0.05, max_abs_logodds=2.0)
    assert ism(Untuned, dead_zone=[0.1, 0.5], max_abs_logodds=3.0) == IsmParams(
        max_abs_logodds=3.0, free_below=0.1, occupied_above=0.5)
