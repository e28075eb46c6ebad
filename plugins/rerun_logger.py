"""``rerun``: records the session to ``<out>/session.rrd`` and can stream it to viewers.

Subscribes to scans, ISM patches, map snapshots, map qualities, node statuses
and run states and logs them through :class:`plugins.rerun_view.RerunView`,
with simulated time as the timeline. The recording goes to every sink at once:
the file always; a running viewer (``connect``); and, with ``serve``, a gRPC
server of its own plus the web viewer, whose address the node logs at start
and writes to ``metrics.json``. The server keeps what was logged
(``server_memory_limit``), so a viewer that opens late still gets the session
from its first scan: nothing waits for a viewer.

It never slows the pipeline: it is not a flow-control consumer; when it falls
behind it drops messages and counts them (``max_pending``); maps, the large
messages, are logged at most ``map_hz`` times a second per learner (the latest
one wins, and the last of the run is logged when the node closes).
"""

from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path
from typing import Annotated
from urllib.parse import quote

from pydantic import BaseModel, ConfigDict, Field

from framework.bus import LOOPBACK, free_port
from framework.messages import IsmPatch, MapQuality, MapSnapshot, Name, NodeStatus, RunState, Scan
from framework.node import Node
from sim_pybullet.khepera3 import PAPER_RESOLUTION
from sim_pybullet.world import WorldFile

Port = Annotated[int, Field(ge=0, le=65535)]
#: at most this long (s) after a stop, messages still queued are recorded (well within a node's grace_s)
DRAIN_S = 3.0


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    robot: Name = "k3"
    #: learner streams shown side by side (empty: every stream heard)
    learners: list[Name] = Field(default_factory=list)
    #: world file, to show the ground truth beside the maps (optional)
    world: WorldFile | None = None
    resolution: Annotated[float, Field(gt=0)] = PAPER_RESOLUTION
    #: recording file name inside the session's output folder
    file: str = "session.rrd"
    #: also stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy
    connect: str | None = None
    #: also serve the recording (gRPC, loopback) and the web viewer, for a browser on this machine
    serve: bool = False
    #: ports of the gRPC server and the web viewer (Rerun's defaults; 0: a free one)
    grpc_port: Port = 9876
    web_port: Port = 9090
    #: what the gRPC server keeps for late viewers (oldest data dropped beyond it)
    server_memory_limit: str = "1GiB"
    #: a viewer that connects late gets the newest data first (the current maps at once), then the rest
    newest_first: bool = True
    #: log every Nth scan and patch (swaps are seen on every patch received; when the logger falls
    #: behind and drops patches, a swap event may name a later scan than the takeover: metrics.json has the exact one)
    scan_every: Annotated[int, Field(ge=1)] = 1
    #: maps logged per second per learner at most (wall clock)
    map_hz: Annotated[float, Field(gt=0)] = 2.0
    #: queued messages per stream beyond which new ones are dropped and counted
    max_pending: Annotated[int, Field(ge=1)] = 256


