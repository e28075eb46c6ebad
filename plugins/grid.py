"""``grid``: log-odds accumulation of ISM patches, one map per learner stream.

Subscribes to ``<robot>/ism/<learner>`` for each learner it maps, integrates
each scan's patch once (the paper's equation 8 with a prior of 0.5), counts
duplicates and gaps, publishes a ``MapSnapshot`` per stream at a modest rate
(and, when it knows the world, a ``MapQuality``: the live fitness of equation 10)
and a ``Progress`` (the last scan integrated by every stream) for the
simulator's flow control. When its run ends it writes
``<out>/maps/<learner>.npz`` and the ROS map_server pair, and, when it knows
the world, scores each map with the paper's equation (10).

**Nothing lost when it crashes.** Each learner stream is an ordered stream
(framework/replay.py): patches come exactly once and in seq order, gaps are
filled from the learner's replay ring. Every ``checkpoint_every`` scans the
grid writes its whole state (tiles, each stream's next seq and counts, model
spans, rejections) to ``<out>/state/<node>/checkpoint.npz`` in one rename, and
it never reports progress more than ``CHECKPOINT_LEAD`` scans past that
checkpoint, so that a restarted grid finds every later patch still held by
the learners: it loads the checkpoint, replays from there, and its maps are
bit for bit those of a run that never crashed.

**Bounded input.** A patch is refused and counted by reason (``metrics.json``
``streams.<learner>.rejected``) when: its resolution is not the grid's
(``resolution``); a cell lies outside the extent (``outside_extent``: the
world's ground truth plus ``margin_m``, or ``extent``, or without either
:data:`DEFAULT_EXTENT`); it has more than ``max_cells`` cells
(``too_many_cells``); its seq is more than ``max_ahead`` scans past the last
scan the simulator is known to have published (``seq_ahead``: no honest
learner can be there, the simulator's flow control forbids it) or past the
last scan of a finished run (``after_end``). Refusal comes before a patch
takes its seq's place in the stream, so a bad patch never displaces the good
one of the same scan; a scan whose every copy is refused (replayed once, to
be sure) is counted lost and the run goes on.

**A stream it does not map is refused, not ignored** (docs/protocol.md, "How
a learner stream joins"). The grid maps the streams of ``learners`` and no
other: the first patch on ``<robot>/ism/<learner>`` of any other learner is
logged once (which stream, and what to add to the manifest), and every one is
counted as a rejection (``unknown_learner``) and per stream
(``grids.<node>.refused_streams``), without being decoded (a batch counts its items); its status
(``<learner>.refused``) tells the Rerun logger the stream is refused.
"""

from __future__ import annotations

import functools
import io
import json
import os
import threading
import time
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from irmap.framework import codec
from irmap.framework.bus import Received
from irmap.framework.errors import ManifestError
from irmap.framework.messages import DEFAULT_ROBOT_ID, IsmPatch, MapQuality, MapSnapshot, Name, Progress, RunState
from irmap.framework.node import Node
from irmap.framework.replay import CHECKPOINT_LEAD, MAX_WINDOW
from irmap.framework.statefile import node_state_dir, write_atomic
from irmap.framework.png import write_png
from irmap.plugins.map_image import map_rgb, side_by_side, truth_on
from irmap.framework.mapping.occupancy import (DEFAULT_CLAMP, DEFAULT_TILE, DenseMap, TiledGrid, dense_cells, fuse,
                                               map_fitness, save_npz, save_ros_map)
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION, cell_bounds
from irmap.framework.mapping.world import WorldFile
from irmap.framework.paths import ValidFile
from irmap.learners_onnx.stage import ServedStage, load_stage

#: the extent (x0, y0, x1, y1, m) without a world or an ``extent``: 50 m x 50 m around the origin,
#: 2000 x 2000 cells at 2.5 cm, a 20 MB snapshot at most
DEFAULT_EXTENT = (-25.0, -25.0, 25.0, 25.0)
#: bytes per cell of a MapSnapshot: float32 log-odds + uint8 observed
SNAPSHOT_BYTES_PER_CELL = 5
#: checkpoint file format version
CHECKPOINT_VERSION = 2
#: the rejection reason of a patch of a learner stream the grid does not map
UNKNOWN_LEARNER = "unknown_learner"


