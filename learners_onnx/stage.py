"""Map stages: a learned model over the grid's accumulated maps (issue #13), served from ONNX.

A learner's inverse sensor model decides each cell from one scan; the grid adds
those decisions up (equation 8) as if the cells and the scans were independent.
They are not, and where the maps lose is the cells next to a surface: one
learner draws walls a cell too thick, the hand-written model leaves gaps
(docs/results.md, "The evaluation protocol"). A map stage looks at the maps the
grid accumulated, several learners' at once and a few cells around each cell,
and decides each observed cell again.

**Contract of a stage file** (what someone with only these docs needs):

- input ``windows``: float32 ``[N, F]``, one row per observed cell;
- output ``probabilities``: float32 ``[N, 2]``, column 1 = P(occupied);
- metadata ``irmap.stage``: a JSON object, :class:`StageParams`
  (``inputs``: the learner streams it reads, in order; ``radius`` R; ``scale``;
  ``threshold`` and ``gain``; from version 2, ``anchors`` and ``sure``), plus ``irmap.learner`` (the stage's stream name),
  ``irmap.trained_on`` (the arenas its training maps were driven in, comma
  separated) and ``irmap.robot``.

A row's features, for input stream k (0-based, in ``inputs`` order), window
offset (di, dj) with di, dj in -R..R (di along the map's rows, +y; dj along its
columns, +x), W = 2R + 1::

    F = 2 * len(inputs) * W * W
    f(2k,     di, dj) = clip(l_k, -scale, scale) / scale  if observed_k else 0
    f(2k + 1, di, dj) = 1 if observed_k else 0
    column = plane * W * W + (di + R) * W + (dj + R)

where l_k and observed_k are stream k's log-odds and observed flag at cell
(i + di, j + dj) of the common lattice (the grid's global cells; a cell no
stream has observed, and any cell beyond the maps, counts as unobserved). The
rows are the cells any input observed. The stage's map is then

    l = clip(gain * (logit(p) - logit(threshold)), clamp)

over those cells (observed = observed by any input), so p = threshold is
log-odds 0 and ``gain`` says how sure the map is; both are chosen by
``irmap train-stage`` on training arenas (learners_onnx/train_stage.py).

**Unsure beyond the anchors** (version 2). ``anchors`` names inputs (a subset
of ``inputs``, e.g. the hand-written ``classic``) whose observed cells the
stage always decides. A cell that no anchor observed (only another input, say
a learner that sees further) stays *unobserved* in the stage's map where
``|l| < sure``: there the stage is no surer than a guess would be. With no
anchors (version 1, and ``sure`` 0) every cell any input observed is kept.

The serving side needs numpy and onnxruntime only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from irmap.framework.errors import ModelError
from irmap.framework.mapping.occupancy import DEFAULT_CLAMP, DenseMap, origin_cell
from irmap.framework.messages import Name
from irmap.learners_onnx.contract import file_hash

#: the metadata key of a stage's parameters
STAGE_KEY = "irmap.stage"
#: the stage contract's version (``StageParams.version``): 2 adds ``anchors`` and ``sure``; a file without them
#: is written as version 1, which every irmap that serves stages reads
STAGE_VERSION = 2
INPUT_NAME = "windows"
OUTPUT_NAME = "probabilities"
_P_EPS = 1e-6  # p is kept in [eps, 1 - eps] before its logit: a tree ensemble says 0 and 1
#: cells decided per inference: bounds the feature matrix (about 6 MB at F = 100)
CHUNK_ROWS = 16384
_NAME = TypeAdapter(Name)


class StageParams(BaseModel):
    """``irmap.stage``: how a stage reads the maps and how its P(occupied) becomes log-odds."""

    model_config = ConfigDict(extra="forbid")
    version: Annotated[int, Field(ge=1, le=STAGE_VERSION)] = STAGE_VERSION
    #: the learner streams whose maps it reads, in feature order
    inputs: Annotated[list[Name], Field(min_length=1, max_length=8)]
    #: the window's half width in cells
    radius: Annotated[int, Field(ge=0, le=8)]
    #: log-odds are clipped to +-scale and divided by it
    scale: Annotated[float, Field(gt=0, le=100)]
    #: the P(occupied) that is log-odds 0
    threshold: Annotated[float, Field(gt=0, lt=1)]
    #: log-odds per unit of logit(p) - logit(threshold)
    gain: Annotated[float, Field(gt=0, le=100)]
    #: the cell size the stage was trained at, in m
    resolution: Annotated[float, Field(gt=0)]
    #: version 2: the inputs whose observed cells are always decided (empty: every input's are)
    anchors: Annotated[list[Name], Field(max_length=8)] = []
    #: version 2: a cell no anchor observed stays unobserved where the stage's |log-odds| is below this
    sure: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 0.0

    @model_validator(mode="after")
    def _anchors_among_inputs(self) -> StageParams:
        stray = [a for a in self.anchors if a not in self.inputs]
        if stray:
            raise ValueError(f"anchors {stray} are not among the inputs {self.inputs}")
        if len(set(self.anchors)) != len(self.anchors):
            raise ValueError(f"anchors {self.anchors} name an input twice")
        if self.sure > 0 and not self.anchors:
            raise ValueError(f"sure {self.sure:g} needs anchors: with none, every cell is an anchor's")
        if self.anchors and self.version < 2:
            raise ValueError(f"anchors and sure are version 2 of the stage contract; the file says {self.version}")
        return self

    def contract_json(self) -> str:
        """``irmap.stage`` as a file carries it: the lowest version that says it (a stage with no anchors is a
        version-1 stage, written as before version 2 existed)."""
        if self.anchors:
            return self.model_copy(update={"version": 2}).model_dump_json()
        return self.model_copy(update={"version": 1}).model_dump_json(exclude={"anchors", "sure"})

    @property
    def width(self) -> int:
        return 2 * self.radius + 1

    def observed_column(self, k: int) -> int:
        """The feature column of input ``k``'s observed flag at the row's own cell (plane 2k + 1, offset 0, 0)."""
        W, R = self.width, self.radius
        return (2 * k + 1) * W * W + R * W + R

    @property
    def n_features(self) -> int:
        return 2 * len(self.inputs) * self.width ** 2


def common_lattice(maps: list[DenseMap], resolution: float) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """The maps pasted onto one lattice, the union of their extents: log-odds float64[K, H, W], observed
    bool[K, H, W] and the lattice's origin (x, y). Empty maps add nothing."""
    boxes = []
    for m in maps:
        i0, j0 = origin_cell(m.origin, resolution)
        h, w = m.observed.shape
        boxes.append((i0, j0, h, w))
    live = [b for b in boxes if b[2] and b[3]]
    if not live:
        return np.zeros((len(maps), 0, 0)), np.zeros((len(maps), 0, 0), bool), (0.0, 0.0)
    I0, J0 = min(b[0] for b in live), min(b[1] for b in live)
    I1, J1 = max(b[0] + b[2] for b in live), max(b[1] + b[3] for b in live)
    L = np.zeros((len(maps), I1 - I0, J1 - J0))
    O = np.zeros((len(maps), I1 - I0, J1 - J0), bool)
    for k, (m, (i0, j0, h, w)) in enumerate(zip(maps, boxes, strict=True)):
        if h and w:
            L[k, i0 - I0:i0 - I0 + h, j0 - J0:j0 - J0 + w] = m.logodds
            O[k, i0 - I0:i0 - I0 + h, j0 - J0:j0 - J0 + w] = m.observed
    return L, O, (J0 * resolution, I0 * resolution)


