"""The learner contract: what an ``.onnx`` file must be for the ``onnx_learner`` node to serve it.

A trainer (``learners_onnx/train.py``) writes files to this contract; the node
loads them with :func:`load_model`, which checks *all* of it at load, so a
model that does not fit is refused before the node starts, with a
:class:`~framework.errors.ModelError` that names the file, every problem and
what to do, never at the first scan (pluggy's rule for plugins, applied to
models).

The contract, version ``"1"``:

* **Input**: exactly one, named ``features``, ``float32``, shape
  ``[N, n_inputs]`` with a dynamic batch dimension ``N`` (one row per cell in
  range; N changes with every scan), ``n_inputs`` equal to
  ``len(feature_set.input_names)``.
* **Output**: one named ``probabilities``, ``float32``, ``[N, 2]``; column 1
  is P(occupied | features), column 0 P(free). Other outputs (skl2onnx's
  ``label``) may exist and are never computed.
* **Metadata props** (:data:`META_KEYS`, all strings as ONNX stores them;
  :func:`metadata` builds them, :class:`ModelMetadata` reads them, every
  problem at once): ``irmap.version`` (``"1"``),
  ``irmap.learner`` (e.g. ``naive_bayes``), ``irmap.feature_set`` and
  ``irmap.feature_version`` (an int: the :mod:`learners_onnx.features` set
  that computes the inputs), ``irmap.feature_params`` (a JSON object given
  to ``FeatureSet.compute``), ``irmap.class_prior`` (the share of occupied
  rows in the training set, in (0, 1): the node needs it to turn the
  classifier's posterior into an inverse sensor model, see
  :mod:`plugins.onnx_learner`), ``irmap.heldout_mse`` (a float),
  ``irmap.dataset_sha256`` and ``irmap.trained_on`` (provenance strings),
  ``irmap.robot`` (the robot the model was trained for: a robot
  description's ``name``, e.g. ``khepera3``; the node compares it with the
  robot of the scans it serves, :attr:`ServedModel.robot`); optionally
  ``irmap.ism`` (:data:`ISM_KEY`), a JSON object with the parameters of
  :func:`learners_onnx.ism.scan_logodds` fitted for this model by ``irmap
  tune`` (``gain``, ``max_abs_logodds``, ``free_below``, ``occupied_above``,
  and provenance such as ``tuned_on``): the node serves the model with them
  unless its config says otherwise.
* **Behaviour**: one test inference at load, on zero rows and on features the
  feature set computes for a synthetic scan, must return finite probabilities
  in [0, 1] whose rows sum to 1.
* **Size and speed, for a model swapped into a running node**: at most
  :data:`MAX_MODEL_BYTES` (the node's ``max_model_bytes``, ``irmap swap
  --max-bytes``), and one scan's step (features + inference on the cells in
  range of a synthetic scan, :func:`step_ms`) within the node's
  ``max_step_ms``. A valid model can still be too slow to serve: a 57 MB one
  at 2.7 s a scan brought the simulator to 0.3 scans/s (irmap issue 9).

Serving needs ONNX Runtime and numpy only: no torch, no scikit-learn, not even
the ``onnx`` package (metadata is read through ONNX Runtime).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, TypeAdapter, ValidationError

from irmap.framework.errors import ModelError
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import DEFAULT_ROBOT, RobotName
from irmap.learners_onnx.ism import IsmParams

#: The contract version this module reads and :func:`metadata` writes.
CONTRACT_VERSION = "1"
INPUT_NAME = "features"
OUTPUT_NAME = "probabilities"
#: The robot the model was trained for (a robot description's ``name``): the node compares it with the scans'.
ROBOT_KEY = "irmap.robot"
META_KEYS = (
    "irmap.version",
    "irmap.learner",
    "irmap.feature_set",
    "irmap.feature_version",
    "irmap.feature_params",
    "irmap.class_prior",
    "irmap.heldout_mse",
    "irmap.dataset_sha256",
    "irmap.trained_on",
    ROBOT_KEY,
)
#: Optional: the fitted inverse-sensor-model parameters (learners_onnx/tune.py).
ISM_KEY = "irmap.ism"
#: Rows of a test inference may sum to 1 within this (float32 softmax and
#: tree-ensemble normalisations are off by a few ulps, never by 1e-3).
SUM_TOLERANCE = 1e-3
#: Probabilities may leave [0, 1] by this much (float32 rounding).
RANGE_TOLERANCE = 1e-6
#: One IR reading of each range band (raw values of the lookup table at about
#: 0, 2.7, 5, 7.7, 10, 15, 25, 35 and 45 cm, ../shared/khepera3.md): a
#: synthetic scan that sees a near wall on one side and nothing on the other.
_PROBE_IR = np.array([3983, 1426, 420, 138, 60, 23, 11, 10, 7], dtype=np.float32)
#: Computed rows of the test inference (evenly picked among the cells in range).
_PROBE_ROWS = 64
#: The largest model file a running node takes by swap, by default (bytes). The
#: shipped models are 5 to 66 kB and an MLP of a million weights is 4 MB; a
#: file of tens of MB is not a model of nine IR readings, and it travels whole
#: in one query and is held in memory by the node and the sender.
MAX_MODEL_BYTES = 16 * 1024 * 1024
#: Timed runs of :func:`step_ms`; the best one is the figure (the model's own
#: cost: on a shared machine a run can be slowed by a neighbour, never sped up).
STEP_PROBE_RUNS = 5
_FIX = "export it again with `irmap train`"


def metadata(*, learner: str, feature_set: str, feature_version: int, feature_params: dict[str, Any],
             class_prior: float, heldout_mse: float, dataset_sha256: str, trained_on: str,
             robot: str = DEFAULT_ROBOT) -> dict[str, str]:
    """The metadata props of a model file, as strings (``onnx.helper.set_model_props(model, metadata(...))``).

    Checked like :func:`load_model` checks them (except that the feature set is
    not looked up), so a trainer cannot write a file the node would refuse for
    its metadata.
    """
    props = {
        "irmap.version": CONTRACT_VERSION,
        "irmap.learner": str(learner),
        "irmap.feature_set": str(feature_set),
        "irmap.feature_version": str(int(feature_version)),
        "irmap.feature_params": json.dumps(feature_params, sort_keys=True),
        "irmap.class_prior": repr(float(class_prior)),
        "irmap.heldout_mse": repr(float(heldout_mse)),
        "irmap.dataset_sha256": str(dataset_sha256),
        "irmap.trained_on": str(trained_on),
        ROBOT_KEY: str(robot),
    }
    _, problems = parse_metadata(props)
    if problems:
        raise ValueError("invalid irmap metadata: " + "; ".join(problems))
    return props


# -- the metadata props, typed: one pydantic model ---------------------------------------------------------------
#
# ONNX stores every prop as a string. Each field parses its string (a
# BeforeValidator) and says in its error what it wants, so that one
# validation reports every key that is wrong or missing, not the first.


def _parsing(parse, want: str) -> BeforeValidator:
    """A validator that parses a prop's string with ``parse``; its error is the whole reason (``not <want>``)."""

    def check(raw: Any) -> Any:
        if not isinstance(raw, str):
            raise ValueError(f"not a string but a {type(raw).__name__}, so not {want}")
        try:
            return parse(raw)
        except (ValueError, TypeError):
            raise ValueError(f"not {want}") from None

    return BeforeValidator(check)


