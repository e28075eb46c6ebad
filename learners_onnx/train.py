"""``irmap train``: fit a learned inverse sensor model and export it as ONNX (the paper's section IV-A, Table 2).

    irmap train --learner nn --data data.npz --features paper --seed 0 --out nn.onnx

Features come from :mod:`learners_onnx.features` (fit on the training split
only); the held-out split is 20 % of the *scans* (a scan's cells stay
together: neighbouring cells of one scan are near-duplicates), seeded. The
learners are the paper's four:

- ``nb``: naive Bayes over binned inputs (each input cut in 16 quantile bins,
  P(bin | class) counted with Laplace smoothing): the class-conditional
  densities here are far from Gaussian (a distance to the nearest sensor is
  bounded and skewed, a reading spans three decades), and Gaussian NB scored
  worse than the class prior alone (held-out MSE 0.1338 against 0.1259 on
  the paper's dataset; binned: 0.1148);
- ``dt``: a decision tree, depth and leaf size limited so that its leaves hold
  probabilities, not 0/1;
- ``ada``: AdaBoost (SAMME) of shallow trees, few of them (served per scan in
  well under 5 ms), followed by Platt scaling: SAMME's two-class
  probability is ``sigmoid(2 f)`` with ``f`` the normalised vote in [-1, 1],
  so it never leaves [0.12, 0.88] and, on data that is 90 % free, scores
  worse than the class prior alone; ``sigmoid(a logit(p) + b)``, ``a, b``
  fitted on the training split (two numbers, appended to the ONNX graph),
  makes it a probability again; the graph is then fused into one tree
  ensemble (:mod:`learners_onnx.samme`: the same probabilities, ~6x faster);
- ``nn``: an MLP ``n_inputs-32-32-2`` (``--hidden`` sets the widths) with the training set's mean and standard
  deviation built in as its first layer, Adam, seeded, one thread.

The held-out MSE is that of P(occupied) against the 0/1 label (Table 2's first
column), measured on the exported model through ONNX Runtime: what is served.
The file follows :mod:`learners_onnx.contract` (input ``features``, output
``probabilities`` [N, 2], ``irmap.*`` metadata). torch and scikit-learn are
imported inside the functions that need them: they are the ``train`` extra.

Same data and seed give the same bytes (tests/learners_onnx/test_train.py
checks it for every learner).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np

from irmap.framework.errors import IrmapError, ManifestError
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import DEFAULT_ROBOT, shipped_robot
from irmap.learners_onnx.dataset import Dataset, run_standalone
from irmap.learners_onnx.features import FEATURE_SETS, FeatureSet, get_feature_set

LEARNERS = ("nb", "dt", "ada", "nn")
#: Share of scans held out for the MSE.
HELDOUT = 0.2
#: ONNX opset written (onnxruntime 1.32 reads up to 23; 17 is what both exporters do well).
OPSET = 17
#: Naive Bayes: quantile bins per input, rows sampled to place the bin edges, Laplace smoothing.
NB_BINS = 16
NB_BIN_SAMPLE = 200_000
NB_ALPHA = 1.0
#: Decision tree: deep enough for the geometry, leaves big enough to be probabilities.
DT_MAX_DEPTH = 10
DT_MIN_LEAF = 100
#: AdaBoost: trees of depth 3, 30 rounds (served in ~0.1 ms per scan); at most
#: this many training rows (a seeded sample: a depth-3 tree takes ~2 s per
#: million rows on the build machine, and AdaBoost fits one per round).
ADA_DEPTH = 3
ADA_ROUNDS = 30
ADA_MAX_ROWS = 300_000
#: Platt scaling clips probabilities to [eps, 1 - eps] before the logit.
PLATT_EPS = 1e-6
#: MLP: hidden widths, epochs, batch size, Adam's learning rate.
NN_HIDDEN = (32, 32)
NN_EPOCHS = 6
NN_BATCH = 512
NN_LR = 2e-3


class TrainError(IrmapError):
    """Training cannot run on what it was given."""


def split_scans(n_scans: int, seed: int, heldout: float = HELDOUT) -> np.ndarray:
    """Boolean mask over scans: True = held out. Seeded; at least one scan on each side when possible."""
    rng = np.random.default_rng(seed)
    n_test = min(max(int(round(heldout * n_scans)), 1), max(n_scans - 1, 0))
    mask = np.zeros(n_scans, bool)
    mask[rng.permutation(n_scans)[:n_test]] = True
    return mask


def _fit_sklearn(learner: str, x: np.ndarray, y: np.ndarray, seed: int):
    if learner == "nb":
        from sklearn.naive_bayes import MultinomialNB
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import KBinsDiscretizer

        # categorical naive Bayes: each input in NB_BINS quantile bins, one-hot;
        # multinomial NB on one-hot bins is exactly P(class) prod_k P(bin_k | class)
        model = make_pipeline(
            KBinsDiscretizer(n_bins=NB_BINS, encode="onehot-dense", strategy="quantile",
                             subsample=NB_BIN_SAMPLE, random_state=seed),
            MultinomialNB(alpha=NB_ALPHA))
    elif learner == "dt":
        from sklearn.tree import DecisionTreeClassifier

        model = DecisionTreeClassifier(max_depth=DT_MAX_DEPTH, min_samples_leaf=DT_MIN_LEAF, random_state=seed)
    else:
        from sklearn.ensemble import AdaBoostClassifier
        from sklearn.tree import DecisionTreeClassifier

        model = AdaBoostClassifier(DecisionTreeClassifier(max_depth=ADA_DEPTH, random_state=seed),
                                   n_estimators=ADA_ROUNDS, random_state=seed)
    model.fit(x, y)
    return model


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), PLATT_EPS, 1 - PLATT_EPS)
    return np.log(p) - np.log1p(-p)


def fit_platt(p1: np.ndarray, y: np.ndarray, iters: int = 50) -> tuple[float, float]:
    """``a, b`` maximising the likelihood of ``y`` under ``sigmoid(a logit(p1) + b)`` (Newton's method)."""
    z, y = _logit(p1), np.asarray(y, np.float64)
    w = np.array([1.0, 0.0])
    design = np.column_stack([z, np.ones_like(z)])
    for _ in range(iters):
        q = 1.0 / (1.0 + np.exp(-(design @ w)))
        grad = design.T @ (q - y)
        hess = (design * (q * (1 - q))[:, None]).T @ design + 1e-9 * np.eye(2)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return float(w[0]), float(w[1])


class _Platt:
    """A classifier's probabilities through ``sigmoid(a logit(p) + b)``: in numpy and as ONNX nodes."""

    def __init__(self, model, a: float, b: float):
        self.model, self.a, self.b = model, a, b

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        q = 1.0 / (1.0 + np.exp(-(self.a * _logit(self.model.predict_proba(x)[:, 1]) + self.b)))
        return np.column_stack([1 - q, q])

    def append(self, data: bytes) -> bytes:
        import onnx
        from onnx import TensorProto, helper, numpy_helper

        m = onnx.load_from_string(data)
        g = m.graph
        for node in g.node:
            node.input[:] = ["raw_probabilities" if o == "probabilities" else o for o in node.input]
            node.output[:] = ["raw_probabilities" if o == "probabilities" else o for o in node.output]
        consts = {"platt_col": np.array([1], np.int64), "platt_lo": np.array(PLATT_EPS, np.float32),
                  "platt_hi": np.array(1 - PLATT_EPS, np.float32), "platt_one": np.array(1.0, np.float32),
                  "platt_a": np.array(self.a, np.float32), "platt_b": np.array(self.b, np.float32)}
        g.initializer.extend(numpy_helper.from_array(v, k) for k, v in consts.items())
        g.node.extend([
            helper.make_node("Gather", ["raw_probabilities", "platt_col"], ["platt_p"], axis=1),
            helper.make_node("Clip", ["platt_p", "platt_lo", "platt_hi"], ["platt_pc"]),
            helper.make_node("Sub", ["platt_one", "platt_pc"], ["platt_q"]),
            helper.make_node("Log", ["platt_pc"], ["platt_lp"]),
            helper.make_node("Log", ["platt_q"], ["platt_lq"]),
            helper.make_node("Sub", ["platt_lp", "platt_lq"], ["platt_logit"]),
            helper.make_node("Mul", ["platt_logit", "platt_a"], ["platt_az"]),
            helper.make_node("Add", ["platt_az", "platt_b"], ["platt_s"]),
            helper.make_node("Sigmoid", ["platt_s"], ["platt_occ"]),
            helper.make_node("Sub", ["platt_one", "platt_occ"], ["platt_free"]),
            helper.make_node("Concat", ["platt_free", "platt_occ"], ["probabilities"], axis=1),
        ])
        for out in g.output:
            if out.name == "probabilities":
                out.CopyFrom(helper.make_tensor_value_info("probabilities", TensorProto.FLOAT, ["N", 2]))
        onnx.checker.check_model(m)
        return m.SerializeToString()


def _final(model):
    """The classifier at the end of a pipeline (the model itself otherwise): where skl2onnx's options go."""
    steps = getattr(model, "steps", None)
    return steps[-1][1] if steps else model


def _export_sklearn(model, n_inputs: int) -> bytes:
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType

    onx = convert_sklearn(model, initial_types=[("features", FloatTensorType([None, n_inputs]))],
                          options={id(_final(model)): {"zipmap": False}}, target_opset=OPSET)
    return onx.SerializeToString()


def _fit_nn(x: np.ndarray, y: np.ndarray, seed: int, epochs: int, progress: bool, hidden: tuple[int, ...] = NN_HIDDEN):
    import torch
    from torch import nn
    from tqdm import tqdm

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    mean = x.mean(0, dtype=np.float64)
    std = x.std(0, dtype=np.float64)
    std[std < 1e-9] = 1.0

    class MLP(nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
            self.register_buffer("scale", torch.tensor(1.0 / std, dtype=torch.float32))
            dims = (x.shape[1], *hidden)
            layers: list[nn.Module] = []
            for a, b in zip(dims[:-1], dims[1:]):
                layers += [nn.Linear(a, b), nn.ReLU()]
            self.body = nn.Sequential(*layers, nn.Linear(dims[-1], 2))

        def forward(self, f):  # logits
            return self.body((f - self.mean) * self.scale)

    model = MLP()
    opt = torch.optim.Adam(model.parameters(), lr=NN_LR)
    loss_fn = nn.CrossEntropyLoss()
    xt, yt = torch.from_numpy(np.ascontiguousarray(x, np.float32)), torch.from_numpy(y.astype(np.int64))
    gen = torch.Generator().manual_seed(seed)
    bar = tqdm(range(epochs), desc="nn", unit="epoch", disable=not progress)
    for _ in bar:
        order = torch.randperm(len(xt), generator=gen)
        total = 0.0
        for a in range(0, len(xt), NN_BATCH):
            idx = order[a:a + NN_BATCH]
            opt.zero_grad()
            loss = loss_fn(model(xt[idx]), yt[idx])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        bar.set_postfix(loss=f"{total / max(len(xt), 1):.4f}")
    model.eval()
    return model


class _Probabilities:
    """The torch model with a softmax: what is exported, and the reference its ONNX is compared with."""

    def __init__(self, model):
        import torch

        class Wrap(torch.nn.Module):
            def __init__(self, m):
                super().__init__()
                self.m = m

            def forward(self, features):
                return torch.softmax(self.m(features), dim=1)

        self.module = Wrap(model).eval()

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.module(torch.from_numpy(np.ascontiguousarray(x, np.float32))).numpy()

    def export(self, n_inputs: int) -> bytes:
        import io
        import warnings

        import torch

        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            # dynamo=False: the torch.export-based exporter needs onnxscript, not a dependency here.
            torch.onnx.export(self.module, (torch.zeros(2, n_inputs),), buf, input_names=["features"],
                              output_names=["probabilities"], opset_version=OPSET, dynamo=False,
                              dynamic_axes={"features": {0: "N"}, "probabilities": {0: "N"}})
        return buf.getvalue()


def onnx_session(data: bytes):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])


