"""``classic``: the hand-written inverse sensor model as a node (the paper's Figure 9(a)).

For every ``Scan`` it publishes one ``IsmPatch`` on ``<robot>/ism/<node name>``
and a ``Progress``. No learning: see :mod:`plugins.classic_ism`. With
``range_model`` (a file written by ``irmap calibrate``) ranges come from the
calibrated range model instead of the lookup table; the file's sha256 is part
of the model hash, so maps made with different range models never mix.

The robot's sensor poses and lookup table come from its description, asked of
the bus when the first scan arrives (``NodeContext.robot_description``): the node
needs no robot file. A scan whose robot has no description, whose reading count
is not the description's, or whose robot the range model was not calibrated for,
is refused with a logged reason and counted lost.
"""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from irmap.framework.mapping.robot import RobotDescription
from irmap.framework.messages import DEFAULT_ROBOT_ID, IsmPatch, Name, Progress, Scan
from irmap.framework.node import Node
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.range_model import RangeModelFile


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    robot: Name = DEFAULT_ROBOT_ID
    #: the ``learner`` of its patches (key ``<robot>/ism/<learner>``); default the node's name. Nodes of
    #: different robots (a world with ``robots:``) give the same one, and a grid fuses their maps
    learner: Name | None = None
    resolution: Annotated[float, Field(gt=0)] = PAPER_RESOLUTION
    #: which pose places the patch: the true pose (the paper assumes known poses) or odometry
    pose: Literal["true", "odom"] = "true"
    #: range model JSON of ``irmap calibrate`` (docs/calibration.md); None: invert the lookup table
    range_model: RangeModelFile | None = None
    #: which cells its patches hold: ``both`` (the model), or one half of its evidence, ``hits`` (the cells
    #: where a beam ended) or ``free`` (those it crossed): inputs for a map stage that reads them apart
    evidence: Literal["both", "hits", "free"] = "both"


def build_ism(cfg: Config, robot: RobotDescription | None = None):
    """The inverse sensor model a config describes for a robot (default the Khepera III), and its model
    hash (range model file included; ValueError: a range model calibrated for another robot)."""
    from irmap.plugins.classic_ism import ClassicISM

    if cfg.range_model is None:
        ism = ClassicISM(resolution=cfg.resolution, robot=robot, evidence=cfg.evidence)
    else:
        ism = ClassicISM.from_range_model(cfg.range_model, resolution=cfg.resolution, robot=robot,
                                          evidence=cfg.evidence)
    fields = {"model": "classic", "resolution": cfg.resolution, **ism.params()}
    if ism.robot.name != "khepera3":  # the Khepera III's hash is the one it had before robots were data
        fields["robot"] = ism.robot.content_hash
    params = json.dumps(fields, sort_keys=True)
    return ism, "classic-" + hashlib.sha256(params.encode()).hexdigest()[:16]


class ClassicNode(Node):
    Config = Config

    def setup(self) -> None:
        cfg: Config = self.config
        self.ism = None  # built for the robot's description at the first scan
        self._refused: str | None = None  # why it cannot be built for that robot
        self.model_hash = ""
        self.last_seq = -1
        # every scan once, in order; after a restart, from the slowest consumer's progress on (framework/replay.py)
        self.ctx.subscribe_stream(Scan, self._on_scan, Scan.key_pattern(self.ctx.session, robot=cfg.robot),
                                  start_seq=self.ctx.resume_point(cfg.robot), gate=self._gate,
                                  on_lost=self._lost, many=self._on_scans)

    def _lost(self, first: int, n: int) -> None:
        """A refused or lost scan is processed too: the simulator's pacing must not wait for it."""
        self.last_seq = max(self.last_seq, first + n - 1)
        self.ctx.publish(Progress(robot=self.config.robot, node=self.ctx.name, seq=self.last_seq))

    def _gate(self, scan: Scan, _replayed: bool = False) -> str | None:
        """Why a scan cannot be mapped (its robot is unknown or is not what it says), or None."""
        robot, why = self.ctx.scan_robot(scan)
        if why is not None:
            return why
        if self.ism is None and self._refused is None:
            try:
                self.ism, self.model_hash = build_ism(self.config, robot)
            except ValueError as exc:  # the robot's description is the session's: refused once, refused always
                self._refused = f"wrong_robot: {exc}"
        return self._refused

    def _on_scan(self, scan: Scan) -> None:
        self._on_scans([scan])

    def _on_scans(self, scans: list[Scan]) -> None:
        """Scans that arrived together: their patches go out together (docs/protocol.md "Batches"), then one Progress."""
        cfg: Config = self.config
        for scan in scans:
            pose = scan.pose_true if cfg.pose == "true" else scan.pose_odom
            cells, logodds = self.ism.patch(scan.ir, pose)
            self.ctx.publish(IsmPatch(robot=cfg.robot, seq=scan.seq, learner=cfg.learner or self.ctx.name,
                                      model_hash=self.model_hash, resolution=cfg.resolution, cells=cells,
                                      logodds=logodds), batch=True)
        self.last_seq = scans[-1].seq
        self.ctx.publish(Progress(robot=cfg.robot, node=self.ctx.name, seq=self.last_seq))

    def status_extra(self) -> dict[str, float]:
        return {"seq": float(self.last_seq)}


NODE = ClassicNode
