"""Every message on the irmap bus, declared once.

A message is a pydantic model with a schema name, a version and a key
expression template. :mod:`framework.codec` turns them into bytes; the wire
format is written down in ``docs/protocol.md``, which must change with this
file.

Numeric arrays are :class:`numpy.ndarray` fields with a fixed dtype and a
shape rule; validation checks dtype, shape and finiteness, so a message that
exists is a message that is sound.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field

#: Every key expression lives under this root: ``irmap/<session>/...``.
ROOT = "irmap"
#: The robot's name on the bus (``irmap/<session>/<robot>/...``) when nothing names it: every node kind's
#: default, and the simulator's for a world that does not list its robots.
DEFAULT_ROBOT_ID = "k3"
#: A scan carries 1 to this many IR readings: as many as its robot has sensors
#: (the robot's description says how many, framework/mapping/robot.py).
MAX_IR = 64


def session_key(session: str, *parts: str) -> str:
    """``irmap/<session>/<parts...>``: the one place key expressions are built."""
    return "/".join((ROOT, session) + parts)


class _ArraySpec:
    """Validator for an ndarray field: dtype, shape (``None`` = any length), finite."""

    def __init__(self, dtype: str, shape: tuple[int | None, ...], finite: bool = True):
        self.dtype = np.dtype(dtype)
        self.shape = shape
        self.finite = finite

    def __call__(self, value: Any) -> np.ndarray:
        arr = np.asarray(value)
        if arr.dtype != self.dtype:
            # Widening or same-kind narrowing is accepted (a sender's float64 pose is
            # fine); anything that would change a value is not.
            if arr.dtype.kind not in "biuf" or (arr.dtype.kind == "f" and self.dtype.kind in "iub"):
                raise ValueError(f"dtype {arr.dtype} where {self.dtype} is expected")
            if arr.size and self.dtype.kind in "iub":
                info = np.iinfo(self.dtype) if self.dtype.kind in "iu" else None
                if info is not None and (arr.min() < info.min or arr.max() > info.max):
                    raise ValueError(f"values outside the range of {self.dtype}")
            arr = arr.astype(self.dtype)
        if arr.ndim != len(self.shape) or any(
            want is not None and got != want for got, want in zip(arr.shape, self.shape)
        ):
            shown = tuple("N" if s is None else s for s in self.shape)
            raise ValueError(f"shape {arr.shape} where {shown} is expected")
        if self.finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise ValueError("non-finite values (NaN or inf)")
        return arr


def Array(dtype: str, *shape: int | None, finite: bool = True) -> Any:
    return Annotated[
        np.ndarray,
        pydantic.PlainValidator(_ArraySpec(dtype, shape, finite)),
        pydantic.PlainSerializer(lambda a: a, return_type=Any),
        pydantic.WithJsonSchema({"type": "array"}),
    ]


Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[a-z0-9][a-z0-9_\-]*$")]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class Message(BaseModel):
    """Base of all bus messages."""

    # strict: a receiver takes no "3" for 3 and no true for 1; a message means one thing
    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True, strict=True)

    schema_name: ClassVar[str]
    version: ClassVar[int]
    #: Key template after ``irmap/<session>/``; ``{field}`` is filled from the message.
    key_template: ClassVar[str]
    #: A numbered stream (a ``seq`` field, one publisher per key, in order): its publisher keeps the
    #: recent messages and answers ``ReplayRequest`` queries for them (framework/replay.py)
    replayable: ClassVar[bool] = False

    def key(self, session: str) -> str:
        return session_key(session, self.key_template.format(**{k: getattr(self, k) for k in type(self).model_fields}))

    @classmethod
    def key_pattern(cls, session: str, **known: str) -> str:
        """Key expression matching every message of this type (``*`` for unknown fields)."""
        fields = {k: known.get(k, "*") for k in cls.model_fields}
        return session_key(session, cls.key_template.format(**fields))


class Scan(Message):
    """One reading of the robot's IR sensors, with its poses at that instant.

    Version 2: ``ir`` holds as many readings as the robot has sensors, in the
    order of its description (version 1 held exactly nine, the Khepera III's)."""

    schema_name: ClassVar[str] = "irmap.Scan"
    version: ClassVar[int] = 2
    key_template: ClassVar[str] = "{robot}/scan"
    replayable: ClassVar[bool] = True

    robot: Name
    seq: Annotated[int, Field(ge=0)]
    t: Annotated[Finite, Field(ge=0)]
    #: raw IR values, one per sensor of the robot's description (the Khepera III's
    #: ds0..ds8 read about 0..4000; the simulated noise can push a far reading
    #: slightly below 0, as Webots' does)
    ir: Array("<f4", None)
    #: ground-truth pose (x m, y m, yaw rad) in the world frame
    pose_true: Array("<f8", 3)
    #: pose integrated from the wheel encoders, same frame
    pose_odom: Array("<f8", 3)

    @pydantic.field_validator("ir")
    @classmethod
    def _ir_count(cls, ir: np.ndarray) -> np.ndarray:
        if not 1 <= len(ir) <= MAX_IR:
            raise ValueError(f"{len(ir)} readings: a scan holds 1 to {MAX_IR}")
        return ir


class RobotDescriptionMsg(Message):
    """A robot's description file, served by the simulator as ROS serves ``robot_description``.

    The payload of the reply to a query on ``irmap/<session>/<robot>/description``
    (never published): the file's YAML text (format ``irmap.robot/1``, docs/robots.md)
    and the sha256 of its canonical JSON, so that a node on another host needs no file."""

    schema_name: ClassVar[str] = "irmap.RobotDescription"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "{robot}/description"

    robot: Name
    #: the description's ``name`` (``khepera3``, ``epuck``): what a model records it was trained for
    model: Annotated[str, Field(min_length=1, max_length=64)]
    #: framework/mapping/robot.py ``RobotDescription.content_hash``
    hash: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
    yaml: Annotated[str, Field(min_length=1, max_length=64 * 1024)]


class IsmPatch(Message):
    """An inverse-sensor-model answer for one scan: log-odds for the cells in range."""

    schema_name: ClassVar[str] = "irmap.IsmPatch"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "{robot}/ism/{learner}"
    replayable: ClassVar[bool] = True

    robot: Name
    seq: Annotated[int, Field(ge=0)]
    learner: Name
    model_hash: Annotated[str, Field(min_length=1, max_length=128)]
    resolution: Annotated[Finite, Field(gt=0)]
    #: (row i, column j) global cell indices: cell (i, j) covers
    #: x in [j*res, (j+1)*res), y in [i*res, (i+1)*res)
    cells: Array("<i4", None, 2)
    #: log-odds l(m_i | z_t, x_t) of each cell (the paper's equation 7)
    logodds: Array("<f4", None)

    @pydantic.model_validator(mode="after")
    def _same_length(self) -> IsmPatch:
        if self.cells.shape[0] != self.logodds.shape[0]:
            raise ValueError(f"cells has {self.cells.shape[0]} rows but logodds has {self.logodds.shape[0]}")
        return self


class MapSnapshot(Message):
    """The whole current map of one learner stream."""

    schema_name: ClassVar[str] = "irmap.MapSnapshot"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "{robot}/map/{learner}"

    robot: Name
    learner: Name
    #: sequence number of the last scan integrated (-1 before the first)
    seq: Annotated[int, Field(ge=-1)]
    resolution: Annotated[Finite, Field(gt=0)]
    #: x, y of the outer corner of cell [0, 0]
    origin: Array("<f8", 2)
    logodds: Array("<f4", None, None)
    observed: Array("|u1", None, None)

    @pydantic.model_validator(mode="after")
    def _same_shape(self) -> MapSnapshot:
        if self.logodds.shape != self.observed.shape:
            raise ValueError(f"logodds {self.logodds.shape} and observed {self.observed.shape} differ")
        return self


class MapQuality(Message):
    """Live quality of one learner stream's map against the world's ground truth (equation 10)."""

    schema_name: ClassVar[str] = "irmap.MapQuality"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "{robot}/quality/{learner}"

    robot: Name
    learner: Name
    #: sequence number of the last scan integrated (-1 before the first)
    seq: Annotated[int, Field(ge=-1)]
    scans_integrated: Annotated[int, Field(ge=0)]
    #: equation (10) over the observed cells of the world, and over those truly occupied
    #: (the grid publishes none before both are defined)
    fitness_all: Annotated[Finite, Field(ge=0, le=1)]
    fitness_occupied: Annotated[Finite, Field(ge=0, le=1)]
    #: share of the ground truth's cells (arena and walls) observed
    coverage: Annotated[Finite, Field(ge=0, le=1)]


class Progress(Message):
    """The last scan a node has fully processed: the simulator's flow control."""

    schema_name: ClassVar[str] = "irmap.Progress"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "{robot}/progress/{node}"

    robot: Name
    node: Name
    seq: Annotated[int, Field(ge=-1)]


class ReplayRequest(Message):
    """Asks the publisher of a numbered stream for the messages it still holds: the payload of a
    query on ``irmap/<session>/@replay/<the stream's key after the session>`` (never published)."""

    schema_name: ClassVar[str] = "irmap.ReplayRequest"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "@replay/{stream}"

    #: the stream's key after ``irmap/<session>/``, e.g. ``k3/scan`` or ``k3/ism/nn``
    stream: Annotated[str, Field(min_length=1, max_length=256, pattern=r"^[a-z0-9_\-]+(/[a-z0-9_\-]+)*$")]
    #: the first seq wanted
    from_seq: Annotated[int, Field(ge=0)]
    #: the last seq wanted, inclusive; -1: everything from ``from_seq`` on
    to_seq: Annotated[int, Field(ge=-1)] = -1


class RunState(Message):
    """The simulator's run: ``running`` while it drives, ``done`` once the last scan is out."""

    schema_name: ClassVar[str] = "irmap.RunState"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "{robot}/run"

    robot: Name
    state: Literal["running", "done"]
    #: sequence number of the last scan published (-1 before the first)
    last_seq: Annotated[int, Field(ge=-1)]
    t: Annotated[Finite, Field(ge=0)]
    #: path of the world file the simulator runs, empty when none
    world: str = ""


class NodeStatus(Message):
    """Published once a second by every node's runner."""

    schema_name: ClassVar[str] = "irmap.NodeStatus"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "@status/{node}"

    node: Name
    kind: Annotated[str, Field(min_length=1, max_length=64)]
    pid: Annotated[int, Field(ge=0)]
    uptime_s: Annotated[Finite, Field(ge=0)]
    received: Annotated[int, Field(ge=0)]
    rejected: Annotated[int, Field(ge=0)]
    published: Annotated[int, Field(ge=0)]
    #: kind-specific numbers (scans integrated, fitness, ...)
    extra: dict[str, Finite] = Field(default_factory=dict)


#: A prepared swap's token: 16 lowercase hex digits drawn by the node (docs/protocol.md, 5.7).
SwapToken = Annotated[str, Field(pattern=r"^[0-9a-f]{16}$")]
ModelHash = Annotated[str, Field(min_length=1, max_length=128)]
Label = Annotated[str, Field(min_length=1, max_length=128)]


class SwapRequest(Message):
    """Step 1 of a hot swap: asks a learner node to *prepare* a model (query payload, never published).

    The node stores and checks the model and answers a :class:`SwapPrepared` with a token; nothing
    changes until a :class:`SwapCommit` of that token.
    """

    schema_name: ClassVar[str] = "irmap.SwapRequest"
    version: ClassVar[int] = 2
    key_template: ClassVar[str] = "{robot}/swap/{learner}/prepare"

    robot: Name
    #: the learner node asked (its node name, the ``learner`` of its patches)
    learner: Name
    #: the model file's name on the sender's side, for logs only (never used as a path)
    name: Annotated[str, Field(min_length=1, max_length=255)]
    #: the whole ``.onnx`` file: the node needs nothing of the sender's filesystem
    model: Annotated[bytes, Field(min_length=1)]


class SwapPrepared(Message):
    """The answer to a ``SwapRequest`` the node accepted: the model is stored, fits, and waits for its commit."""

    schema_name: ClassVar[str] = "irmap.SwapPrepared"
    version: ClassVar[int] = 1
    #: the request's key: a reply must be on a key the query matches
    key_template: ClassVar[str] = SwapRequest.key_template

    robot: Name
    learner: Name
    #: what to commit; the node forgets it ``ttl_s`` seconds after answering unless it is committed
    token: SwapToken
    ttl_s: Annotated[Finite, Field(gt=0)]
    #: the model the node serves now, and the one prepared
    serving_hash: ModelHash
    new_hash: ModelHash
    #: the prepared model's ``irmap.learner``, feature set and version (learners_onnx/contract.py)
    model_learner: Label
    feature_set: Label
    feature_version: Annotated[int, Field(ge=0)]
    #: one scan's step (features + inference) measured by the node, and the budget it passed (ms)
    step_ms: Annotated[Finite, Field(ge=0)]
    max_step_ms: Annotated[Finite, Field(gt=0)]
    #: where the node stored the file
    path: Annotated[str, Field(min_length=1, max_length=4096)]


class SwapCommit(Message):
    """Step 2 of a hot swap: serve the model prepared under ``token`` (query payload; idempotent)."""

    schema_name: ClassVar[str] = "irmap.SwapCommit"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "{robot}/swap/{learner}/commit"

    robot: Name
    learner: Name
    token: SwapToken


class SwapReply(Message):
    """The answer to a ``SwapCommit``: the same one however often it is asked (a refusal is an error reply)."""

    schema_name: ClassVar[str] = "irmap.SwapReply"
    version: ClassVar[int] = 2
    #: the commit's key: a reply must be on a key the query matches
    key_template: ClassVar[str] = SwapCommit.key_template

    robot: Name
    learner: Name
    token: SwapToken
    #: the first scan the new model answers (the highest seq the node had processed + 1); every scan
    #: before it was answered by the old model
    takeover_seq: Annotated[int, Field(ge=0)]
    #: equal when the node already served the model at the commit (nothing changed)
    old_hash: ModelHash
    new_hash: ModelHash
    #: the new model's ``irmap.learner``, feature set and version (learners_onnx/contract.py)
    model_learner: Label
    feature_set: Label
    feature_version: Annotated[int, Field(ge=0)]
    #: where the node stored the file it now serves
    path: Annotated[str, Field(min_length=1, max_length=4096)]


class HostHello(Message):
    """What a host's launcher speaks: the reply to a query on ``irmap/<session>/@host/<host>`` (never published).

    A host that joins a distributed session asks the base host's launcher and refuses to start
    when a message schema's version differs (docs/protocol.md, section 9)."""

    schema_name: ClassVar[str] = "irmap.HostHello"
    version: ClassVar[int] = 1
    key_template: ClassVar[str] = "@host/{host}"

    host: Name
    #: the irmap distribution's version (``irmap --version``)
    irmap_version: Annotated[str, Field(min_length=1, max_length=64)]
    #: every message schema this host speaks, with its version (``irmap.Scan``: 2, ...)
    schemas: dict[Annotated[str, Field(max_length=64)], Annotated[int, Field(ge=1)]]


#: schema name -> message class: the registry the codec decodes with.
MESSAGES: dict[str, type[Message]] = {
    m.schema_name: m
    for m in (Scan, RobotDescriptionMsg, IsmPatch, MapSnapshot, MapQuality, Progress, ReplayRequest, RunState, NodeStatus, SwapRequest,
              SwapPrepared, SwapCommit, SwapReply, HostHello)
}


#: The envelope of several messages of one numbered stream in one sample (framework/codec.py,
#: docs/protocol.md "Batches"): not a message of its own, but a schema a host must speak.
BATCH_SCHEMA = ("irmap.Batch", 1)


def schema_versions() -> dict[str, int]:
    """Every schema of :data:`MESSAGES`, and the batch envelope, with its version: what a host compares
    when it joins."""
    return dict(sorted({**{name: cls.version for name, cls in MESSAGES.items()}, BATCH_SCHEMA[0]: BATCH_SCHEMA[1]}.items()))

#: ``irmap/<session>/@node/<name>``: a node's liveliness token.
def liveliness_key(session: str, node: str = "*") -> str:
    return session_key(session, "@node", node)


def node_of(token_key: str) -> str:
    """The node name in a liveliness token's key (the inverse of :func:`liveliness_key`)."""
    return token_key.rsplit("/", 1)[-1]