def onnx_proba(session, x: np.ndarray, batch: int = 1 << 16) -> np.ndarray:
    """``probabilities`` of an ONNX Runtime session, in batches."""
    out = [session.run(["probabilities"], {"features": np.ascontiguousarray(x[a:a + batch], np.float32)})[0]
           for a in range(0, len(x), batch)]
    return np.concatenate(out) if out else np.zeros((0, 2), np.float32)


def canonical_opsets(model) -> None:
    """The operator sets a model imports, in domain order. skl2onnx lists them in the order of a set of
    strings, which Python's per-process string hashing shuffles: the same model came out in two byte
    orders from two ``make models`` runs (issue #13)."""
    ops = sorted(model.opset_import, key=lambda o: (o.domain, o.version))
    del model.opset_import[:]
    model.opset_import.extend(ops)


def _with_metadata(data: bytes, props: dict[str, str], name: str,
                   doc: str = "irmap learned inverse sensor model (learners_onnx.train)") -> bytes:
    import onnx

    model = onnx.load_from_string(data)
    model.graph.name = f"irmap_{name}"  # skl2onnx names the graph with a random uuid
    canonical_opsets(model)
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, props)
    model.doc_string = doc
    return model.SerializeToString()


def dataset_robot(dataset: Dataset) -> str:
    """The robot a dataset was recorded with (its ``robot``: a name or a description with one), else the default."""
    robot = dataset.meta.get("robot")
    if isinstance(robot, dict):
        robot = robot.get("name")
    return str(robot) if robot else DEFAULT_ROBOT