class RerunLoggerNode(Node):
    Config = Config

    def setup(self) -> None:
        import rerun as rr

        from plugins.rerun_view import RerunView

        cfg: Config = self.config
        self.rec = rr.RecordingStream("irmap", recording_id=self.ctx.session)
        self.view = RerunView(self.rec)
        self.learners = list(cfg.learners)
        self.path = self.ctx.out_dir / cfg.file
        restart = int(os.environ.get("IRMAP_RESTART", "0"))
        if restart:
            # a restarted logger must not truncate what its previous run recorded
            self.path = self.path.with_name(f"{self.path.stem}.restart{restart}{self.path.suffix}")
        self.viewer_url: str | None = None
        self.grpc_url: str | None = None
        self._models: dict[str, str] = {}
        self._maps_due: dict[str, tuple[float, MapSnapshot | None]] = {}  # learner: (next log time, pending)
        self.maps_logged = 0
        # one set_sinks call: each of save, connect_grpc and serve_grpc replaces the sinks before it
        sinks = [rr.FileSink(str(self.path))]
        if cfg.connect:
            sinks.append(rr.GrpcSink(cfg.connect))
        port = (cfg.grpc_port or free_port(LOOPBACK)) if cfg.serve else None
        if port is not None and not _port_free(port):
            # Rerun would fail in its server thread and then complain at every message
            self.ctx.log.error("cannot serve on port %d, it is in use: recording to the file only "
                               "(set rerun.grpc_port, 0 for a free one)", port)
        elif port is not None:
            server = rr.GrpcServerSink(bind_ip=LOOPBACK, port=port, server_memory_limit=cfg.server_memory_limit,
                                      newest_first=cfg.newest_first)
            sinks.append(server)
            self.grpc_url = server.uri
        self.rec.set_sinks(*sinks)
        if cfg.world is not None:
            from sim_pybullet.world import ground_truth, load_world

            truth = ground_truth(load_world(cfg.world), cfg.resolution)
            self.view.log_world(truth.occupied, truth.origin, truth.resolution)
        self.view.send_blueprint(self.learners)  # after the world: it frames the top-down view on the arena
        if self.grpc_url is not None:
            self._serve_web_viewer(cfg.web_port or free_port(LOOPBACK))
        s, r, mp = self.ctx.session, cfg.robot, cfg.max_pending
        self.ctx.subscribe(Scan, self._on_scan, Scan.key_pattern(s, robot=r), max_pending=mp)
        self.ctx.subscribe(IsmPatch, self._on_patch, IsmPatch.key_pattern(s, robot=r), max_pending=mp)
        self.ctx.subscribe(MapSnapshot, self._on_map, MapSnapshot.key_pattern(s, robot=r), max_pending=mp)
        self.ctx.subscribe(MapQuality, self.view.log_quality, MapQuality.key_pattern(s, robot=r), max_pending=mp)
        self.ctx.subscribe(NodeStatus, self.view.log_status, NodeStatus.key_pattern(s), max_pending=mp)
        self.ctx.subscribe(RunState, self._on_run, RunState.key_pattern(s, robot=r))

    def _serve_web_viewer(self, web_port: int) -> None:
        import rerun as rr

        try:
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=self.grpc_url)
        except Exception as exc:  # a port in use, say: the recording goes on without the web viewer
            self.ctx.log.error("cannot serve the web viewer on port %d (%s); native viewer: rerun %s",
                               web_port, exc, self.grpc_url)
            return
        self.viewer_url = f"http://{LOOPBACK}:{web_port}/?url={quote(self.grpc_url, safe='')}"
        self.ctx.log.info("watch live in a browser on this machine: %s", self.viewer_url)
        self.ctx.log.info("or with the native viewer: %s %s", _rerun_cli(), self.grpc_url)

    def run(self) -> int:
        self.ctx.spin(period=0.1, tick=self._log_due_maps)
        # Stopped (the session ends as soon as the simulator is done): what is still queued, the
        # run's last scans and its "done", is recorded too, for a bounded time.
        deadline = time.monotonic() + DRAIN_S
        while time.monotonic() < deadline and self.ctx.poll(timeout=0.05):
            pass
        return 0

    def _on_scan(self, scan: Scan) -> None:
        if scan.seq % self.config.scan_every == 0:
            self.view.log_scan(scan)

    def _on_patch(self, patch: IsmPatch) -> None:
        old = self._models.get(patch.learner)
        if patch.model_hash != old:  # every patch is checked, whatever scan_every says
            self._models[patch.learner] = patch.model_hash
            if old is None:
                text = f"{patch.learner}: serving model {patch.model_hash} from scan {patch.seq}"
            else:
                text = f"{patch.learner}: model {old} -> {patch.model_hash} at scan {patch.seq}"
            self.ctx.log.info("%s", text)
            self.view.log_text(text, seq=patch.seq)
        if patch.seq % self.config.scan_every == 0:
            self.view.log_patch(patch)

    def _on_map(self, snap: MapSnapshot) -> None:
        if snap.learner not in self.learners:
            self.learners.append(snap.learner)
            self.view.send_blueprint(self.learners)
        due, _ = self._maps_due.get(snap.learner, (0.0, None))
        self._maps_due[snap.learner] = (due, snap)
        self._log_due_maps()

    def _log_due_maps(self, *, all_pending: bool = False) -> None:
        now = time.monotonic()
        for learner, (due, snap) in self._maps_due.items():
            if snap is not None and (all_pending or now >= due):
                self.view.log_map(snap)
                self.maps_logged += 1
                self._maps_due[learner] = (now + 1.0 / self.config.map_hz, None)

    def _on_run(self, msg: RunState) -> None:
        if msg.state != getattr(self, "_run_state", None):  # state changes, not the per-second beat
            self._run_state = msg.state
            self.view.log_text(f"run {msg.state}: last scan {msg.last_seq} at t={msg.t:.2f} s", seq=msg.last_seq)

    def close(self) -> None:
        rec = getattr(self, "rec", None)
        if rec is None:
            return
        self._log_due_maps(all_pending=True)  # the run's last maps
        try:
            rec.flush()
        except RuntimeError as exc:  # a sink that died (a viewer gone, a server that could not listen)
            self.ctx.log.warning("a Rerun sink failed: %s", exc)
        rec.disconnect()  # writes the file's footer; stops the gRPC server
        self.ctx.log.info("recording written to %s; watch it: %s %s", self.path, _rerun_cli(), self.path)

    def metrics(self) -> dict:
        if not hasattr(self, "path"):
            return {}
        return {"rerun": {"file": str(self.path), "viewer": self.viewer_url, "grpc": self.grpc_url,
                          "dropped": self.ctx.counters.dropped, "maps_logged": self.maps_logged,
                          "log_errors": getattr(self.view, "errors", 0)}}

    def status_extra(self) -> dict[str, float]:
        return {"dropped": float(self.ctx.counters.dropped)}


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            return False
    return True


def _rerun_cli() -> str:
    viewer = Path(sys.executable).parent / "rerun"
    return str(viewer) if viewer.exists() else "rerun"


NODE = RerunLoggerNode