def _check_stage(path) -> ServedStage:
    """The stage file loaded once per process and file version: the field's check, the config's and the node
    share it."""
    st = os.stat(path)
    return _load_stage(str(Path(path).resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=16)
def _load_stage(path: str, _mtime_ns: int, _size: int) -> ServedStage:
    from irmap.framework.errors import ModelError

    try:
        return load_stage(path)
    except ModelError as exc:
        raise ManifestError(exc.headline, exc.problems) from None


class StageConfig(BaseModel):
    """A map stage the grid serves (learners_onnx/stage.py): a learned model over its learners' maps."""

    model_config = ConfigDict(extra="forbid")
    #: the stage file (``irmap train-stage``); its inputs must be among the grid's ``learners``
    model: ValidFile(_check_stage, "map stage")
    #: seconds between its live snapshots (it reads every input's whole map: dearer than a learner's)
    every_s: Annotated[float, Field(gt=0, le=3600)] = 5.0


def _load_prior(path) -> DenseMap:
    from irmap.framework.mapping.ros_map import load_ros_map

    return load_ros_map(path)[0]


class PriorConfig(BaseModel):
    """A map_server map (YAML + PGM/PNG, as nav2's map_saver writes it) that every stream's map starts from."""

    model_config = ConfigDict(extra="forbid")
    #: the map's YAML file; its resolution must be the grid's, its origin on the grid's lattice
    map: ValidFile(_load_prior, "prior map")
    #: the largest log-odds a prior cell starts with, either way (a cell the map knows occupied starts at
    #: +weight, free at -weight; scale-mode shades in between): how many scans it takes to overrule it. The
    #: default, p = 0.98, was the best of 1, 2 and 4 on the demo arena (docs/interop.md, "As the grid's prior")
    weight: Annotated[float, Field(gt=0)] = 4.0


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    #: the robot whose patches it maps; with ``robots``, the name its fused maps are published under
    #: (``irmap/<session>/<robot>/map/<learner>``)
    robot: Name = DEFAULT_ROBOT_ID
    #: several robots (a world with ``robots:``): each learner's patches of every one of them, fused into
    #: one map per learner (occupancy.fuse); each robot's map is also written, ``maps/<learner>.<robot>.npz``
    robots: Annotated[list[Name], Field(min_length=1)] | None = None
    #: with ``robots``, also publish each robot's maps (and their quality) under its own id
    per_robot_maps: bool = False
    #: learner streams to map (the ``learner`` of the ISM nodes' patches), each into its own grid
    learners: Annotated[list[Name], Field(min_length=1)]
    resolution: Annotated[float, Field(gt=0)] = PAPER_RESOLUTION
    #: log-odds clamping bounds [low, high]
    clamp: tuple[float, float] = DEFAULT_CLAMP
    #: world file for live ground truth and fitness (optional)
    world: WorldFile | None = None
    #: map snapshots per second per stream (for viewers and late joiners)
    snapshot_hz: Annotated[float, Field(gt=0, le=100)] = 1.0
    #: cells may lie this far outside the world's ground truth (m)
    margin_m: Annotated[float, Field(ge=0, le=100)] = 1.0
    #: [x0, y0, x1, y1] (m): the cells a patch may touch; default the world's extent plus margin_m
    extent: tuple[float, float, float, float] | None = None
    #: cells in one patch at most (a scan's cells in range are ~640 at 2.5 cm)
    max_cells: Annotated[int, Field(ge=1, le=10_000_000)] = 16384
    #: bytes of one map snapshot at most: the extent must fit in it
    max_snapshot_bytes: Annotated[int, Field(ge=1024, le=64 * 1024 * 1024)] = 32 * 1024 * 1024
    #: a patch more than this many scans past the last scan known published is refused
    max_ahead: Annotated[int, Field(ge=1, le=MAX_WINDOW)] = MAX_WINDOW
    #: write the state to <out>/state/<node>/checkpoint.npz every this many scans (of the slowest stream)
    checkpoint_every: Annotated[int, Field(ge=1, le=CHECKPOINT_LEAD)] = 128
    #: also write each stream's map as it stood after the first N scans, for each N here
    #: (``maps/after_<N>/<learner>.npz``; with several robots each robot's, ``<learner>.<robot>.npz``):
    #: one run gives the maps of several drive lengths (irmap evaluate --worlds)
    maps_after: list[Annotated[int, Field(ge=1)]] = Field(default_factory=list)
    #: a map to start from (ROS map_server files, e.g. an earlier session's ``maps/<learner>.yaml`` or a map
    #: made elsewhere): each learner stream's grid holds it before its first patch
    prior: PriorConfig | None = None
    #: map stages, each written, published and scored as a stream of its own named by its model's
    #: ``irmap.learner`` (``maps/<name>.npz``, ``maps/after_<N>/<name>.npz``, ``<robot>/map/<name>``)
    stages: list[StageConfig] = Field(default_factory=list)

    @model_validator(mode="after")
    def _stages_read_learners(self) -> Config:
        names = set(self.learners)
        for k, st in enumerate(self.stages):
            stage = _check_stage(st.model)
            missing = [i for i in stage.inputs if i not in self.learners]
            if missing:
                raise ValueError(f"stages[{k}] ({stage.name}) reads the maps of {missing}, not in learners "
                                 f"{self.learners}: add them to learners (and their nodes to the session)")
            if stage.name in names:
                raise ValueError(f"stages[{k}] is named {stage.name!r}, as a learner or another stage: a stream "
                                 f"name is one map")
            if abs(stage.params.resolution - self.resolution) > 1e-12:
                raise ValueError(f"stages[{k}] ({stage.name}) was trained at {stage.params.resolution} m cells, "
                                 f"the grid's resolution is {self.resolution}: give the stage's resolution")
            names.add(stage.name)
        return self

    @model_validator(mode="after")
    def _prior_fits(self) -> Config:
        if self.prior is None:
            return self
        if self.robots is not None:
            raise ValueError("prior: a grid of several robots (robots) fuses their maps, and would count the prior "
                             "once per robot: give it to a single-robot grid")
        m = _load_prior(self.prior.map)
        if abs(m.resolution - self.resolution) > 1e-12:
            raise ValueError(f"prior: {self.prior.map} has {m.resolution} m cells, the grid {self.resolution} m: "
                             f"give the grid its resolution, or resample the map")
        cells = np.asarray(m.origin, np.float64) / self.resolution
        if np.any(np.abs(cells - np.rint(cells)) > 1e-6):
            raise ValueError(f"prior: {self.prior.map}'s origin {list(m.origin)} is not on the grid's "
                             f"{self.resolution} m lattice: shift it by under a cell")
        return self

    @model_validator(mode="after")
    def _clamp_order(self) -> Config:
        if not self.clamp[0] < 0 < self.clamp[1]:
            raise ValueError(f"clamp must be [low < 0 < high], got {list(self.clamp)}")
        if self.extent is not None:
            x0, y0, x1, y1 = self.extent
            if not (x0 < x1 and y0 < y1):
                raise ValueError(f"extent must be [x0, y0, x1, y1] with x0 < x1 and y0 < y1, got {list(self.extent)}")
            size = snapshot_bytes(self.extent, self.resolution)
            if size > self.max_snapshot_bytes:
                raise ValueError(f"extent {list(self.extent)} m at {self.resolution} m makes snapshots of up to "
                                 f"{size} bytes > max_snapshot_bytes {self.max_snapshot_bytes}: give a smaller "
                                 f"extent or a coarser resolution")
        return self


def snapshot_bytes(extent, resolution: float) -> int:
    """The largest MapSnapshot an extent allows: whole tiles of the dense map, 5 bytes a cell."""
    x0, y0, x1, y1 = extent
    t = DEFAULT_TILE
    rows = (int(np.ceil(y1 / resolution)) - int(np.floor(y0 / resolution))) // t + 2
    cols = (int(np.ceil(x1 / resolution)) - int(np.floor(x0 / resolution))) // t + 2
    return rows * t * cols * t * SNAPSHOT_BYTES_PER_CELL


class Stream:
    """One robot's stream of one learner: its map and its bookkeeping."""

    def __init__(self, robot: str, name: str, cfg: Config):
        self.robot, self.name = robot, name
        self.id = f"{robot}/{name}"
        self.grid = TiledGrid(cfg.resolution, clamp=tuple(cfg.clamp))
        self.integrated = 0
        self.rejected: dict[str, int] = {}
        self.last_seq = -1
        self.models: dict[str, list[int]] = {}  # model hash -> [first seq, last seq]
        #: duplicates and lost of the ordered stream before this process (a restart)
        self.base_duplicated = 0
        self.base_lost = 0
        self.ordered = None  # framework.replay.OrderedStream
        #: the scan counts of ``maps_after`` whose map is still to be written, ascending
        self.due: list[int] = []

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    @property
    def duplicated(self) -> int:
        return self.base_duplicated + (self.ordered.duplicates if self.ordered else 0)

    @property
    def gaps_lost(self) -> int:
        return self.base_lost + (self.ordered.lost if self.ordered else 0)


class Run:
    """What the grid knows of one robot's run (its RunState messages)."""

    def __init__(self) -> None:
        self.last_seq: int | None = None
        self.done = False
        self.done_seq = -1  # the last_seq of the "done" state heard, if any


class GridNode(Node):
    Config = Config

    def setup(self) -> None:
        cfg: Config = self.config
        #: the robots whose patches it fuses, in the order their maps are added (fuse())
        self.robots = list(cfg.robots or [cfg.robot])
        self.streams = {(r, name): Stream(r, name, cfg) for r in self.robots for name in cfg.learners}
        self.refused: dict[str, int] = {}  # learners not mapped -> patches dropped (a new dict per new learner)
        self._refused_lock = threading.Lock()
        self.runs = {r: Run() for r in self.robots}
        self.checkpoint_errors = 0
        self.map_write_errors = 0
        self.stages = [_check_stage(st.model) for st in cfg.stages]  # its resolution checked with the config
        self._stage_due = [0.0] * len(self.stages)  # monotonic time of each stage's next live snapshot
        self._stage_made: dict = {}  # (stage, robot) -> (its inputs' state, its map): made once per state
        self.truth = None
        if cfg.world is not None:
            from irmap.framework.mapping.world import ground_truth, load_world

            self.truth = ground_truth(load_world(cfg.world), cfg.resolution)
        self.bounds = self._bounds()
        self.prior_cells = self._apply_prior() if cfg.prior is not None else 0  # a checkpoint, if any, replaces it
        self._progress_sent = {r: -1 for r in self.robots}
        self._ckpt_seq = -1  # the slowest stream's last seq in the last checkpoint
        self._ckpt_path = node_state_dir(self.ctx.out_dir, self.ctx.name) / "checkpoint.npz"
        self.checkpoints = 0
        self.restored_from: int | None = None
        if self._ckpt_path.exists():
            self._restore()
        for s in self.streams.values():  # after a restart, those whose scans were all in the checkpoint were written
            s.due = sorted(n for n in set(cfg.maps_after) if n > s.last_seq)
        for r in self.robots:
            self.ctx.subscribe(RunState, self._on_run, RunState.key_pattern(self.ctx.session, robot=r))
        self._ask_run_state()
        for s in self.streams.values():
            s.ordered = self.ctx.subscribe_stream(
                IsmPatch, self._on_patch, IsmPatch.key_pattern(self.ctx.session, robot=s.robot, learner=s.name),
                start_seq=s.last_seq + 1, gate=lambda patch, replayed=False, s=s: self._gate(s, patch, replayed),
                on_lost=lambda first, n, s=s: self._on_lost(s, first, n),
                declare=False)  # fed by the one subscriber below
        for r in self.robots:
            # one subscriber per robot, <robot>/ism/*: a mapped stream's patch goes to its ordered stream, any other
            # learner's is refused out loud (docs/protocol.md, "How a learner stream joins") on the bus thread,
            # before decoding. One callback a patch, not two.
            self.ctx.bus.subscribe(IsmPatch.key_pattern(self.ctx.session, robot=r), self._on_any_patch)
        # the current maps on request (`irmap map get|save`, a late-joining viewer): the fused maps under
        # `robot`, and with per_robot_maps each robot's under its own id
        self.ctx.serve(MapSnapshot.key_pattern(self.ctx.session, robot=cfg.robot), self._on_map_query)
        if self._per_robot:
            for r in self.robots:
                self.ctx.serve(MapSnapshot.key_pattern(self.ctx.session, robot=r),
                               lambda key, payload, r=r: self._on_map_query(key, payload, r))
        # where the grid stands, from the start (-1: nothing yet): a learner restarted before the grid's
        # first progress hears it, and resumes early enough; the simulator hears of every robot
        for r in self.robots:
            self._progress_sent[r] = min(s.last_seq for s in self._of_robot(r))
            self.ctx.publish(Progress(robot=r, node=self.ctx.name, seq=self._progress_sent[r]))

    @property
    def _per_robot(self) -> bool:
        """Each robot's maps apart as well (``per_robot_maps``, with several robots)."""
        return self.config.per_robot_maps and len(self.robots) > 1

    def _of_robot(self, robot: str) -> list[Stream]:
        return [s for s in self.streams.values() if s.robot == robot]

    def _of_learner(self, learner: str) -> list[Stream]:
        """The learner's streams, one per robot, in the order of ``robots``."""
        return [self.streams[(r, learner)] for r in self.robots]

    def _map(self, learner: str) -> TiledGrid:
        """The learner's map: its one robot's, or every robot's fused (occupancy.fuse)."""
        return fuse([s.grid for s in self._of_learner(learner)])

    def _on_any_patch(self, sample: Received) -> None:
        """A sample on ``<robot>/ism/*`` (a bus thread): one of a mapped stream goes to that stream (decoded,
        checked, queued for the node thread); one of a learner not in ``learners`` is refused and counted."""
        parts = sample.key.rsplit("/", 3)
        robot, learner = parts[-3], parts[-1]
        stream = self.streams.get((robot, learner))
        if stream is not None:
            stream.ordered.on_sample(sample)
            return
        k = codec.count_items(sample.payload, sample.encoding)  # a batch's patches, each counted
        with self._refused_lock:
            n = self.refused.get(learner, 0) + k
            if n == k:  # a new dict: status_extra() iterates the old one without a lock
                self.refused = {**self.refused, learner: n}
            else:
                self.refused[learner] = n
        self.ctx.counters.add_rejected(UNKNOWN_LEARNER, k)
        if n == k:
            self.ctx.log.warning(
                "refused stream %s: %s is not in %s.learners [%s]; add it to the manifest "
                "(nodes.%s.config.learners) to map it. Its patches are dropped and counted (%s)",
                sample.key.split("/", 2)[-1], learner, self.ctx.name, ", ".join(self.config.learners), self.ctx.name,
                UNKNOWN_LEARNER)
    def _apply_prior(self) -> int:
        """Every stream's grid starts from the prior map's known cells (inside the extent), their log-odds cut
        to +-weight; the cells it holds."""
        cfg: Config = self.config
        m = _load_prior(cfg.prior.map)
        cells = dense_cells(m.observed, m.origin, cfg.resolution)
        l = np.clip(m.logodds[m.observed], -cfg.prior.weight, cfg.prior.weight).astype(np.float32)
        i0, j0, i1, j1 = self.bounds
        inside = (cells[:, 0] >= i0) & (cells[:, 0] < i1) & (cells[:, 1] >= j0) & (cells[:, 1] < j1)
        if not inside.all():
            self.ctx.log.warning("prior %s: %d of its %d known cells lie outside the grid's extent and are left out",
                                 cfg.prior.map, int((~inside).sum()), len(cells))
        for s in self.streams.values():
            s.grid.integrate(cells[inside], l[inside])
        self.ctx.log.info("prior %s: every stream starts from its %d known cells (log-odds within +-%g)",
                          cfg.prior.map, int(inside.sum()), cfg.prior.weight)
        return int(inside.sum())

    def _bounds(self) -> tuple[int, int, int, int]:
        """Cells (i0, j0, i1, j1), end-exclusive, that a patch may touch; refused if its snapshot cannot fit."""
        cfg: Config = self.config
        res = cfg.resolution
        if cfg.extent is not None:
            x0, y0, x1, y1 = cfg.extent
        elif self.truth is not None:
            h, w = self.truth.occupied.shape
            ox, oy = self.truth.origin
            x0, y0, x1, y1 = ox - cfg.margin_m, oy - cfg.margin_m, ox + w * res + cfg.margin_m, oy + h * res + cfg.margin_m
        else:
            x0, y0, x1, y1 = DEFAULT_EXTENT
        b = (int(np.floor(y0 / res)), int(np.floor(x0 / res)), int(np.ceil(y1 / res)), int(np.ceil(x1 / res)))
        size = snapshot_bytes((x0, y0, x1, y1), res)
        if size > cfg.max_snapshot_bytes:
            raise ManifestError(
                f"{self.ctx.name}: the extent {[round(v, 3) for v in (x0, y0, x1, y1)]} m at {res} m makes snapshots "
                f"of up to {size} bytes > max_snapshot_bytes {cfg.max_snapshot_bytes}",
                ["give a smaller extent (grid.extent) or world, a coarser resolution, or raise max_snapshot_bytes"])
        return b

    def _ask_run_state(self) -> None:
        """Each robot's run so far (the simulator answers a query on its RunState key): a restarted grid learns
        how far the run got before any patch arrives."""
        for r in self.robots:
            try:
                replies = self.ctx.bus.query(RunState.key_pattern(self.ctx.session, robot=r), timeout=2.0)
            except Exception:
                continue
            for reply in replies:
                try:
                    self._on_run(codec.decode_as(RunState, reply.payload))
                except Exception:
                    continue

    def _on_run(self, msg: RunState) -> None:
        run = self.runs.get(msg.robot)
        if run is None:
            return
        # "running" states carry the last scan so far, "done" the last of all:
        # either bounds what should have been integrated if the run is cut short
        run.last_seq = max(run.last_seq if run.last_seq is not None else -1, msg.last_seq)
        if msg.state == "done":
            run.done, run.done_seq = True, msg.last_seq
        elif msg.last_seq > run.done_seq:
            run.done = False  # a simulator that said "done" and then went on was not done

    def _gate(self, s: Stream, patch: IsmPatch, replayed: bool = False) -> str | None:
        """Refuse a patch that no honest learner sends, before it takes its seq's place in its stream.

        So a bad patch never displaces the good one of the same scan: that one
        is integrated when it comes. A seq whose every copy is refused (a
        learner that sends cells beyond the extent) is replayed once, refused
        again, and counted lost. The seq bounds apply to live copies: a copy
        from the learner's ring is of a published scan (a restarted grid may
        not know how far the run went).
        """
        cfg: Config = self.config
        run = self.runs[s.robot]
        known = max(run.last_seq if run.last_seq is not None else -1, self._progress_sent[s.robot])
        reason = None
        if not replayed and run.done and patch.seq > known:
            reason = f"after_end: the run ended at scan {known}"
        elif not replayed and patch.seq > known + cfg.max_ahead:
            reason = f"seq_ahead: more than {cfg.max_ahead} scans past the last scan known published ({known})"
        elif abs(patch.resolution - cfg.resolution) > 1e-12:
            reason = (f"resolution: {patch.resolution} != grid resolution {cfg.resolution}: "
                      f"set the same resolution on {patch.learner} and {self.ctx.name}")
        elif len(patch.cells) > cfg.max_cells:
            reason = f"too_many_cells: {len(patch.cells)} cells > max_cells {cfg.max_cells}"
        elif len(patch.cells):
            i0, j0, i1, j1 = self.bounds
            lo, hi = cell_bounds(patch.cells)
            if lo[0] < i0 or lo[1] < j0 or hi[0] >= i1 or hi[1] >= j1:
                reason = (f"outside_extent: cells span rows {lo[0]}..{hi[0]}, columns {lo[1]}..{hi[1]}, beyond "
                          f"the grid's extent (rows {i0}..{i1 - 1}, columns {j0}..{j1 - 1})")
        if reason is not None:
            s.reject(reason.split(":")[0])
        return reason

    def _on_patch(self, patch: IsmPatch) -> None:
        s = self.streams[(patch.robot, patch.learner)]
        if s.due and patch.seq >= s.due[0]:  # every scan before it is in (or lost): the map after them
            self._write_after(s, patch.seq)
        s.grid.integrate(patch.cells, patch.logodds)
        s.integrated += 1
        span = s.models.setdefault(patch.model_hash, [patch.seq, patch.seq])
        span[0], span[1] = min(span[0], patch.seq), max(span[1], patch.seq)
        self._progress(s, patch.seq)

    def _on_lost(self, s: Stream, first: int, n: int) -> None:
        """Scans the stream will never have are processed too: a map due after them is written first (the
        progress may take a checkpoint past it)."""
        self._write_after(s, first + n)
        self._progress(s, first + n - 1)

    def _write_after(self, s: Stream, n_scans: int) -> None:
        """``maps/after_<N>/`` of every due N up to ``n_scans``: the stream's map holds the scans before N.
        One that cannot be written is logged and counted (``map_write_errors``), and the run goes on."""
        while s.due and s.due[0] <= n_scans:
            n = s.due.pop(0)
            folder = self.ctx.out_dir / "maps" / f"after_{n}"
            name = s.name if len(self.robots) == 1 else f"{s.name}.{s.robot}"
            try:
                folder.mkdir(parents=True, exist_ok=True)
                logodds, observed, origin = self._dense(s.grid)
                save_npz(folder / f"{name}.npz", logodds, observed, self.config.resolution, origin)
            except OSError as exc:
                self.map_write_errors += 1
                self.ctx.log.error("cannot write %s: %s", folder / f"{name}.npz", exc)
                continue
            self._stages_after(folder, "" if len(self.robots) == 1 else f".{s.robot}")

    def _stages_after(self, folder, suffix: str) -> None:
        """Each stage's ``after_<N>`` map, from its inputs' files in ``folder``, once every input has written
        its own (the files, not the live maps: those have moved on, and a restarted grid finds them there)."""
        for stage in self.stages:
            if not all(f.exists() for f in stage.input_files(folder, suffix)):
                continue
            target = folder / f"{stage.name}{suffix}.npz"
            try:
                m = stage.apply_files(folder, tuple(self.config.clamp), suffix)
                save_npz(target, m.logodds, m.observed, self.config.resolution, m.origin)
            except OSError as exc:
                self.map_write_errors += 1
                self.ctx.log.error("cannot write %s: %s", target, exc)

    def _stage_dense(self, stage: ServedStage, robot: str | None = None, dense_of: dict | None = None):
        """A stage's current map, as :meth:`_dense` gives a learner's: over the fused maps, or one robot's
        (``dense_of``: the inputs' dense maps where they are made already, by learner)."""
        state = tuple((st.integrated, st.last_seq) for i in stage.inputs
                      for st in (self._of_learner(i) if robot is None else [self.streams[(robot, i)]]))
        made = self._stage_made.get((stage.name, robot))
        if made is not None and made[0] == state:  # nothing new since (close() then metrics(), a query)
            return made[1]
        dense_of = dense_of or {}
        res = self.config.resolution
        maps = []
        for i in stage.inputs:
            if i not in dense_of:
                dense_of[i] = self._dense(self._map(i) if robot is None else self.streams[(robot, i)].grid)
            l, o, origin = dense_of[i]
            maps.append(DenseMap(l, o, res, np.asarray(origin)))
        m = stage.apply(maps, tuple(self.config.clamp))
        dense = m.logodds, m.observed, tuple(float(v) for v in m.origin)
        self._stage_made[(stage.name, robot)] = (state, dense)
        return dense

    def _stage_views(self, robot: str | None = None, stages: list[ServedStage] | None = None,
                     dense_of: dict | None = None) -> list[tuple[str, ServedStage, list[Stream], object]]:
        """(bus robot, stage, its input streams, its dense map) per stage (of ``stages``, default all): over the
        fused maps, or one robot's."""
        out = []
        for stage in self.stages if stages is None else stages:
            streams = [st for i in stage.inputs
                       for st in (self._of_learner(i) if robot is None else [self.streams[(robot, i)]])]
            out.append((robot or self.config.robot, stage, streams, self._stage_dense(stage, robot, dense_of)))
        return out

    def _progress(self, s: Stream, seq: int) -> None:
        """Tell the simulator the last scan of the robot every stream of it has processed (at most
        CHECKPOINT_LEAD past the checkpoint, which is of every stream)."""
        s.last_seq = max(s.last_seq, seq)
        if min(st.last_seq for st in self.streams.values()) >= self._ckpt_seq + self.config.checkpoint_every:
            self.checkpoint()
        done = min(min(st.last_seq for st in self._of_robot(s.robot)), self._ckpt_seq + CHECKPOINT_LEAD)
        if done > self._progress_sent[s.robot]:
            self._progress_sent[s.robot] = done
            # every robot's at once: the simulator paces on the slowest robot a consumer reports, and must
            # hear of them all from the first report it gets (one it missed at the start included)
            for r in self.robots:
                self.ctx.publish(Progress(robot=r, node=self.ctx.name, seq=self._progress_sent[r]))

    # -- checkpoints -------------------------------------------------------------
    def checkpoint(self) -> None:
        """Write the whole state in one rename (framework.statefile); a SIGKILL leaves the previous one."""
        streams, arrays = {}, {}
        for n, s in enumerate(self.streams.values()):
            streams[s.id] = {"last_seq": s.last_seq, "integrated": s.integrated, "rejected": s.rejected,
                             "models": s.models, "duplicated": s.duplicated, "lost": s.gaps_lost}
            for k, v in s.grid.to_arrays().items():
                arrays[f"s{n}_{k}"] = v
        runs = {r: {"last_seq": run.last_seq, "done": run.done, "done_seq": run.done_seq} for r, run in self.runs.items()}
        meta = {"version": CHECKPOINT_VERSION, "streams": streams, "order": [s.id for s in self.streams.values()],
                "runs": runs, "checkpoints": self.checkpoints + 1,
                "rejected_by": self.ctx.counters.snapshot()["rejected_by"], "refused": self._refused_copy()}
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
        try:
            write_atomic(self._ckpt_path, buf.getvalue())
        except OSError as exc:
            # no progress beyond CHECKPOINT_LEAD past the last good one: the run stalls and fails
            # (stall_timeout_s) rather than go on unprotected
            self.checkpoint_errors += 1
            if self.checkpoint_errors == 1:
                self.ctx.log.error("cannot write the checkpoint %s: %s (is the output folder full or read-only?)",
                                   self._ckpt_path, exc.strerror or exc)
            return
        self.checkpoints += 1
        self._ckpt_seq = min(s.last_seq for s in self.streams.values())

    def _restore(self) -> None:
        order = [s.id for s in self.streams.values()]
        with np.load(self._ckpt_path, allow_pickle=False) as z:
            meta = json.loads(z["meta"].tobytes().decode())
            if meta.get("version") != CHECKPOINT_VERSION or meta.get("order") != order:
                self.ctx.log.warning("checkpoint %s is of another version or stream list: starting empty", self._ckpt_path)
                return
            for n, s in enumerate(self.streams.values()):
                m = meta["streams"][s.id]
                s.grid.load_arrays(z[f"s{n}_keys"], z[f"s{n}_logodds"], z[f"s{n}_observed"])
                s.last_seq, s.integrated, s.rejected = int(m["last_seq"]), int(m["integrated"]), dict(m["rejected"])
                s.models = {h: list(v) for h, v in m["models"].items()}
                s.base_duplicated, s.base_lost = int(m["duplicated"]), int(m["lost"])
        for r, m in meta["runs"].items():
            run = self.runs[r]
            run.last_seq, run.done, run.done_seq = m["last_seq"], bool(m["done"]), int(m["done_seq"])
        self.refused = {k: int(v) for k, v in meta.get("refused", {}).items()}
        self.checkpoints = int(meta["checkpoints"])
        self._ckpt_seq = min(s.last_seq for s in self.streams.values())
        self.restored_from = self._ckpt_seq
        self.ctx.log.info("restored checkpoint %d: every stream up to scan %d, %s", self.checkpoints, self._ckpt_seq,
                          ", ".join(f"{s.id} {s.integrated} integrated" for s in self.streams.values()))

    def _dense(self, grid: TiledGrid) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        """A map cropped to its observed cells (tiles are coarser than that)."""
        logodds, observed, origin = grid.dense()
        if not observed.any():
            return np.zeros((0, 0), np.float32), np.zeros((0, 0), bool), (0.0, 0.0)
        rows, cols = np.nonzero(observed.any(axis=1))[0], np.nonzero(observed.any(axis=0))[0]
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        res = self.config.resolution
        return logodds[r0:r1, c0:c1], observed[r0:r1, c0:c1], (origin[0] + c0 * res, origin[1] + r0 * res)

    def _maps(self, robot: str | None = None) -> list[tuple[str, str, list[Stream], TiledGrid]]:
        """(bus robot, learner, streams, map) per learner: the fused maps (``robot`` None), or one robot's."""
        if robot is None:
            return [(self.config.robot, name, self._of_learner(name), self._map(name)) for name in self.config.learners]
        return [(robot, name, [self.streams[(robot, name)]], self.streams[(robot, name)].grid)
                for name in self.config.learners]

    def snapshot(self, robot: str, learner: str, streams: list[Stream], dense) -> MapSnapshot:
        logodds, observed, origin = dense
        return MapSnapshot(robot=robot, learner=learner, seq=min(s.last_seq for s in streams),
                           resolution=self.config.resolution, origin=np.asarray(origin, dtype=np.float64),
                           logodds=logodds, observed=observed.astype(np.uint8))

    def _on_map_query(self, key: str, _payload: bytes, robot: str | None = None) -> list[MapSnapshot]:
        learner = key.rsplit("/", 1)[-1]
        out = [self.snapshot(r, name, streams, self._dense(grid)) for r, name, streams, grid in self._maps(robot)
               if learner in ("*", "**", name)]
        if any(learner in ("*", "**", st.name) for st in self.stages):
            out += [self.snapshot(r, st.name, streams, dense) for r, st, streams, dense in self._stage_views(robot)
                    if learner in ("*", "**", st.name)]
        return out

    def _publish_snapshots(self) -> None:
        views = [(robot, learner, streams, self._dense(grid)) for robot, learner, streams, grid in
                 self._maps() + [m for r in (self.robots if self._per_robot else ()) for m in self._maps(r)]]
        stage_names = {st.name: st.inputs for st in self.stages}
        now = time.monotonic()
        due = [st for k, st in enumerate(self.stages) if now >= self._stage_due[k]]  # each at its own pace
        for k, st in enumerate(self.stages):
            if st in due:
                self._stage_due[k] = now + self.config.stages[k].every_s
        for robot in [None, *(self.robots if self._per_robot else ())] if due else ():
            bus_robot = robot or self.config.robot
            made = {learner: dense for r, learner, _, dense in views if r == bus_robot}  # not densified twice
            views += [(r, st.name, streams, dense) for r, st, streams, dense in self._stage_views(robot, due, made)]
        for robot, learner, streams, dense in views:  # the dense map once per map and tick: snapshot and score
            self.ctx.publish(self.snapshot(robot, learner, streams, dense), lossless=False)
            q = self._fitness(dense)
            if q and np.isfinite(q["fitness_all"]) and np.isfinite(q["fitness_occupied"]):
                # a stage's scans are its inputs' (each robot's once): the fewest any input integrated
                integrated = (sum(s.integrated for s in streams) if learner not in stage_names else
                              min(sum(s.integrated for s in streams if s.name == i) for i in stage_names[learner]))
                self.ctx.publish(MapQuality(robot=robot, learner=learner, seq=min(s.last_seq for s in streams),
                                            scans_integrated=integrated,
                                            fitness_all=q["fitness_all"], fitness_occupied=q["fitness_occupied"],
                                            coverage=q["coverage"]),
                                 lossless=False)

    def run(self) -> int:
        self.ctx.spin(period=1.0 / self.config.snapshot_hz, tick=self._publish_snapshots)
        return 0

    def _fitness(self, dense) -> dict:
        if self.truth is None:
            return {}
        logodds, observed, origin = dense
        out = map_fitness(logodds, observed, origin, self.config.resolution, self.truth.lookup, self.truth.inside)
        # coverage: the share of the ground truth's cells (arena and walls) observed
        res, t = self.config.resolution, self.truth
        i, j = (dense_cells(observed, origin, res) - (t.i0, t.j0)).T
        h, w = t.occupied.shape
        out["coverage"] = float(np.count_nonzero((i >= 0) & (i < h) & (j >= 0) & (j < w)) / (h * w))
        return out

    def close(self) -> None:
        if getattr(self, "streams", None) and hasattr(self, "_ckpt_path"):
            self.checkpoint()  # a restart after a clean stop (a later crash of the session) loses nothing either
            for s in self.streams.values():  # the lengths the run reached to its last scan
                self._write_after(s, s.last_seq + 1)
        maps = self.ctx.out_dir / "maps"
        maps.mkdir(parents=True, exist_ok=True)
        if not getattr(self, "streams", None):
            return
        for name in self.config.learners:
            self._save(maps / name, self._dense(self._map(name)), ros=True)
            if len(self.robots) > 1:
                for r in self.robots:  # each robot's own map beside the fused one
                    self._save(maps / f"{name}.{r}", self._dense(self.streams[(r, name)].grid), ros=False)
        for _, stage, _, dense in self._stage_views():
            self._save(maps / stage.name, dense, ros=True)
        for r in self.robots if len(self.robots) > 1 else ():  # each robot's own, as a learner's
            for _, stage, _, dense in self._stage_views(r):
                self._save(maps / f"{stage.name}.{r}", dense, ros=False)
        self.ctx.log.info("maps written to %s", maps)
        for learner, n in sorted(self._refused_copy().items()):
            self.ctx.log.warning("refused stream %s: %d patches dropped, not in %s.learners",
                                 learner, n, self.ctx.name)

    def _save(self, stem, dense, ros: bool) -> None:
        """``stem.npz``, ``stem.png`` (the map beside the ground truth) and, with ``ros``, the ROS map_server pair."""
        logodds, observed, origin = dense
        res = self.config.resolution
        save_npz(stem.with_name(stem.name + ".npz"), logodds, observed, res, origin)
        if not observed.any():
            self.ctx.log.warning("%s integrated nothing: no ROS map written", stem.name)
            return
        if ros:
            save_ros_map(stem, logodds, observed, res, origin)
        panels = [map_rgb(logodds, observed)]
        if self.truth is not None:
            panels.append(truth_on(observed.shape, origin, res, self.truth.lookup))
        write_png(stem.with_name(stem.name + ".png"), side_by_side(panels))

    def _stream_metrics(self, streams: list[Stream]) -> dict:
        expected = 0
        for s in streams:
            # a lower bound when the run is cut short (the last second's RunState)
            run = self.runs[s.robot]
            expected += max(run.last_seq if run.last_seq is not None else -1, s.last_seq) + 1
        integrated = sum(s.integrated for s in streams)
        rejected: dict[str, int] = {}
        models: dict[str, list[int]] = {}
        for s in streams:
            for k, v in s.rejected.items():
                rejected[k] = rejected.get(k, 0) + v
            for h, (a, b) in s.models.items():
                span = models.setdefault(h, [a, b])
                span[0], span[1] = min(span[0], a), max(span[1], b)
        return {
            "scans_integrated": integrated,
            "scans_lost": max(0, expected - integrated),
            "scans_duplicated": sum(s.duplicated for s in streams),
            "scans_replayed": sum(s.ordered.replayed if s.ordered else 0 for s in streams),
            "patches_rejected": sum(rejected.values()),
            "rejected": rejected,
            "models": {h: {"first_seq": a, "last_seq": b} for h, (a, b) in models.items()},
        }

    def metrics(self) -> dict:
        out = {}
        for name in self.config.learners if getattr(self, "streams", None) else ():
            streams = self._of_learner(name)
            m = self._stream_metrics(streams)
            grid = self._map(name)
            m["cells_observed"] = int(grid.n_observed)
            m.update(self._fitness(self._dense(grid)))
            if len(streams) > 1:
                m["robots"] = {}
                for s in streams:
                    part = self._stream_metrics([s])
                    part["cells_observed"] = int(s.grid.n_observed)
                    part.update(self._fitness(self._dense(s.grid)))
                    m["robots"][s.robot] = part
            out[name] = m
        stages = {}
        for _, stage, streams, dense in (self._stage_views() if getattr(self, "streams", None) else ()):
            stages[stage.name] = {"inputs": stage.inputs, "model_hash": stage.hash,
                                  "cells_observed": int(np.count_nonzero(dense[1])), **self._fitness(dense)}
        refused = self._refused_copy() if hasattr(self, "refused") else {}
        grid = {"checkpoints": getattr(self, "checkpoints", 0), "map_write_errors": getattr(self, "map_write_errors", 0),
                "restored_from_seq": getattr(self, "restored_from", None), "refused_streams": refused}
        if self.config.prior is not None:
            grid["prior"] = {"map": str(self.config.prior.map), "weight": self.config.prior.weight,
                             "cells": getattr(self, "prior_cells", 0)}
        return {**({"stages": stages} if stages else {}), "streams": out, "grids": {self.ctx.name: grid}}

    def _refused_copy(self) -> dict[str, int]:
        with self._refused_lock:
            return dict(self.refused)

    def status_extra(self) -> dict[str, float]:
        extra = {f"{name}.integrated": float(sum(s.integrated for s in self._of_learner(name)))
                 for name in self.config.learners}
        extra.update({f"{learner}.refused": float(n) for learner, n in self.refused.items()})
        return extra


NODE = GridNode