def train_model(dataset: Dataset, learner: str, feature_set: str | FeatureSet = "paper", seed: int = 0, *,
                epochs: int = NN_EPOCHS, hidden: tuple[int, ...] = NN_HIDDEN, dataset_sha256: str | None = None,
                learner_name: str | None = None, progress: bool = False) -> tuple[bytes, dict]:
    """Train ``learner`` on ``dataset``; returns the ONNX file's bytes and a report.

    The report holds the numbers (``heldout_mse``, ``class_prior``, sizes, ...)
    and, for tests, ``predict_proba`` (the native model's, sklearn or torch),
    ``features`` (the held-out inputs) and ``feature_params``.
    ``dataset_sha256`` defaults to the sha256 of ``dataset.to_bytes()`` (the
    bytes ``irmap dataset`` writes).
    """
    from irmap.learners_onnx.contract import metadata

    if learner not in LEARNERS:
        raise TrainError(f"unknown learner {learner!r} (known: {', '.join(LEARNERS)})")
    fs = feature_set if isinstance(feature_set, FeatureSet) else FEATURE_SETS.get(feature_set)
    if fs is None:
        raise TrainError(f"unknown feature set {feature_set!r} (known: {', '.join(FEATURE_SETS)})")
    res = float(dataset.meta.get("resolution", PAPER_RESOLUTION))
    test_scans = split_scans(dataset.n_scans, seed)
    test = test_scans[dataset.scan_index]
    train = ~test
    y = dataset.labels.astype(np.int64)
    if len(np.unique(y[train])) < 2:
        raise TrainError("the training split holds one class only: record a longer dataset")
    try:  # the features read the sensors of the robot that recorded the dataset
        robot = shipped_robot(dataset_robot(dataset))
    except ManifestError as exc:
        raise TrainError(f"the dataset was recorded with robot {dataset_robot(dataset)!r}, which irmap does not ship",
                         exc.problems) from None
    params = fs.fit(dataset.ir, dataset.pose, dataset.scan_index[train], dataset.cells[train], y[train], res, robot)
    x = fs.compute_many(dataset.ir, dataset.pose, dataset.scan_index, dataset.cells, res, params, robot)
    x_train, y_train, x_test, y_test = x[train], y[train], x[test], y[test]

    if learner == "nn":
        native = _Probabilities(_fit_nn(x_train, y_train, seed, epochs, progress, tuple(hidden)))
        raw = native.export(fs.n_inputs)
        predict_proba = native.predict_proba
    else:
        xs, ys = x_train, y_train
        if learner == "ada" and len(ys) > ADA_MAX_ROWS:
            pick = np.sort(np.random.default_rng(seed).choice(len(ys), ADA_MAX_ROWS, replace=False))
            xs, ys = xs[pick], ys[pick]
        model = _fit_sklearn(learner, xs, ys, seed)
        raw = _export_sklearn(model, fs.n_inputs)
        if learner == "ada":
            from irmap.learners_onnx.samme import fuse_samme

            model = _Platt(model, *fit_platt(model.predict_proba(xs)[:, 1], ys))
            raw = fuse_samme(model.append(raw))  # one tree ensemble: the same probabilities, ~6x faster
        predict_proba = model.predict_proba

    p_test = onnx_proba(onnx_session(raw), x_test)[:, 1].astype(np.float64)
    mse = float(np.mean((p_test - y_test) ** 2)) if len(y_test) else float("nan")
    prior = float(y_train.mean())
    trained_on = ",".join(w["name"] for w in dataset.meta.get("worlds", []))
    robot = dataset_robot(dataset)
    sha = dataset_sha256 or hashlib.sha256(dataset.to_bytes()).hexdigest()
    name = learner_name or learner
    data = _with_metadata(raw, metadata(learner=name, feature_set=fs.name, feature_version=fs.version,
                                        feature_params=params, class_prior=prior, heldout_mse=mse,
                                        dataset_sha256=sha, trained_on=trained_on, robot=robot), name)
    report = {
        "learner": name, "feature_set": fs.name, "feature_version": fs.version, "feature_params": params,
        "class_prior": prior, "heldout_mse": mse, "prior_mse": float(np.mean((prior - y_test) ** 2)),
        "n_train": int(train.sum()), "n_test": int(test.sum()), "n_scans_test": int(test_scans.sum()),
        "trained_on": trained_on, "robot": robot, "dataset_sha256": sha, "seed": int(seed), "bytes": len(data),
        "predict_proba": predict_proba, "features": x_test,
    }
    return data, report


