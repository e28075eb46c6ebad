"""``grid``: log-odds accumulation of ISM patches, one map per learner stream.

Subscribes to ``<robot>/ism/<learner>`` for each learner it maps, integrates
each scan's patch once (the paper's equation 8 with a prior of 0.5), counts
duplicates and gaps, publishes a ``MapSnapshot`` per stream at a modest rate
(and, when it knows the world, a ``MapQuality``: the live fitness of equation 10)
and a ``Progress`` (the last scan integrated by every stream) for the
simulator's flow control. When its run ends it writes
``<out>/maps/<learner>.npz`` and the ROS map_server pair, and, when it knows
the world, scores each map with the paper's equation (10).
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from framework.messages import IsmPatch, MapQuality, MapSnapshot, Name, Progress, RunState
from framework.node import Node
from framework.png import write_png
from plugins.map_image import map_rgb, side_by_side, truth_on
from plugins.occupancy import DEFAULT_CLAMP, TiledGrid, map_fitness, save_npz, save_ros_map
from sim_pybullet.khepera3 import PAPER_RESOLUTION
from sim_pybullet.world import WorldFile


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    robot: Name = "k3"
    #: learner streams to map (node names of ISM nodes), each into its own grid
    learners: Annotated[list[Name], Field(min_length=1)]
    resolution: Annotated[float, Field(gt=0)] = PAPER_RESOLUTION
    #: log-odds clamping bounds [low, high]
    clamp: tuple[float, float] = DEFAULT_CLAMP
    #: world file for live ground truth and fitness (optional)
    world: WorldFile | None = None
    #: map snapshots per second per stream (for viewers and late joiners)
    snapshot_hz: Annotated[float, Field(gt=0)] = 1.0

    @model_validator(mode="after")
    def _clamp_order(self) -> Config:
        if not self.clamp[0] < 0 < self.clamp[1]:
            raise ValueError(f"clamp must be [low < 0 < high], got {list(self.clamp)}")
        return self


class Stream:
    """One learner's map and its bookkeeping."""

    def __init__(self, name: str, cfg: Config):
        self.name = name
        self.grid = TiledGrid(cfg.resolution, clamp=tuple(cfg.clamp))
        self.integrated: set[int] = set()
        self.duplicated = 0
        self.rejected = 0
        self.last_seq = -1
        self.models: dict[str, list[int]] = {}  # model hash -> [first seq, last seq]