def _padded_planes(L: np.ndarray, O: np.ndarray, params: StageParams) -> np.ndarray:
    planes = np.empty((2 * len(L),) + L.shape[1:], np.float32)
    planes[0::2] = np.where(O, np.clip(L, -params.scale, params.scale) / params.scale, 0.0)
    planes[1::2] = O
    R = params.radius
    return np.pad(planes, ((0, 0), (R, R), (R, R)))


def _rows(pad: np.ndarray, r: np.ndarray, c: np.ndarray, params: StageParams) -> np.ndarray:
    W = params.width
    X = np.empty((len(r), len(pad) * W * W), np.float32)
    for p in range(len(pad)):
        for a in range(W):
            for b in range(W):
                X[:, p * W * W + a * W + b] = pad[p, r + a, c + b]
    return X


def window_features(L: np.ndarray, O: np.ndarray, params: StageParams) -> tuple[np.ndarray, np.ndarray]:
    """The contract's rows, float32[N, F], for the cells any input observed, and the (row, col) of each."""
    r, c = np.nonzero(O.any(axis=0))
    return _rows(_padded_planes(L, O, params), r, c, params), np.stack([r, c], axis=1)


@dataclass
class ServedStage:
    """A stage file checked against the contract, with its onnxruntime session."""

    path: Path
    hash: str
    name: str
    params: StageParams
    meta: dict[str, str]
    session: Any

    @property
    def inputs(self) -> list[str]:
        return list(self.params.inputs)

    def probabilities(self, X: np.ndarray) -> np.ndarray:
        if not len(X):
            return np.zeros(0, np.float32)
        return np.asarray(self.session.run([OUTPUT_NAME], {INPUT_NAME: X})[0])[:, 1]

    def apply(self, maps: list[DenseMap], clamp: tuple[float, float] = DEFAULT_CLAMP) -> DenseMap:
        """The stage's map of ``maps`` (one per input, in ``inputs`` order, at the stage's resolution)."""
        res = self.params.resolution
        L, O, origin = common_lattice(maps, res)
        seen = O.any(axis=0)
        r, c = np.nonzero(seen)
        pad = _padded_planes(L, O, self.params)
        t = self.params.threshold
        out = np.zeros(L.shape[1:], np.float32)
        for k in range(0, len(r), CHUNK_ROWS):  # a bounded feature matrix, however large the map
            rr, cc = r[k:k + CHUNK_ROWS], c[k:k + CHUNK_ROWS]
            p = np.clip(self.probabilities(_rows(pad, rr, cc, self.params)).astype(np.float64), _P_EPS, 1 - _P_EPS)
            out[rr, cc] = np.clip(self.params.gain * (np.log(p / (1 - p)) - np.log(t / (1 - t))), *clamp)
        if self.params.anchors:  # version 2: unsure beyond the anchors' cells is unobserved
            anchored = O[[self.params.inputs.index(a) for a in self.params.anchors]].any(axis=0)
            unsure = seen & ~anchored & (np.abs(out) < self.params.sure)
            seen = seen & ~unsure
            out[unsure] = 0.0
        return DenseMap(out, seen, res, origin)

    def input_files(self, folder: Path, suffix: str = "") -> list[Path]:
        """The files of its inputs' maps in ``folder`` as a grid writes them (``<input><suffix>.npz``)."""
        return [Path(folder) / f"{i}{suffix}.npz" for i in self.inputs]

    def apply_files(self, folder: Path, clamp: tuple[float, float] = DEFAULT_CLAMP, suffix: str = "") -> DenseMap:
        """Its map of the input maps in ``folder`` (:meth:`input_files`): a grid's ``after_<N>`` snapshot of the
        stage is this, so a finished run's stage maps can be made again from its files."""
        from irmap.framework.mapping.occupancy import load_npz

        return self.apply([load_npz(f) for f in self.input_files(folder, suffix)], clamp)