def _text(s: str) -> str:
    if not s.strip():
        raise ValueError
    return s


def _integer(s: str) -> int:
    if not s.strip().lstrip("-").isdigit():  # int("1.0") fails, int(" 1") would pass
        raise ValueError
    return int(s)


def _object(s: str) -> dict:
    v = json.loads(s)
    if not isinstance(v, dict):
        raise ValueError
    return v


def _real(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise ValueError
    return v


def _prior(s: str) -> float:
    v = _real(s)
    if not 0.0 < v < 1.0:
        raise ValueError
    return v


def _robot(s: str) -> str:
    try:
        _ROBOT_NAME.validate_python(s)
    except ValidationError:
        raise ValueError from None
    return s


def _version(raw: Any) -> str:
    if raw != CONTRACT_VERSION:
        raise ValueError(f"this irmap reads {CONTRACT_VERSION!r}: {_FIX} of this version")
    return raw


def ism_params(s: str) -> IsmParams:
    """The :class:`~learners_onnx.ism.IsmParams` in an ``irmap.ism`` prop (provenance keys are kept in the prop only)."""
    v = json.loads(s)
    if not isinstance(v, dict):
        raise ValueError
    fields = {k: v[k] for k in ("gain", "max_abs_logodds", "free_below", "occupied_above") if k in v}
    for x in fields.values():  # JSON true is an int to Python, and "Infinity" parses: neither is a parameter
        if x is not None and (isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)):
            raise ValueError
    return IsmParams(**fields)