def serve_ms_per_scan(data: bytes, n_cells: int, n_inputs: int, repeat: int = 200) -> float:
    """Median ONNX Runtime time (ms) of one scan of ``n_cells`` rows, one thread."""
    import time

    sess = onnx_session(data)
    x = np.random.default_rng(0).standard_normal((n_cells, n_inputs)).astype(np.float32)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        sess.run(["probabilities"], {"features": x})
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def cmd_train(args: argparse.Namespace) -> int:
    if not args.data.is_file():
        raise TrainError(f"dataset {args.data} does not exist (make one with `irmap dataset`)")
    from irmap.framework.progress import enabled

    raw = args.data.read_bytes()
    ds = Dataset.load(args.data)
    data, rep = train_model(ds, args.learner, args.features, args.seed, epochs=args.epochs, hidden=args.hidden,
                            dataset_sha256=hashlib.sha256(raw).hexdigest(), learner_name=args.name,
                            progress=enabled(args.quiet))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(data)
    ms = serve_ms_per_scan(data, int(round(len(ds.labels) / max(ds.n_scans, 1))), get_feature_set(
        rep["feature_set"], rep["feature_version"]).n_inputs)
    print(f"{args.out}: {rep['learner']} on {rep['feature_set']} v{rep['feature_version']} features, "
          f"{rep['n_train']} train / {rep['n_test']} held-out cells; held-out MSE {rep['heldout_mse']:.4f} "
          f"(class prior {rep['class_prior']:.4f} alone: {rep['prior_mse']:.4f}); {rep['bytes']} bytes; "
          f"serves a scan in {ms:.3f} ms")
    if args.report:
        keep = {k: v for k, v in rep.items() if k not in ("predict_proba", "features")}
        keep["serve_ms_per_scan"] = ms
        args.report.write_text(json.dumps(keep, indent=2, sort_keys=True) + "\n")
    return 0


