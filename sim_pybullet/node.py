"""``sim``: the PyBullet Khepera III as a node.

Publishes a ``Scan`` every ``publish_every`` control steps of 16 ms and a
``RunState`` when it starts and when its run is over. A world with
``robots:`` (docs/worlds.md) has several robots: the node drives them all in
one physics scene, and publishes each one's scans, run state and description
under its own id (``irmap/<session>/<id>/...``), with the same seq for the
same step. Flow control: the
nodes named in ``consumers`` must be alive before the first scan, and the
simulator never runs more than ``window`` scans ahead of the slowest of them
(their ``Progress`` messages), so no scan is lost and the same seed gives the
same map on a fast machine or a slow one. ``realtime: true`` additionally
paces to the wall clock.

**Restarts.** Every scan published is kept for replay (framework/replay.py),
and the current ``RunState`` is answered on query. A simulator restarted
within a run continues the same drive: it hears where its consumers are
(their ``Progress`` heartbeats), re-simulates deterministically from the seed
up to the slowest one without publishing, and publishes again from there, so
the scans after the crash are those of a run that never crashed (a consumer
that already has one drops it as a duplicate).

**Replay** (``replay: FILE``): no physics; the scans of a session's log are
published instead, step by step, under the same flow control, restarts
included: the same learners make the recording session's maps, bit for bit.

**The scan log** (``scan_log``, default ``scans.irlog`` in the output folder;
framework/scanlog.py): every scan published, once each, as the bus carries it.
A restarted simulator keeps the records of what it published before and
writes again what it re-simulates and the file lost: the file is the bytes of
an undisturbed run's.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from irmap.framework.errors import LaunchError
from irmap.framework.messages import DEFAULT_ROBOT_ID, Name, Progress, RunState, Scan, liveliness_key, node_of
from irmap.framework.node import BATCH_MAX, Node
from irmap.framework.replay import MAX_WINDOW
from irmap.framework.scanlog import DEFAULT_NAME as DEFAULT_LOG, ScanLogFile, ScanLogWriter
from irmap.framework.mapping.robot import DEFAULT_ROBOT, STEP_S, RobotFile, robot_file
from irmap.sim_pybullet.controller import CONTROLLERS, DEFAULT_CONTROLLER

#: the longest drive a config may ask for: a year of simulated time
MAX_DURATION_S = 365 * 24 * 3600.0

#: a "running" RunState (with the last scan's number) once per simulated second
RUN_STATE_EVERY = int(round(1.0 / STEP_S))
#: simulated seconds a simulation drives when its manifest says nothing
DEFAULT_DURATION_S = 60.0
from irmap.framework.mapping.world import WorldFile


def scan_batch(window: int) -> int:
    """Scans sent in one batch with this ``window``: half of it (the other half keeps the consumers busy
    while a batch travels), at most BATCH_MAX."""
    return max(1, min(BATCH_MAX, window // 2))


class IRConeConfig(BaseModel):
    """Several rays per IR sensor, weighted as Webots does (sim_pybullet.sensors.IRCone)."""

    model_config = ConfigDict(extra="forbid")

    #: rays per sensor, spread evenly over the aperture in the floor plane
    rays: Annotated[int, Field(ge=1, le=64)] = 1
    #: full opening angle of the fan, degrees (Webots' ``aperture``)
    aperture_deg: Annotated[float, Field(ge=0.0, le=90.0)] = 0.0
    #: width of the gaussian ray weights, relative to the aperture (Webots' ``gaussianWidth``)
    gaussian_width: Annotated[float, Field(gt=0.0)] = 1.0

    @model_validator(mode="after")
    def _aperture_for_rays(self) -> IRConeConfig:
        if self.rays > 1 and self.aperture_deg == 0.0:
            raise ValueError(f"{self.rays} rays need an aperture_deg > 0 (with 0 they are one ray)")
        return self


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    #: world file (YAML, see docs/worlds.md)
    world: WorldFile
    #: the robot's name on the bus (its key: ``irmap/<session>/<robot>/scan``); a world with
    #: ``robots:`` names its robots itself, and this must then be left out (default ``k3``)
    robot: Name | None = None
    #: the robot description file it simulates (docs/robots.md): the shipped Khepera III by default,
    #: ``robots/epuck.yaml`` for the e-puck; served on the bus for the other nodes
    description: RobotFile = robot_file(DEFAULT_ROBOT)
    #: simulated seconds to drive (default DEFAULT_DURATION_S; replaying, default the whole log)
    duration_s: Annotated[float, Field(gt=0, le=MAX_DURATION_S, allow_inf_nan=False)] | None = None
    #: pace to the wall clock instead of running as fast as the consumers allow
    realtime: bool = False
    #: at live pace, keep the wall clock every this many steps and publish the scans between in one batch:
    #: every consumer wakes that many times less often (docs/performance.md), for up to burst x 16 ms of
    #: delay (4: 64 ms, a viewer's 15 frames a second); 1: each scan as soon as it is due
    realtime_burst: Annotated[int, Field(ge=1, le=64)] = 4
    seed: int = 0
    #: how the robots drive (sim_pybullet/controller.py): ``wander``, a random walk from the IR readings
    #: alone (what the shipped models were trained on), or ``explore``, the same behaviours with turns that
    #: head for where the robot has not been yet, steered by its true pose (the pose the grid maps with)
    controller: Literal[tuple(CONTROLLERS)] = DEFAULT_CONTROLLER
    #: publish a scan every N control steps of 16 ms (1 = every step, 62.5 Hz)
    publish_every: Annotated[int, Field(ge=1)] = 1
    #: every scan published, once each, in this file of the output folder (framework/scanlog.py; null: none)
    scan_log: Annotated[str, Field(pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$", max_length=128)] | None = DEFAULT_LOG
    #: nodes that must be alive before the first scan and whose progress paces the run
    consumers: list[Name] = Field(default_factory=list)
    #: nodes that must be alive before the first scan but do not pace it (the logger)
    wait_for: list[Name] = Field(default_factory=list)
    #: at most this many scans published and not yet processed by the slowest consumer
    window: Annotated[int, Field(ge=1, le=MAX_WINDOW)] = 32
    #: seconds to wait for the nodes to come up, and to finish the last scans
    start_timeout_s: Annotated[float, Field(gt=0)] = 60.0
    drain_timeout_s: Annotated[float, Field(gt=0)] = 60.0
    #: a consumer that makes no progress for this long fails the run
    stall_timeout_s: Annotated[float, Field(gt=0)] = 60.0
    #: several rays per IR sensor, e.g. {rays: 5, aperture_deg: 10}; absent: one ray (Webots' default)
    ir_cone: IRConeConfig | None = None
    #: a scan log (``scans.irlog`` of a finished session, docs/protocol.md section 11) to publish instead of
    #: simulating: the same scans, in the same order, under the same flow control, so that other learners
    #: map the same drive again; ``duration_s``, if given, cuts it; ``seed``, ``publish_every``,
    #: ``ir_cone`` and ``controller`` do not apply
    replay: ScanLogFile | None = None


    @model_validator(mode="after")
    def _robot_or_robots(self) -> Config:
        from irmap.framework.mapping.world import load_world

        robots = load_world(self.world).robots
        if robots and self.robot is not None:
            raise ValueError(f"the world {self.world} names its robots ({', '.join(r.id for r in robots)}): "
                             f"robot: {self.robot} has no meaning; remove it")
        return self


def replay_steps(path: Path, robots: list[str], duration_s: float | None, n_ir: int) -> list[list[Scan]]:
    """The scans of a log, grouped by step (seq), each step holding every robot's in ``robots`` order; refused
    with what to do when the log is not one complete run of these robots, ``n_ir`` readings a scan.
    (A log is read whole: about 250 bytes a scan on disk, some more in memory.)"""
    from irmap.framework.scanlog import read_scan_log

    steps: dict[int, dict[str, Scan]] = {}
    for msg in read_scan_log(path):
        if not isinstance(msg, Scan):
            raise LaunchError(f"sim.replay {path}: holds a {type(msg).__name__}, not only scans")
        if msg.robot not in robots:
            raise LaunchError(f"sim.replay {path}: has scans of robot {msg.robot!r}, and the world's robots are "
                              f"{robots}", ["give the world (and robot name) the logged session drove"])
        if len(msg.ir) != n_ir:
            raise LaunchError(f"sim.replay {path}: scan {msg.seq} has {len(msg.ir)} IR readings, and the robot "
                              f"description has {n_ir} sensors", ["give sim.description the robot that drove it"])
        if duration_s is not None and round(msg.t / STEP_S) > round(duration_s / STEP_S):
            break  # the steps a simulation of duration_s drives
        if msg.robot in steps.get(msg.seq, {}):
            raise LaunchError(f"sim.replay {path}: scan {msg.seq} of {msg.robot} is in it twice",
                              ["give the scans.irlog of one session, as it wrote it"])
        steps.setdefault(msg.seq, {})[msg.robot] = msg
    seqs = sorted(steps)
    if not seqs:
        raise LaunchError(f"sim.replay {path}: no scan to publish" + (f" within {duration_s:g} s" if duration_s
                                                                    else ""), ["give a log of a session that drove"])
    if seqs != list(range(len(seqs))) or any(len(v) != len(robots) for v in steps.values()):
        raise LaunchError(f"sim.replay {path}: not a complete run (scans 0 to {len(seqs) - 1}, each robot's)",
                          ["give the scans.irlog of a session that finished"])
    return [[steps[k][r] for r in robots] for k in seqs]


class SimNode(Node):
    Config = Config

    def setup(self) -> None:
        from irmap.sim_pybullet.sensors import IRCone
        from irmap.sim_pybullet.simulation import Simulation
        from irmap.framework.mapping.world import load_world

        from irmap.framework.mapping.robot import load_robot

        cfg: Config = self.config
        self.world = load_world(cfg.world)
        self.robots = [rid or cfg.robot or DEFAULT_ROBOT_ID for rid, _pose in self.world.starts()]
        self.description = load_robot(cfg.description)
        cone = IRCone(**cfg.ir_cone.model_dump()) if cfg.ir_cone is not None else None
        self.replayed: list[list[Scan]] | None = None
        if cfg.replay is not None:  # no physics: the scans of the log, step by step
            self.sim = None
            if cfg.scan_log and Path(cfg.replay).resolve() == (self.ctx.out_dir / cfg.scan_log).resolve():
                raise LaunchError(f"sim.replay {cfg.replay} is this session's own scan log, which it rewrites",
                                  ["give the session another --out, or copy the log elsewhere first"])
            self.replayed = replay_steps(cfg.replay, self.robots, cfg.duration_s, self.description.n_ir)
        else:
            self.sim = Simulation(self.world, seed=cfg.seed, step_s=STEP_S, ir_cone=cone, robot=self.description,
                                  drive=cfg.controller)
        text = cfg.description.read_text()
        for robot in self.robots:
            # before any scan: a consumer asks for it when its first scan arrives (docs/protocol.md)
            self.ctx.serve_robot(robot, self.description, text)
        #: consumer -> robot -> the last scan it processed (a consumer reports the robots it consumes)
        self.progress: dict[str, dict[str, int]] = {name: {} for name in cfg.consumers}
        self.seq = -1
        self.t = 0.0
        self.alive: set[str] = set()
        for robot in self.robots:
            self.ctx.subscribe(Progress, self._on_progress, Progress.key_pattern(self.ctx.session, robot=robot))
        self.done_sent = False
        # Scans go out in batches of half the window (docs/protocol.md "Batches"): every consumer wakes
        # that many times less often, and the other half keeps them busy while a batch travels. At live
        # pace a batch is what is due by the wall clock (one scan, or realtime_burst of them).
        self.ctx.batch_until_flush = True
        self.ctx.batch_max = scan_batch(cfg.window)
        self.ctx.watch(liveliness_key(self.ctx.session), self._on_liveliness)
        # a restarted simulator publishes again from the slowest consumer's progress on (of every robot:
        # they step together)
        self.resume_seq = (min(self.ctx.resume_point(r, rewind=0) for r in self.robots) if self.ctx.restart else 0)
        # every scan published, once each (framework/scanlog.py): a restart keeps what was published before it
        self.log = (ScanLogWriter(self.ctx.out_dir / cfg.scan_log, keep_below=self.resume_seq if self.ctx.restart
                                  else None) if cfg.scan_log else None)
        for robot in self.robots:
            self.ctx.serve(RunState.key_pattern(self.ctx.session, robot=robot),
                           lambda _k, _p, robot=robot: [self._state("running", robot)])

    def _on_progress(self, msg: Progress) -> None:
        seen = self.progress.get(msg.node)
        if seen is not None and msg.robot in self.robots:
            seen[msg.robot] = max(seen.get(msg.robot, -1), msg.seq)

    def _on_liveliness(self, key: str, alive: bool) -> None:
        name = node_of(key)
        if not alive:
            self.alive.discard(name)
            return
        if name in self.alive:
            return
        self.alive.add(name)
        if name in self.progress and self.seq >= 0:
            # A consumer that restarted mid-run catches up from the replay ring
            # (framework/replay.py): the run waits for it, nothing is lost.
            self.ctx.log.info("%s (re)joined at scan %d: it catches up from the replay", name, self.seq)

    def _where(self) -> dict[str, int]:
        """Each consumer's last scan processed, of every robot it reports (the robots step together);
        one that has reported none yet is where the run resumed."""
        return {name: min(seen.values()) if seen else self.resume_seq - 1 for name, seen in self.progress.items()}

    def _slowest(self) -> int:
        return min(self._where().values()) if self.progress else self.seq

    def _wait_alive(self) -> None:
        cfg: Config = self.config
        deadline = time.monotonic() + cfg.start_timeout_s
        while not self.ctx.stop_event.is_set():
            missing = (set(cfg.consumers) | set(cfg.wait_for)) - set(self.alive)
            if not missing:
                return
            if time.monotonic() > deadline:
                raise LaunchError(f"sim: nodes not alive after {cfg.start_timeout_s:g} s: {', '.join(sorted(missing))}",
                                  ["check that the names in sim.consumers / sim.wait_for are nodes of the manifest"])
            self.ctx.poll(timeout=0.05)

    def _wait_window(self, seq: int) -> None:
        """Block until publishing ``seq`` keeps at most ``window`` scans unprocessed."""
        cfg: Config = self.config
        last, since = self._slowest(), time.monotonic()
        if seq - self._slowest() <= cfg.window:
            return
        self.ctx.flush_batches()  # what it holds is what they wait for
        # and once it waits, it waits for room for a whole batch: not a scan at a time as progress trickles in
        room = cfg.window - (self.ctx.batch_max - 1)
        while seq - self._slowest() > room and not self.ctx.stop_event.is_set():
            self.ctx.poll(timeout=0.05)
            if self._slowest() != last:
                last, since = self._slowest(), time.monotonic()
            elif time.monotonic() - since > cfg.stall_timeout_s:
                raise LaunchError(f"sim: no progress from the consumers for {cfg.stall_timeout_s:g} s "
                                  f"at scan {seq}: {self._where()}")

    def _state(self, state: str, robot: str) -> RunState:
        return RunState(robot=robot, state="done" if self.done_sent else state, last_seq=self.seq,
                        t=self.t, world=str(self.config.world))

    def _run_state(self, state: str) -> None:
        msgs = [self._state(state, robot) for robot in self.robots]
        self.done_sent = self.done_sent or state == "done"
        for msg in msgs:
            self.ctx.publish(msg)

    def run(self) -> int:
        try:
            return self._drive()
        except BaseException:
            self.crashed = True  # close() must not announce the run's end: its restart goes on with it
            raise

    def _drive(self) -> int:
        cfg: Config = self.config
        self._wait_alive()
        wall0 = time.monotonic()
        if self.resume_seq:
            self.ctx.log.info("restarted: re-simulating up to scan %d, then publishing from it", self.resume_seq)
        for step, (t, logged) in enumerate(self._steps()):
            if self.ctx.stop_event.is_set():
                break
            self.t = t
            self.ctx.poll()  # every step: a slow publish_every at live pace is no hang
            if logged is not None:
                resimulated = self.seq + 1 < self.resume_seq
                if not resimulated:
                    self._wait_window(self.seq + 1)
                    if self.ctx.stop_event.is_set():
                        break
                self.seq += 1
                scans = logged(self.seq)
                if resimulated:
                    # before the restart: published already; kept for replay, not sent again (and logged
                    # again if the log lost it in the crash)
                    for scan in scans:
                        self.ctx.keep(scan)
                        if self.log is not None and not self.log.has(scan):
                            self.log.append(scan)
                    wall0 = time.monotonic() - self.t
                    continue
                for scan in scans:
                    self.ctx.publish(scan, batch=True)
                    if self.log is not None:
                        self.log.append(scan)
            if step % RUN_STATE_EVERY == 0 and self.seq + 1 >= self.resume_seq:
                self._run_state("running")  # the grid counts lost scans against it if the run is cut short
            if cfg.realtime and (step + 1) % cfg.realtime_burst == 0:
                self.ctx.flush_batches()
                ahead = self.t - (time.monotonic() - wall0)
                if ahead > 0:
                    time.sleep(ahead)
        self._run_state("done")
        deadline = time.monotonic() + cfg.drain_timeout_s
        while self._slowest() < self.seq and time.monotonic() < deadline and not self.ctx.stop_event.is_set():
            self.ctx.poll(timeout=0.05)
        if self._slowest() < self.seq:
            self.ctx.log.warning("consumers behind at the end: %s (last scan %d)", self._where(), self.seq)
        self.run_wall_s = time.monotonic() - wall0
        self.ctx.log.info("run over: %d scans in %.1f simulated s (%.1f s wall)", self.seq + 1, self.t, self.run_wall_s)
        return 0

    def _steps(self):
        """(t, scans of the step or None) per control step: the simulation's, or the replayed log's (every step
        of a log was published). ``scans(seq)`` makes the step's scans."""
        cfg: Config = self.config
        if self.replayed is not None:
            for scans in self.replayed:
                yield scans[0].t, (lambda _seq, scans=scans: scans)
            return
        for step in range(int(round((cfg.duration_s or DEFAULT_DURATION_S) / STEP_S))):
            steps = self.sim.step_all()
            if step % cfg.publish_every:
                yield steps[0].t, None
                continue
            yield steps[0].t, (lambda seq, steps=steps: [
                Scan(robot=robot, seq=seq, t=s.t, ir=s.ir, pose_true=s.pose_true, pose_odom=s.pose_odom)
                for robot, s in zip(self.robots, steps)])

    def close(self) -> None:
        if getattr(self, "seq", -1) >= 0 and not self.done_sent and not getattr(self, "crashed", False):
            self._run_state("done")  # stopped mid-run: say how far it got (a crash is not an end: it restarts)
        if getattr(self, "log", None) is not None:
            self.log.close()
        sim = getattr(self, "sim", None)
        if sim is not None:
            sim.close()

    def metrics(self) -> dict:
        if not hasattr(self, "seq"):
            return {}  # setup failed: nothing ran
        # stopped while re-simulating after a restart: what was published before the crash is at least resume_seq
        sim = {"simulated_s": round(self.t, 6), "world": str(self.config.world), "seed": self.config.seed,
               "robot": self.description.name}
        if getattr(self, "run_wall_s", None) is not None:
            sim["run_wall_s"] = round(self.run_wall_s, 4)  # first scan to the last consumer's progress
        if len(self.robots) > 1:
            sim["robots"] = list(self.robots)
        if self.config.replay is not None:
            sim["replay"] = str(self.config.replay)
        elif self.config.controller != DEFAULT_CONTROLLER:  # the default unsaid: an older run's metrics are the same
            sim["controller"] = self.config.controller
        # of each robot: they step together, so each published as many (with the same seqs)
        return {"scans_published": max(self.seq + 1, self.resume_seq), "sim": sim}

    def status_extra(self) -> dict[str, float]:
        return {"seq": float(self.seq), "t": float(self.t)}


NODE = SimNode
