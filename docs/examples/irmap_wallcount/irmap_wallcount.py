"""``wallcount``: counts the scans in which an IR sensor sees a wall close by.

A raw reading of ``threshold`` or more makes a scan "near a wall" (200 is
about 7 cm from a white wall). The simulator paces itself on this node, so
the node publishes a ``Progress`` after every scan it has handled.
"""

from pydantic import BaseModel, ConfigDict

from irmap.framework.messages import Name, Progress, Scan
from irmap.framework.node import Node


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt key is an error

    robot: Name = "k3"
    threshold: float = 200.0


class WallCount(Node):
    Config = Config

    def setup(self) -> None:  # before the node is alive: no scan is missed
        self.scans = self.near = 0
        key = Scan.key_pattern(self.ctx.session, robot=self.config.robot)
        self.ctx.subscribe(Scan, self.on_scan, key)

    def on_scan(self, scan: Scan) -> None:  # in the node's thread, in order
        self.scans += 1
        if scan.ir.max() >= self.config.threshold:
            self.near += 1
        # every scan up to scan.seq is done: the simulator may go on
        done = Progress(robot=self.config.robot, node=self.ctx.name, seq=scan.seq)
        self.ctx.publish(done)

    def metrics(self) -> dict:  # metrics.json: nodes.<name>.scans, ...
        return {"scans": self.scans, "near_wall": self.near}

    def status_extra(self) -> dict[str, float]:  # `irmap nodes`
        return {"near_wall": float(self.near)}


NODE = WallCount