def _widths(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give widths as integers separated by commas, e.g. 64,64") from None
    if not widths or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: every width must be at least 1")
    return widths


TRAIN_DESCRIPTION = f"""\
Fit one learned inverse sensor model on a dataset written by irmap dataset
and export it as an ONNX file that the onnx_learner node serves (the paper's
section IV-A, Table 2). The learners are the paper's four: nb (naive Bayes
over binned inputs), dt (a decision tree), ada (AdaBoost of shallow trees,
Platt-scaled) and nn (an MLP with the training set's normalisation built in).
Features are those of --features, fitted on the training split only; {HELDOUT:.0%}
of the scans are held out, seeded, for the held-out MSE, which is measured on
the exported model through ONNX Runtime. The same data and seed write the
same bytes."""

TRAIN_EPILOG = """\
examples:
  irmap train --learner nn --data data.npz --features paper --seed 0 --out nn.onnx
  irmap train --learner dt --data data.npz --features beams --name dt_plus --out dt_plus.onnx --report dt_plus.json

Needs the training stack (the train extra). nn shows a progress bar, on a terminal only.
The file follows the learner contract (learners_onnx/contract.py).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a learned inverse sensor model and export it as ONNX",
                       description=TRAIN_DESCRIPTION, epilog=TRAIN_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--learner", choices=LEARNERS, required=True, help="which learner to fit")
    p.add_argument("--data", type=Path, required=True, help="npz written by `irmap dataset`")
    p.add_argument("--features", default="paper", choices=sorted(FEATURE_SETS), help="feature set (default paper)")
    p.add_argument("--seed", type=int, default=0, help="split and training seed (default 0)")
    p.add_argument("--epochs", type=int, default=NN_EPOCHS, help=f"nn only: epochs (default {NN_EPOCHS})")
    p.add_argument("--hidden", type=_widths, default=NN_HIDDEN, metavar="W,W",
                   help=f"nn only: hidden layer widths (default {','.join(map(str, NN_HIDDEN))})")
    p.add_argument("--name", help="irmap.learner written in the file (default: --learner), e.g. nn_plus")
    p.add_argument("--report", type=Path, help="also write the report as JSON")
    p.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    p.set_defaults(func=cmd_train)  # --quiet: every command has it (irmap.framework.progress.add_quiet)


if __name__ == "__main__":
    raise SystemExit(run_standalone(register, None))
