"""``classic``: the hand-written inverse sensor model as a node (the paper's Figure 9(a)).

For every ``Scan`` it publishes one ``IsmPatch`` on ``<robot>/ism/<node name>``
and a ``Progress``. No learning: see :mod:`plugins.classic_ism`. With
``range_model`` (a file written by ``irmap calibrate``) ranges come from the
calibrated range model instead of the lookup table; the file's sha256 is part
of the model hash, so maps made with different range models never mix.
"""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from irmap.framework.messages import IsmPatch, Name, Progress, Scan
from irmap.framework.node import Node
from irmap.framework.mapping.khepera3 import PAPER_RESOLUTION
from irmap.framework.mapping.range_model import RangeModelFile


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    robot: Name = "k3"
    resolution: Annotated[float, Field(gt=0)] = PAPER_RESOLUTION
    #: which pose places the patch: the true pose (the paper assumes known poses) or odometry
    pose: Literal["true", "odom"] = "true"
    #: range model JSON of ``irmap calibrate`` (docs/calibration.md); None: invert the lookup table
    range_model: RangeModelFile | None = None


def build_ism(cfg: Config):
    """The inverse sensor model a config describes, and its model hash (range model file included)."""
    from irmap.plugins.classic_ism import ClassicISM

    if cfg.range_model is None:
        ism = ClassicISM(resolution=cfg.resolution)
    else:
        ism = ClassicISM.from_range_model(cfg.range_model, resolution=cfg.resolution)
    params = json.dumps({"model": "classic", "resolution": cfg.resolution, **ism.params()}, sort_keys=True)
    return ism, "classic-" + hashlib.sha256(params.encode()).hexdigest()[:16]


class ClassicNode(Node):
    Config = Config

    def setup(self) -> None:
        cfg: Config = self.config
        self.ism, self.model_hash = build_ism(cfg)
        self.last_seq = -1
        # every scan once, in order; after a restart, from the slowest consumer's progress on (framework/replay.py)
        self.ctx.subscribe_stream(Scan, self._on_scan, Scan.key_pattern(self.ctx.session, robot=cfg.robot),
                                  start_seq=self.ctx.resume_point(cfg.robot))

    def _on_scan(self, scan: Scan) -> None:
        cfg: Config = self.config
        pose = scan.pose_true if cfg.pose == "true" else scan.pose_odom
        cells, logodds = self.ism.patch(scan.ir, pose)
        self.ctx.publish(IsmPatch(robot=cfg.robot, seq=scan.seq, learner=self.ctx.name, model_hash=self.model_hash,
                                  resolution=cfg.resolution, cells=cells, logodds=logodds))
        self.last_seq = scan.seq
        self.ctx.publish(Progress(robot=cfg.robot, node=self.ctx.name, seq=scan.seq))

    def status_extra(self) -> dict[str, float]:
        return {"seq": float(self.last_seq)}


NODE = ClassicNode