class GridNode(Node):
    Config = Config

    def setup(self) -> None:
        cfg: Config = self.config
        self.streams = {name: Stream(name, cfg) for name in cfg.learners}
        self.run_last_seq: int | None = None
        self.truth = None
        if cfg.world is not None:
            from sim_pybullet.world import ground_truth, load_world

            self.truth = ground_truth(load_world(cfg.world), cfg.resolution)
        for name in cfg.learners:
            self.ctx.subscribe(IsmPatch, self._on_patch,
                               IsmPatch.key_pattern(self.ctx.session, robot=cfg.robot, learner=name))
        self.ctx.subscribe(RunState, self._on_run, RunState.key_pattern(self.ctx.session, robot=cfg.robot))
        # the current maps on request (`irmap map get|save`, a late-joining viewer)
        self.ctx.serve(MapSnapshot.key_pattern(self.ctx.session, robot=cfg.robot), self._on_map_query)
        self._progress_sent = -1

    def _on_run(self, msg: RunState) -> None:
        # "running" states carry the last scan so far, "done" the last of all:
        # either bounds what should have been integrated if the run is cut short
        self.run_last_seq = max(self.run_last_seq if self.run_last_seq is not None else -1, msg.last_seq)

    def _on_patch(self, patch: IsmPatch) -> None:
        s = self.streams[patch.learner]
        if abs(patch.resolution - self.config.resolution) > 1e-12:
            s.rejected += 1
            self.ctx.reject(patch.key(self.ctx.session),
                            ValueError(f"resolution {patch.resolution} != grid resolution {self.config.resolution}: "
                                       f"set the same resolution on {patch.learner} and {self.ctx.name}"))
            self._progress(s, patch.seq)  # refused is processed too: the run must not stall on it
            return
        if patch.seq in s.integrated:
            s.duplicated += 1
            return
        s.grid.integrate(patch.cells, patch.logodds)
        s.integrated.add(patch.seq)
        span = s.models.setdefault(patch.model_hash, [patch.seq, patch.seq])
        span[0], span[1] = min(span[0], patch.seq), max(span[1], patch.seq)
        self._progress(s, patch.seq)

    def _progress(self, s: Stream, seq: int) -> None:
        """Tell the simulator the last scan every stream has processed."""
        s.last_seq = max(s.last_seq, seq)
        done = min(st.last_seq for st in self.streams.values())
        if done > self._progress_sent:
            self._progress_sent = done
            self.ctx.publish(Progress(robot=self.config.robot, node=self.ctx.name, seq=done))

    def _dense(self, s: Stream) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        """The stream's map cropped to its observed cells (tiles are coarser than that)."""
        logodds, observed, origin = s.grid.dense()
        if not observed.any():
            return np.zeros((0, 0), np.float32), np.zeros((0, 0), bool), (0.0, 0.0)
        rows, cols = np.nonzero(observed.any(axis=1))[0], np.nonzero(observed.any(axis=0))[0]
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        res = self.config.resolution
        return logodds[r0:r1, c0:c1], observed[r0:r1, c0:c1], (origin[0] + c0 * res, origin[1] + r0 * res)

    def snapshot(self, s: Stream, dense=None) -> MapSnapshot:
        logodds, observed, origin = dense or self._dense(s)
        return MapSnapshot(robot=self.config.robot, learner=s.name, seq=s.last_seq, resolution=self.config.resolution,
                           origin=np.asarray(origin, dtype=np.float64), logodds=logodds,
                           observed=observed.astype(np.uint8))

    def _on_map_query(self, key: str, _payload: bytes) -> list[MapSnapshot]:
        learner = key.rsplit("/", 1)[-1]
        return [self.snapshot(s) for name, s in self.streams.items() if learner in ("*", "**", name)]

    def _publish_snapshots(self) -> None:
        for s in self.streams.values():
            dense = self._dense(s)  # once per stream and tick: the snapshot and its score share it
            self.ctx.publish(self.snapshot(s, dense), lossless=False)
            q = self._fitness(s, dense)
            if q and np.isfinite(q["fitness_all"]) and np.isfinite(q["fitness_occupied"]):
                self.ctx.publish(MapQuality(robot=self.config.robot, learner=s.name, seq=s.last_seq,
                                            scans_integrated=len(s.integrated), fitness_all=q["fitness_all"],
                                            fitness_occupied=q["fitness_occupied"], coverage=q["coverage"]),
                                 lossless=False)

    def run(self) -> int:
        self.ctx.spin(period=1.0 / self.config.snapshot_hz, tick=self._publish_snapshots)
        return 0

    def _fitness(self, s: Stream, dense=None) -> dict:
        if self.truth is None:
            return {}
        logodds, observed, origin = dense or self._dense(s)
        out = map_fitness(logodds, observed, origin, self.config.resolution, self.truth.lookup, self.truth.inside)
        # coverage: the share of the ground truth's cells (arena and walls) observed
        res, t = self.config.resolution, self.truth
        rows, cols = np.nonzero(observed)
        i = rows + int(round(origin[1] / res)) - t.i0
        j = cols + int(round(origin[0] / res)) - t.j0
        h, w = t.occupied.shape
        out["coverage"] = float(np.count_nonzero((i >= 0) & (i < h) & (j >= 0) & (j < w)) / (h * w))
        return out

    def close(self) -> None:
        maps = self.ctx.out_dir / "maps"
        maps.mkdir(parents=True, exist_ok=True)
        for s in getattr(self, "streams", {}).values():
            logodds, observed, origin = self._dense(s)
            save_npz(maps / f"{s.name}.npz", logodds, observed, self.config.resolution, origin)
            if observed.any():
                save_ros_map(maps / s.name, logodds, observed, self.config.resolution, origin)
                panels = [map_rgb(logodds, observed)]
                if self.truth is not None:
                    panels.append(truth_on(observed.shape, origin, self.config.resolution, self.truth.lookup))
                write_png(maps / f"{s.name}.png", side_by_side(panels))
            else:
                self.ctx.log.warning("stream %s integrated nothing: no ROS map written", s.name)
        self.ctx.log.info("maps written to %s", maps)

    def metrics(self) -> dict:
        out = {}
        for s in getattr(self, "streams", {}).values():
            # a lower bound when the run is cut short (the last second's RunState)
            expected = max(self.run_last_seq if self.run_last_seq is not None else -1, s.last_seq) + 1
            m = {
                "scans_integrated": len(s.integrated),
                "scans_lost": max(0, expected - len(s.integrated)),
                "scans_duplicated": s.duplicated,
                "patches_rejected": s.rejected,
                "cells_observed": int(s.grid.n_observed),
                "models": {h: {"first_seq": a, "last_seq": b} for h, (a, b) in s.models.items()},
            }
            m.update(self._fitness(s))
            out[s.name] = m
        return {"streams": out}

    def status_extra(self) -> dict[str, float]:
        return {f"{s.name}.integrated": float(len(s.integrated)) for s in self.streams.values()}


NODE = GridNode