_ROBOT_NAME = TypeAdapter(RobotName)


class FeatureSetRef(BaseModel):
    """The two props that name a model's feature set.

    Read on their own too (:func:`load_model`): a model whose other metadata is
    broken still has its input checked against the feature set it names, so
    that one refusal lists every problem.
    """

    model_config = ConfigDict(extra="ignore", frozen=True)

    feature_set: Annotated[str, _parsing(_text, "a non-empty feature set name"), Field(alias="irmap.feature_set")]
    feature_version: Annotated[int, _parsing(_integer, "an integer"), Field(alias="irmap.feature_version")]


class ModelMetadata(FeatureSetRef):
    """The ``irmap.*`` metadata props of a model file, typed (:func:`parse_metadata` builds it from the strings).

    Each field's alias is its prop's key (:data:`META_KEYS`, :data:`ISM_KEY`).
    Props other than these (an exporter's own) are ignored.
    """

    version: Annotated[str, BeforeValidator(_version), Field(alias="irmap.version")]
    learner: Annotated[str, _parsing(_text, "a non-empty name"), Field(alias="irmap.learner")]
    feature_params: Annotated[dict[str, Any], _parsing(_object, "a JSON object"), Field(alias="irmap.feature_params")]
    #: the share of occupied rows in the training set: the node turns the posterior into an ISM with it
    class_prior: Annotated[float, _parsing(_prior, "a float in (0, 1) (the share of occupied training rows)"),
                           Field(alias="irmap.class_prior")]
    heldout_mse: Annotated[float, _parsing(_real, "a finite float"), Field(alias="irmap.heldout_mse")]
    dataset_sha256: Annotated[str, _parsing(_text, "a non-empty string"), Field(alias="irmap.dataset_sha256")]
    trained_on: Annotated[str, _parsing(_text, "a non-empty string"), Field(alias="irmap.trained_on")]
    #: the robot the model was trained for: a robot description's ``name`` (deploy/robots/), e.g. ``khepera3``
    robot: Annotated[str, _parsing(_robot, "a robot name (a robot description's name, e.g. "
                                           f"{DEFAULT_ROBOT!r}: a letter, then letters, digits, _ or -)"),
                     Field(alias=ROBOT_KEY)]
    #: the parameters ``irmap tune`` fitted for this model (None: never tuned)
    ism: Annotated[IsmParams | None, _parsing(ism_params, "a JSON object of valid learners_onnx.ism.IsmParams "
                                                          "fields (gain, max_abs_logodds, free_below, "
                                                          "occupied_above): tune the model again with `irmap tune`"),
                   Field(alias=ISM_KEY)] = None


def _add_robot(where: str) -> str:
    """How to give a model file without ``irmap.robot`` the key, without retraining it."""
    return (f"metadata {ROBOT_KEY} missing: the robot the model was trained for (a robot description's name, "
            f"e.g. {DEFAULT_ROBOT!r}, the robot of every irmap dataset recorded before the key existed); add it "
            f"to the file without retraining (the onnx package, irmap's train extra): python -c \"import onnx; m = onnx.load({where!r}); "
            f"m.metadata_props.add(key={ROBOT_KEY!r}, value={DEFAULT_ROBOT!r}); onnx.save(m, {where!r})\", "
            f"or {_FIX}")


