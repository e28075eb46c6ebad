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
one wins, and the last of the run is logged when the node closes); the ISM
patches, of one scan in ``patch_every`` (4: every cell in range, ~640 points
a learner, is the heaviest thing it logs; the maps hold every patch).

**A learner stream is shown serving once a grid maps it** (docs/protocol.md,
"How a learner stream joins"): its MapSnapshot, or a grid's status counting it
(``<learner>.integrated``). A grid's status saying it refuses the stream
(``<learner>.refused``) makes it an event (``grid refused stream ...``), and
the stream's patches are no longer drawn; its model events are held until
one or the other is known, so a refused stream is never shown serving. A
stream no grid spoke of by the end is shown serving (with no map).

**A recording that survives its logger** (docs/architecture.md, "The
recording across logger restarts"). The recording id is the launch's run id
(``IRMAP_RUN_ID``: one per ``irmap launch``, the same for every process and
restart of it; a fresh uuid outside the launcher), so two runs' recordings
opened together stay two; the application id and the recording's name are
the session's name, so runs of one session share their layout in the viewer.
The first process writes ``session.rrd``. A restarted one (``IRMAP_RESTART``
= k > 0) first repairs what the dead one left without a footer: ``rerun rrd
merge`` of ``session.rrd`` and any ``session.segment<j>.rrd`` (it reads a
footerless file, and one cut inside a message, up to its last whole message;
``--continue-on-error`` is the fallback), ``rerun rrd verify`` of the result,
which replaces ``session.rrd``; the segments go. It then records to
``session.segment<k>.rrd``, merged the same way when it closes.

**The gap**: the restarted process reads the last scan the repaired file
holds (``world/robot`` on the ``scan`` timeline), and at the first scan it
receives counts those in between it would have logged (``rerun.gap_scans``,
and an event). Its state file (``<out>/state/rerun/recording.json``, written
at most once a second and at close) carries the recording id, the gap and
the counters of earlier processes over, and the last scan logged: the
fallback when the file cannot be read.

**Listeners bind** ``bind`` (127.0.0.1 unless the manifest says otherwise):
the SDK's gRPC server, and the web viewer, a ``rerun --serve-web --bind``
child process that the kernel kills with the node (``PR_SET_PDEATHSIG``; the
executable itself, not pip's Python wrapper, whose own child would survive).
Rerun's gRPC server has no authentication. The ``rerun`` command runs with
``CI=1``: like the SDK, it then sends no usage analytics.
"""

from __future__ import annotations

import ipaddress
import os
import subprocess
import time
import uuid
from pathlib import Path
from typing import Annotated
from urllib.parse import quote

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from irmap.framework.bus import LOOPBACK, free_port
from irmap.framework.errors import BusError
from irmap.framework.messages import DEFAULT_ROBOT_ID, IsmPatch, MapQuality, MapSnapshot, Name, NodeStatus, RunState, Scan
from irmap.framework.node import Node
from irmap.framework.statefile import node_state_dir, read_json, write_json
from irmap.plugins import rerun_cli
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.world import WorldFile

Port = Annotated[int, Field(ge=0, le=65535)]
#: at most this long (s) after a stop, messages still queued are recorded (well within a node's grace_s)
DRAIN_S = 3.0
#: How long the logger asks for the robot's description at its first scan (s); without it,
#: it draws the Khepera III.
ROBOT_TIMEOUT_S = 2.0
#: the state file is written at most this often (s), and at close
STATE_PERIOD_S = 1.0
#: how long (s) the web viewer's process gets to listen
VIEWER_START_S = 10.0
#: counters this node sums over its processes (a restarted one adds its predecessors'; the runner does the
#: same for its own counters, ``dropped`` among them)
COUNTERS = ("maps_logged", "log_errors")


def _ip(value: str) -> str:
    return str(ipaddress.ip_address(value))  # raises ValueError: the manifest's error names the field


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    #: the robot whose scans, patches and maps it shows; with ``robots``, the name of the maps shown
    #: (the grid's ``robot``: its fused maps)
    robot: Name = DEFAULT_ROBOT_ID
    #: several robots (a world with ``robots:``): the first is drawn as ``world/robot`` (beams, odometry,
    #: raw IR plot, its patches), every other as ``world/robots/<id>`` (pose, outline, beams)
    robots: Annotated[list[Name], Field(min_length=1)] | None = None
    #: learner streams shown side by side (empty: every stream heard)
    learners: list[Name] = Field(default_factory=list)
    #: world file, to show the ground truth beside the maps (optional)
    world: WorldFile | None = None
    resolution: Annotated[float, Field(gt=0)] = PAPER_RESOLUTION
    #: recording file name inside the session's output folder
    file: str = "session.rrd"
    #: also stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy
    connect: str | None = None
    #: also serve the recording (gRPC) and the web viewer, for a browser on this machine
    serve: bool = False
    #: ports of the gRPC server and the web viewer (Rerun's defaults; 0: a free one)
    grpc_port: Port = 9876
    web_port: Port = 9090
    #: address both listen on; anything but loopback exposes a server without authentication
    bind: Annotated[str, AfterValidator(_ip)] = LOOPBACK
    #: what the gRPC server keeps for late viewers (oldest data dropped beyond it)
    server_memory_limit: str = "1GiB"
    #: a viewer that connects late gets the newest data first (the current maps at once), then the rest
    newest_first: bool = True
    #: log every Nth scan and patch (swaps are seen on every patch received; when the logger falls
    #: behind and drops patches, a swap event may name a later scan than the takeover: metrics.json has the exact one)
    scan_every: Annotated[int, Field(ge=1)] = 1
    #: of those, log every Nth scan's patches (a patch is every cell in range, ~640 points a learner: the
    #: heaviest thing logged; 4: 15.6 a simulated second, plenty to watch, a quarter of the logger's work
    #: for them, docs/performance.md); the maps still hold every patch the grid integrated. 1: all of them
    patch_every: Annotated[int, Field(ge=1)] = 4
    #: maps logged per second per learner at most (wall clock)
    map_hz: Annotated[float, Field(gt=0)] = 2.0
    #: queued messages per stream beyond which new ones are dropped and counted
    max_pending: Annotated[int, Field(ge=1)] = 256


class RerunLoggerNode(Node):
    Config = Config

    def setup(self) -> None:
        import rerun as rr

        from irmap.plugins.rerun_view import RerunView

        cfg: Config = self.config
        self.restart = int(os.environ.get("IRMAP_RESTART", "0"))
        self.state_dir = node_state_dir(self.ctx.out_dir, self.ctx.name)
        self.state_path = self.state_dir / "recording.json"
        prev = (read_json(self.state_path) or {}) if self.restart else {}
        self.recording_id = os.environ.get("IRMAP_RUN_ID") or prev.get("recording_id") or uuid.uuid4().hex
        self.path = self.ctx.out_dir / cfg.file
        self.earlier = {k: int(prev.get("earlier", {}).get(k, 0)) + int(prev.get(k, 0)) for k in COUNTERS}
        self.gap_scans = int(prev.get("gap_scans", 0))
        self.segments = int(prev.get("segments", 0))
        self.unmerged: list[str] = []
        self.last_seq = -1  # the last scan this process logged
        self._robot_asked = False
        self._gap_from: int | None = None  # restarted: the last scan the recording holds, until the first new one
        self._run_last_seq: int | None = None
        if self.restart:
            self._gap_from = self._repair(prev)
            self.segment = self.path.with_name(f"{self.path.stem}.segment{self.restart}{self.path.suffix}")
        else:
            for stale in self._segment_files():  # an earlier run's, whose session.rrd is overwritten now
                self.ctx.log.info("removing %s, left by an earlier run", stale)
                stale.unlink()
            self.segment = self.path
            self.segments = 1
        self.learners = list(cfg.learners)
        self.viewer_url: str | None = None
        self.grpc_url: str | None = None
        self.viewer: subprocess.Popen | None = None
        self._models: dict[str, str] = {}
        #: learner -> "pending" (no grid spoke of it yet), "mapped" or "refused"; the events held while pending
        self._joined: dict[str, str] = {}
        self._held: dict[str, list[tuple[str, int]]] = {}
        self.refused_streams: dict[str, list[str]] = {}  # learner -> the grids that refused it
        self._maps_due: dict[str, tuple[float, MapSnapshot | None]] = {}  # learner: (next log time, pending)
        self.maps_logged = 0
        self._state_due = 0.0
        # application: the session (its runs share a layout); recording: this run (its segments merge)
        self.rec = rr.RecordingStream(self.ctx.session, recording_id=self.recording_id)
        self.rec.send_recording_name(self.ctx.session)
        self.view = RerunView(self.rec)
        # one set_sinks call: each of save, connect_grpc and serve_grpc replaces the sinks before it
        sinks = [rr.FileSink(str(self.segment))]
        if cfg.connect:
            sinks.append(rr.GrpcSink(cfg.connect))
        port = (cfg.grpc_port or free_port(cfg.bind)) if cfg.serve else None
        if port is not None and not rerun_cli.port_free(cfg.bind, port):
            # Rerun would fail in its server thread and then complain at every message
            self.ctx.log.error("cannot serve on port %d, it is in use: recording to the file only "
                               "(set rerun.grpc_port, 0 for a free one)", port)
        elif port is not None:
            server = rr.GrpcServerSink(bind_ip=cfg.bind, port=port, server_memory_limit=cfg.server_memory_limit,
                                      newest_first=cfg.newest_first)
            sinks.append(server)
            self.grpc_url = f"rerun+http://{rerun_cli.host(cfg.bind)}:{port}/proxy"
        self.rec.set_sinks(*sinks)
        if cfg.world is not None:
            from irmap.framework.mapping.world import ground_truth, load_world

            truth = ground_truth(load_world(cfg.world), cfg.resolution)
            self.view.log_world(truth.occupied, truth.origin, truth.resolution)
        self.view.send_blueprint(self.learners)  # after the world: it frames the top-down view on the arena
        if self.grpc_url is not None:
            self._serve_web_viewer(cfg.web_port or free_port(cfg.bind))
        self._save_state()
        s, mp = self.ctx.session, cfg.max_pending
        first, *others = cfg.robots or [cfg.robot]
        self.ctx.subscribe(Scan, self._on_scan, Scan.key_pattern(s, robot=first), max_pending=mp)
        for other in others:
            self.ctx.subscribe(Scan, self._on_other_scan, Scan.key_pattern(s, robot=other), max_pending=mp)
        self.ctx.subscribe(IsmPatch, self._on_patch, IsmPatch.key_pattern(s, robot=first), max_pending=mp)
        self.ctx.subscribe(MapSnapshot, self._on_map, MapSnapshot.key_pattern(s, robot=cfg.robot), max_pending=mp)
        self.ctx.subscribe(MapQuality, self.view.log_quality, MapQuality.key_pattern(s, robot=cfg.robot),
                           max_pending=mp)
        self.ctx.subscribe(NodeStatus, self._on_status, NodeStatus.key_pattern(s), max_pending=mp)
        self.ctx.subscribe(RunState, self._on_run, RunState.key_pattern(s, robot=first))

    # -- the recording's segments ------------------------------------------------
    def _segment_files(self) -> list[Path]:
        """``session.segment<k>.rrd`` files, in the order of ``k``."""
        prefix, suffix = f"{self.path.stem}.segment", self.path.suffix
        found = {p: p.name[len(prefix):len(p.name) - len(suffix)] for p in self.path.parent.glob(f"{prefix}*{suffix}")}
        return sorted((p for p, k in found.items() if k.isdigit()), key=lambda p: int(found[p]))

    def _repair(self, prev: dict) -> int:
        """Merge what earlier processes wrote into the file; return the last scan it holds (-1: none)."""
        parts = self._segment_files()
        inputs = [p for p in (self.path, *parts) if p.exists()]
        if inputs and self._merge(inputs):
            self.segments += len(parts)
        try:
            last = rerun_cli.last_scan(self.path, self.recording_id) if self.path.exists() else -1
        except Exception as exc:  # unreadable: the state's last scan, up to a second old (the gap may be larger)
            last = int(prev.get("last_seq", -1))
            self.ctx.log.warning("cannot read the last scan of %s (%s): counting the gap from scan %d, "
                                 "the last the state file holds", self.path, exc, last)
        merged = f" and merged {', '.join(p.name for p in parts)} into it" if parts else ""
        self.ctx.log.info("restart %d: repaired %s%s; the last scan it holds: %d", self.restart, self.path.name,
                          merged, last)
        return last

    def _merge(self, inputs: list[Path]) -> bool:
        """``rerun rrd merge inputs`` into the file (checked with ``rerun rrd verify``); the other inputs go."""
        tmp = self.state_dir / "merging.rrd.tmp"
        for extra in ([], ["--continue-on-error"]):
            done = rerun_cli.run_cli("rrd", "merge", *extra, *map(str, inputs), "-o", str(tmp))
            if done.returncode == 0:
                done = rerun_cli.run_cli("rrd", "verify", str(tmp))
            if done.returncode == 0:
                if extra:
                    self.ctx.log.warning("%s: damaged, merged what could be read", " ".join(map(str, inputs)))
                os.replace(tmp, self.path)
                for p in inputs:
                    if p != self.path:
                        p.unlink()
                return True
        tmp.unlink(missing_ok=True)
        self.unmerged = [str(p) for p in inputs if p != self.path]
        why = ((done.stderr or done.stdout).strip().splitlines() or ["no output"])[-1]
        self.ctx.log.error("cannot merge %s into %s (%s): they stay as they are; try by hand: %s rrd merge "
                           "--continue-on-error %s -o merged.rrd", ", ".join(map(str, inputs)), self.path, why,
                           rerun_cli.rerun_cli(), " ".join(map(str, inputs)))
        return False

    def _count_gap(self, first: int) -> None:
        """Scans the recording lacks between the last the old process recorded and ``first``, the new one's first."""
        a, b, n = self._gap_from + 1, first - 1, self.config.scan_every
        missing = max(0, b // n - (a - 1) // n) if b >= a else 0
        self._gap_from = None
        self.gap_scans += missing
        text = (f"rerun logger restart {self.restart}: scans {a}..{b} not recorded ({missing})" if missing
                else f"rerun logger restart {self.restart}: no scan missed")
        self.ctx.log.warning("%s", text)
        self.view.log_text(text, level="WARN", seq=first)

    def _save_state(self) -> None:
        write_json(self.state_path, {
            "recording_id": self.recording_id, "restart": self.restart, "last_seq": self.last_seq,
            "gap_scans": self.gap_scans, "segments": self.segments, "earlier": self.earlier,
            **self._counters()})
        self._state_due = time.monotonic() + STATE_PERIOD_S

    def _counters(self) -> dict[str, int]:
        return {"maps_logged": self.maps_logged, "log_errors": getattr(self.view, "errors", 0)}

    # -- the web viewer ----------------------------------------------------------
    def _serve_web_viewer(self, web_port: int) -> None:
        bind = self.config.bind
        if not rerun_cli.port_free(bind, web_port):
            self.ctx.log.error("cannot serve the web viewer on port %d, it is in use (set rerun.web_port, 0 for a "
                               "free one); native viewer: %s %s", web_port, rerun_cli.rerun_cli(), self.grpc_url)
            return
        log_path = self.state_dir / "web_viewer.log"
        cmd = [rerun_cli.rerun_binary(), "--serve-web", "--bind", bind, "--web-viewer-port", str(web_port), self.grpc_url]
        try:
            with open(log_path, "wb") as out:
                proc = rerun_cli.spawn(cmd, out)
        except OSError as exc:
            self.ctx.log.error("cannot start the web viewer (%s): install rerun-sdk, which puts `rerun` beside "
                               "python; native viewer: rerun %s", exc, self.grpc_url)
            return
        deadline = time.monotonic() + VIEWER_START_S
        while not rerun_cli.listening(rerun_cli.host(bind), web_port):
            if proc.poll() is not None or time.monotonic() > deadline:
                rerun_cli.end(proc)
                last = log_path.read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
                self.ctx.log.error("the web viewer did not start on port %d (%s; its log: %s); native viewer: "
                                   "%s %s", web_port, last[0], log_path, rerun_cli.rerun_cli(), self.grpc_url)
                return
            time.sleep(0.05)
        self.viewer = proc
        self.viewer_url = f"http://{rerun_cli.host(bind)}:{web_port}/?url={quote(self.grpc_url, safe='')}"
        self.ctx.log.info("watch live in a browser on this machine: %s", self.viewer_url)
        self.ctx.log.info("or with the native viewer: %s %s", rerun_cli.rerun_cli(), self.grpc_url)

    # -- the node ----------------------------------------------------------------
    def run(self) -> int:
        self.ctx.spin(period=0.1, tick=self._tick)
        # Stopped (the session ends as soon as the simulator is done): what is still queued, the
        # run's last scans and its "done", is recorded too, for a bounded time.
        deadline = time.monotonic() + DRAIN_S
        while time.monotonic() < deadline and self.ctx.poll(timeout=0.05):
            pass
        return 0

    def _tick(self) -> None:
        self.view.flush()  # the scans held for columns: at most a tick old in the recording and the viewer
        self._log_due_maps()
        if time.monotonic() >= self._state_due:
            self._save_state()

    def _on_scan(self, scan: Scan) -> None:
        if not self._robot_asked:
            # once: which robot the scans come from, for its outline and beams (the simulator serves it)
            self._robot_asked = True
            try:
                self.view.set_robot(self.ctx.robot_description(scan.robot, timeout=ROBOT_TIMEOUT_S))
            except BusError as exc:
                self.ctx.log.warning("drawing the default robot's beams: %s", exc)
        if scan.seq % self.config.scan_every == 0:
            self.view.log_scan(scan)
            self.last_seq = max(self.last_seq, scan.seq)
        if self._gap_from is not None:  # after the scan: the event gets its time
            self._count_gap(scan.seq)

    def _on_other_scan(self, scan: Scan) -> None:
        if scan.seq % self.config.scan_every == 0:
            self.view.log_other_robot(scan)

    def _on_patch(self, patch: IsmPatch) -> None:
        state = self._joined.setdefault(patch.learner, "pending")
        old = self._models.get(patch.learner)
        if patch.model_hash != old:  # every patch is checked, whatever scan_every says
            self._models[patch.learner] = patch.model_hash
            if old is None:
                text = f"{patch.learner}: serving model {patch.model_hash} from scan {patch.seq}"
            else:
                text = f"{patch.learner}: model {old} -> {patch.model_hash} at scan {patch.seq}"
            self._stream_event(patch.learner, text, patch.seq)
        if state != "refused" and patch.seq % (self.config.scan_every * self.config.patch_every) == 0:
            self.view.log_patch(patch)

    # -- how a learner stream joins (docs/protocol.md) ------------------------------------------------------------
    def _stream_event(self, learner: str, text: str, seq: int) -> None:
        """A model event of ``learner``: logged once a grid maps the stream, held until then."""
        if self._joined.get(learner) == "mapped":
            self.ctx.log.info("%s", text)
            self.view.log_text(text, seq=seq)
        else:
            self._held.setdefault(learner, []).append((text, seq))

    def _mapped(self, learner: str) -> None:
        if self._joined.get(learner) != "mapped":
            self._joined[learner] = "mapped"
            for text, seq in self._held.pop(learner, []):
                self._stream_event(learner, text, seq)

    def _refused(self, learner: str, grid: str) -> None:
        if grid in self.refused_streams.setdefault(learner, []):
            return  # its status comes every second
        self.refused_streams[learner].append(grid)
        text = (f"{grid} refused stream {self.config.robot}/ism/{learner}: not in {grid}.learners, "
                f"its patches are not mapped")
        self.ctx.log.warning("%s", text)
        self.view.log_text(text, level="WARN")
        if self._joined.get(learner) != "mapped":  # another grid may map it
            self._joined[learner] = "refused"

    def _on_status(self, status: NodeStatus) -> None:
        self.view.log_status(status)
        for key, value in status.extra.items():  # a grid's: <learner>.integrated, <learner>.refused
            learner, _, what = key.rpartition(".")
            if learner and what == "integrated":
                self._mapped(learner)
            elif learner and what == "refused" and value > 0:
                self._refused(learner, status.node)

    def _settle_streams(self) -> None:
        """At the end: a stream no grid spoke of is shown serving (held events logged); a refused one is not."""
        for learner, state in list(self._joined.items()):
            if state == "pending":
                self._mapped(learner)

    def _on_map(self, snap: MapSnapshot) -> None:
        self._mapped(snap.learner)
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
        self._run_last_seq = max(self._run_last_seq or -1, msg.last_seq)
        if msg.state != getattr(self, "_run_state", None):  # state changes, not the per-second beat
            self._run_state = msg.state
            self.view.log_text(f"run {msg.state}: last scan {msg.last_seq} at t={msg.t:.2f} s", seq=msg.last_seq)

    def close(self) -> None:
        rec = getattr(self, "rec", None)
        if rec is None:
            return
        self.view.flush()
        self._log_due_maps(all_pending=True)  # the run's last maps
        self._settle_streams()
        if self._gap_from is not None and self._run_last_seq is not None:  # restarted after the run's last scan
            self._count_gap(self._run_last_seq + 1)
        try:
            rec.flush()
        except RuntimeError as exc:  # a sink that died (a viewer gone, a server that could not listen)
            self.ctx.log.warning("a Rerun sink failed: %s", exc)
        rec.disconnect()  # writes the file's footer; stops the gRPC server
        if self.viewer is not None:
            rerun_cli.end(self.viewer)
        if self.segment != self.path:
            if self._merge([p for p in (self.path, self.segment) if p.exists()]):
                self.segments += 1
        self._save_state()
        self.ctx.log.info("recording written to %s; watch it: %s %s", self.path, rerun_cli.rerun_cli(), self.path)

    def metrics(self) -> dict:
        if not hasattr(self, "rec"):
            return {}
        counters = {k: self.earlier[k] + v for k, v in self._counters().items()}
        return {"rerun": {"file": str(self.path), "recording_id": self.recording_id, "segments": self.segments,
                          "restarts": self.restart, "gap_scans": self.gap_scans, "unmerged": self.unmerged,
                          "viewer": self.viewer_url, "grpc": self.grpc_url,
                          "refused_streams": {k: sorted(v) for k, v in sorted(self.refused_streams.items())},
                          "dropped": self.ctx.counters.dropped, **counters}}

    def status_extra(self) -> dict[str, float]:
        return {"dropped": float(self.ctx.counters.dropped)}


NODE = RerunLoggerNode