def load_stage(path: str | Path, *, resolution: float | None = None) -> ServedStage:
    """Load ``path`` and check it against the stage contract; raise :class:`ModelError` naming every problem."""
    import onnxruntime as ort

    path = Path(path)
    headline = f"{path}: not a usable irmap map stage"
    fix = "rebuild it with `irmap train-stage` (docs/cli.md), or give the stage file `make models` writes"
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ModelError(headline, [f"cannot read it ({exc.strerror or exc}): check the stage's model path"]) from None
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # one process among several on the base host's cores
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(headline, [f"not a valid ONNX model ({len(data)} bytes; onnxruntime: {first}); {fix}"]) from None
    meta = dict(session.get_modelmeta().custom_metadata_map)
    problems = []
    params = None
    if STAGE_KEY not in meta:
        problems.append(f"metadata {STAGE_KEY} missing: a learner's model is not a map stage; {fix}")
    else:
        try:
            params = StageParams.model_validate(json.loads(meta[STAGE_KEY]))
        except (ValueError, ValidationError) as exc:
            problems.append(f"metadata {STAGE_KEY} is not a valid stage description ({exc}); {fix}")
    for key in ("irmap.learner", "irmap.trained_on", "irmap.robot"):
        if not meta.get(key):
            problems.append(f"metadata {key} missing or empty; {fix}")
    if meta.get("irmap.learner"):
        try:
            _NAME.validate_python(meta["irmap.learner"])
        except ValidationError:
            problems.append(f"irmap.learner {meta['irmap.learner']!r} is not a stream name (lower-case letters, "
                            f"digits, _ and -, 64 at most): it names the stage's maps and key; {fix}")
    ins, outs = session.get_inputs(), session.get_outputs()
    if [i.name for i in ins] != [INPUT_NAME]:
        problems.append(f"inputs are {[i.name for i in ins]}: the contract has one, {INPUT_NAME!r} float32 [N, F]")
    if OUTPUT_NAME not in [o.name for o in outs]:
        problems.append(f"outputs are {[o.name for o in outs]}: the contract needs {OUTPUT_NAME!r} float32 [N, 2]")
    if params is not None and resolution is not None and abs(params.resolution - resolution) > 1e-12:
        problems.append(f"trained at {params.resolution} m cells, served at {resolution} m: give the grid's "
                        f"resolution {params.resolution}, or train the stage at {resolution}")
    if params is not None and not problems:
        try:  # a test inference: a graph that runs but answers the wrong shape is refused here, not in a session
            got = np.asarray(session.run([OUTPUT_NAME], {INPUT_NAME: np.zeros((2, params.n_features), np.float32)})[0])
            if got.shape != (2, 2) or not np.all(np.isfinite(got)):
                problems.append(f"a test inference of 2 rows answered {got.shape}, not (2, 2) finite "
                                f"probabilities; {fix}")
        except Exception as exc:
            problems.append(f"a test inference of {params.n_features} features failed ({str(exc).splitlines()[0]}): "
                            f"irmap.stage says {params.n_features} features (2 x {len(params.inputs)} inputs x "
                            f"{params.width}x{params.width}); {fix}")
    if problems:
        raise ModelError(headline, problems)
    assert params is not None
    return ServedStage(path=path, hash=file_hash(data), name=meta["irmap.learner"],
                       params=params, meta=meta, session=session)