def parse_metadata(props: dict[str, str], where: str | Path = "MODEL.onnx") -> tuple[ModelMetadata | None, list[str]]:
    """The typed ``irmap.*`` props and the problems found (every one, not the first); None when there is one.

    ``where`` is the model file, for the messages that say how to mend it.
    """
    try:
        return ModelMetadata.model_validate(props), []
    except ValidationError as exc:
        errors = exc.errors()
    missing = sorted((str(e["loc"][0]) for e in errors if e["type"] == "missing"), key=META_KEYS.index)
    problems = []
    others = [k for k in missing if k != ROBOT_KEY]
    if others:
        problems.append(f"metadata {', '.join(others)} missing (has: {', '.join(sorted(props)) or 'none'}): "
                        f"write every key of learners_onnx.contract.metadata() when exporting, or {_FIX}")
    if ROBOT_KEY in missing:
        problems.append(_add_robot(str(where)))
    for e in errors:
        if e["type"] != "missing":
            key = str(e["loc"][0])
            reason = e["ctx"]["error"] if "ctx" in e and "error" in e["ctx"] else e["msg"]
            problems.append(f"metadata {key} is {props.get(key)!r}, {reason}")
    return None, problems


def file_hash(data: bytes) -> str:
    """The model hash patches carry: the first 16 hex digits of the file's sha256."""
    return hashlib.sha256(data).hexdigest()[:16]


class ServedModel:
    """A loaded model that fits the contract. Built by :func:`load_model` only.

    ``meta`` holds every metadata prop as stored (strings), ``metadata`` the
    typed ``irmap.*`` ones (:class:`ModelMetadata`), and the ones a server
    uses are attributes. ``feature_set`` is the
    :class:`learners_onnx.features.FeatureSet` that computes the model's inputs.
    """

    def __init__(self, *, path: Path, hash: str, session: Any, meta: dict[str, str], metadata: ModelMetadata,
                 feature_set: Any):
        self.path = path
        self.hash = hash
        self.meta = meta
        self.metadata = metadata
        self.learner: str = metadata.learner
        #: the robot the model was trained for (``irmap.robot``), e.g. ``khepera3``: a robot description's name
        self.robot: str = metadata.robot
        self.feature_set = feature_set
        self.feature_params: dict[str, Any] = metadata.feature_params
        self.class_prior: float = metadata.class_prior
        self.heldout_mse: float = metadata.heldout_mse
        #: the parameters ``irmap tune`` fitted for this model (None: never tuned)
        self.ism: IsmParams | None = metadata.ism
        self.n_inputs = len(feature_set.input_names)
        self._session = session

    def predict(self, features: np.ndarray) -> np.ndarray:
        """P(occupied), float32[N], for float32[N, n_inputs] features: one ``session.run``."""
        x = np.ascontiguousarray(features, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_inputs:
            raise ValueError(f"features of shape {x.shape}, the model takes [N, {self.n_inputs}]")
        if not len(x):
            return np.zeros(0, np.float32)
        (probs,) = self._session.run([OUTPUT_NAME], {INPUT_NAME: x})
        return np.ascontiguousarray(probs[:, 1], dtype=np.float32)

    def __repr__(self) -> str:
        return (f"ServedModel({str(self.path)!r}, hash={self.hash}, learner={self.learner}, "
                f"features={self.feature_set.name} v{self.feature_set.version})")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _dims(shape) -> str:
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def _check_signature(session, n_inputs: int | None, fs_label: str, fs_columns: str) -> list[str]:
    """Problems of the graph's inputs and outputs (n_inputs None: the feature set is unknown)."""
    problems: list[str] = []
    inputs = session.get_inputs()
    if len(inputs) != 1 or inputs[0].name != INPUT_NAME:
        names = ", ".join(repr(i.name) for i in inputs) or "none"
        problems.append(f"inputs are {names}; the contract wants exactly one named {INPUT_NAME!r}: export with "
                        f"input_names=[{INPUT_NAME!r}] (torch) or initial_types=[({INPUT_NAME!r}, ...)] (skl2onnx)")
    else:
        inp = inputs[0]
        if inp.type != "tensor(float)":
            problems.append(f"input {INPUT_NAME!r} is {inp.type}, the contract wants tensor(float) (float32)")
        shape = list(inp.shape)
        if len(shape) != 2:
            problems.append(f"input {INPUT_NAME!r} has shape {_dims(shape)}, the contract wants [N, n_inputs]")
        else:
            batch, width = shape
            if isinstance(batch, int):
                problems.append(f"input {INPUT_NAME!r} has a fixed batch dimension {batch}; the contract wants a "
                                f"dynamic one (one row per cell in range): export with dynamic_axes="
                                f"{{{INPUT_NAME!r}: {{0: 'N'}}}} (torch) or FloatTensorType([None, k]) (skl2onnx)")
            if n_inputs is not None and isinstance(width, int) and width != n_inputs:
                problems.append(f"input has {width} columns but feature set {fs_label} has {n_inputs} "
                                f"({fs_columns}): its metadata names another feature set than it was trained "
                                f"on; retrain with `irmap train --features {fs_label.split()[0]}`")
    outputs = {o.name: o for o in session.get_outputs()}
    out = outputs.get(OUTPUT_NAME)
    if out is None:
        problems.append(f"no output named {OUTPUT_NAME!r} (outputs: {', '.join(repr(n) for n in outputs)}): export "
                        f"with output_names=[{OUTPUT_NAME!r}] (torch) or options={{'zipmap': False}} (skl2onnx)")
    else:
        shape = list(out.shape)
        if out.type != "tensor(float)":
            problems.append(f"output {OUTPUT_NAME!r} is {out.type}, the contract wants tensor(float) (float32)")
        if len(shape) != 2 or (isinstance(shape[1], int) and shape[1] != 2):
            problems.append(f"output {OUTPUT_NAME!r} has shape {_dims(shape)}, the contract wants [N, 2] "
                            f"(P(free), P(occupied))")
    return problems


def _probe_robot(name: str):
    """The robot a synthetic scan is made for: the model's, when irmap ships it, else the default (a feature
    set's inputs do not depend on the robot, so the graph is checked either way), and its readings."""
    from irmap.framework.mapping.robot import shipped_robot, shipped_robots

    robot = shipped_robot(name if name in shipped_robots() else DEFAULT_ROBOT)
    if robot.name == DEFAULT_ROBOT:
        return robot, _PROBE_IR
    values = robot.ir_lookup[:, 1]  # the table's values spread over the sensors, near to far
    return robot, np.interp(np.linspace(0, len(values) - 1, robot.n_ir), np.arange(len(values)),
                            values).astype(np.float32)


def _probe(feature_set, params: dict, resolution: float, robot_name: str = DEFAULT_ROBOT) -> np.ndarray:
    """Plausible inputs: two zero rows and rows the feature set computes for a synthetic scan."""
    from irmap.learners_onnx.features import cells_in_range

    robot, ir = _probe_robot(robot_name)
    pose = np.zeros(3, np.float64)
    cells = cells_in_range(pose, resolution, robot=robot)
    rows = np.asarray(feature_set.compute(ir, pose, cells, resolution, params, robot=robot), dtype=np.float32)
    k = len(feature_set.input_names)
    if rows.ndim != 2 or rows.shape[1] != k:
        raise ValueError(f"compute returned shape {rows.shape}, expected [N, {k}]")
    if len(rows) > _PROBE_ROWS:
        rows = rows[np.linspace(0, len(rows) - 1, _PROBE_ROWS).astype(int)]
    return np.vstack([np.zeros((2, k), np.float32), rows])


def step_ms(model: ServedModel, resolution: float = PAPER_RESOLUTION, *,
            give_up_ms: float = float("inf")) -> tuple[float, int]:
    """(ms, rows): the best of up to :data:`STEP_PROBE_RUNS` timed steps of one synthetic scan.

    A step is what ``onnx_learner`` times per scan (its ``step_ms``):
    ``cells_in_range`` + ``FeatureSet.compute`` + one ``predict`` on every cell
    in range (636 at 2.5 cm). Runs stop early once they have taken
    ``give_up_ms`` in all, so a model that needs seconds a scan costs one run.
    """
    import time

    from irmap.learners_onnx.features import cells_in_range

    robot, ir = _probe_robot(model.robot)
    pose = np.zeros(3, np.float64)
    best, spent, rows = float("inf"), 0.0, 0
    for _ in range(STEP_PROBE_RUNS):
        t0 = time.perf_counter()
        cells = cells_in_range(pose, resolution, robot=robot)
        model.predict(model.feature_set.compute(ir, pose, cells, resolution, model.feature_params, robot=robot))
        ms = (time.perf_counter() - t0) * 1e3
        best, spent, rows = min(best, ms), spent + ms, len(cells)
        if spent >= give_up_ms:
            break
    return best, rows


def _check_inference(session, x: np.ndarray) -> list[str]:
    what = f"the test inference on {len(x)} plausible feature rows"
    try:
        (probs,) = session.run([OUTPUT_NAME], {INPUT_NAME: x})
    except Exception as exc:  # onnxruntime raises its own exception types, whatever went wrong
        return [f"{what} failed (onnxruntime: {_first_line(exc)}): {_FIX}"]
    probs = np.asarray(probs)
    if probs.shape != (len(x), 2):
        return [f"{what} returned {OUTPUT_NAME!r} of shape {probs.shape}, the contract wants {(len(x), 2)}"]
    if not np.all(np.isfinite(probs)):
        bad = int(np.count_nonzero(~np.isfinite(probs).all(axis=1)))
        return [f"{what} gave non-finite probabilities (NaN or inf) in {bad} rows: the model is broken "
                f"(a division by zero or an overflow in the graph?); check the export and {_FIX}"]
    problems = []
    if probs.min() < -RANGE_TOLERANCE or probs.max() > 1 + RANGE_TOLERANCE:
        problems.append(f"{what} gave probabilities outside [0, 1] ({probs.min():.4g} to {probs.max():.4g}): "
                        f"is {OUTPUT_NAME!r} a softmax/predict_proba output, not logits?")
    worst = float(np.abs(probs.sum(axis=1) - 1.0).max())
    if worst > SUM_TOLERANCE:
        problems.append(f"{what} gave rows of {OUTPUT_NAME!r} that do not sum to 1 (off by up to {worst:.4g}): "
                        f"the contract wants [P(free), P(occupied)] per row")
    return problems


def load_model(path: str | Path, *, resolution: float = PAPER_RESOLUTION) -> ServedModel:
    """Load ``path`` and check it against the contract; raise :class:`ModelError` naming every problem.

    ``resolution`` is the grid cell size the model will serve at: the test
    inference computes its features at it.
    """
    import onnxruntime as ort

    from irmap.learners_onnx.features import get_feature_set

    path = Path(path)
    headline = f"{path}: not a usable irmap model"
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ModelError(headline, [f"cannot read it ({exc.strerror or exc}): check the model path"]) from None
    opts = ort.SessionOptions()
    # one thread: a node is one process among several on the robot's cores, and
    # a scan's batch (a few hundred rows) is too small to gain from more
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3  # errors only: what is wrong is raised, not logged
    try:
        session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ModelError(headline, [f"not a valid ONNX model ({len(data)} bytes; onnxruntime: {_first_line(exc)}): "
                                    f"the file is truncated or not an .onnx file; {_FIX}"]) from None

    props = dict(session.get_modelmeta().custom_metadata_map)
    parsed, problems = parse_metadata(props, path)
    ref = parsed
    if ref is None:
        try:
            ref = FeatureSetRef.model_validate(props)
        except ValidationError:
            pass  # parse_metadata has said why
    feature_set = None
    fs_label, fs_columns = "?", ""
    if ref is not None:
        name, version = ref.feature_set, ref.feature_version
        fs_label = f"{name} v{version}"
        try:
            feature_set = get_feature_set(name, version)
        except KeyError as exc:
            problems.append(f"feature set {fs_label} is unknown ({exc.args[0] if exc.args else exc}): retrain with "
                            f"`irmap train --features NAME` on a known one, or use an irmap that has {fs_label}")
        else:
            fs_columns = ", ".join(feature_set.input_names)
    n_inputs = len(feature_set.input_names) if feature_set is not None else None
    problems += _check_signature(session, n_inputs, fs_label, fs_columns)
    if problems:
        raise ModelError(headline, problems)

    try:
        x = _probe(feature_set, parsed.feature_params, resolution, parsed.robot)
    except Exception as exc:  # the feature set's own code, given the model's params
        raise ModelError(headline, [f"feature set {fs_label} cannot compute features with irmap.feature_params "
                                    f"{props['irmap.feature_params']} at resolution {resolution} m "
                                    f"({type(exc).__name__}: {_first_line(exc)}): {_FIX}"]) from None
    problems = _check_inference(session, x)
    if problems:
        raise ModelError(headline, problems)
    return ServedModel(path=path, hash=file_hash(data), session=session, meta=props, metadata=parsed,
                       feature_set=feature_set)
