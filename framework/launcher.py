"""The launcher: one manifest in, one supervised set of node processes out.

``irmap launch MANIFEST`` opens the session's Zenoh router, starts every node
as its own OS process (:mod:`framework.runner`), prefixes their logs with
their names, waits until all are alive (their liveliness tokens), then
supervises them:

* restart policy per node: ``never | on-failure | always``, at most
  ``max_restarts`` within ``window_s``, with doubling backoff;
* a node that fails and may not be restarted fails the session: the others are
  stopped and the exit code is 1;
* the session ends when a node marked ``ends_session`` exits with 0 (the
  simulator's run is over), or on Ctrl-C / SIGTERM;
* at the end the node that ends the session is stopped first, a node waiting
  for its restart (or found dead) is restarted, every node may finish the
  scans in flight, then all are stopped in reverse start order, SIGTERM then
  SIGKILL after the node's grace period; they also get SIGHUP from the kernel if the launcher
  itself dies (``PR_SET_PDEATHSIG`` in the runner), so no orphan is left.

At the end the nodes' metrics are merged into ``<out>/metrics.json``.
"""

from __future__ import annotations

import faulthandler
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from irmap.framework import codec, installed_version
from irmap.framework.bus import Bus, Credentials, resolve_listen
from irmap.framework.errors import BusError, DecodeError, ExitCode, LaunchError
from irmap.framework.manifest import Manifest, NodeSpec
from irmap.framework.messages import DEFAULT_ROBOT_ID, HostHello, Progress, liveliness_key, node_of, schema_versions
from irmap.framework.metrics import merge_metrics, summary_line
from irmap.framework.runspec import RunSpec
from irmap.framework.sessions import SessionEntry, register
from irmap.framework.statefile import STATE_DIR, read_json

log = logging.getLogger("launch")

#: how long nodes may take to announce themselves alive (imports of PyBullet,
#: ONNX Runtime and Rerun take a few seconds on a loaded 2-core machine)
ALIVE_TIMEOUT_S = 60.0
#: How long a host of a distributed session waits for the base host's router to let it in (s).
JOIN_S = 120.0
POLL_S = 0.05
#: how often the hang watchdog reads the nodes' heartbeats (s)
HANG_CHECK_S = 0.5
#: after a stop, how long the nodes may take to finish the scans in flight (s)
DRAIN_S = 10.0
#: exit codes of ``irmap launch`` (docs/cli.md, docs/reliability.md): 2 is a refusal before anything started (the CLI)
EXIT_OK, EXIT_FAILED, EXIT_LOST = ExitCode.OK, ExitCode.FAILURE, ExitCode.LOST
_print_lock = threading.Lock()


_out = sys.stdout


def say(prefix: str, line: str) -> None:
    """One prefixed log line. A closed stdout (``irmap launch ... | head``) must not
    stop the session: lines then go nowhere, and the pumps keep draining."""
    global _out
    with _print_lock:
        try:
            _out.write(f"{prefix:>10} | {line.rstrip()}\n")
            _out.flush()
        except (OSError, ValueError):
            _out = open(os.devnull, "w")


@dataclass
class Child:
    name: str
    spec: NodeSpec
    spec_path: Path
    proc: subprocess.Popen | None = None
    restarts: deque = field(default_factory=deque)
    restart_at: float | None = None
    exit_codes: list[int] = field(default_factory=list)
    n_restarts: int = 0
    #: why each restart happened: "exit code N", "signal N" or "hung"
    restart_reasons: list[str] = field(default_factory=list)
    #: set when the watchdog kills the process: the reason its exit is given
    kill_reason: str | None = None
    #: when its current process was started (monotonic): one that never comes up is hung too
    started_at: float = 0.0


class Launcher:
    def __init__(self, manifest: Manifest, out_dir: Path, only: list[str] = (), log_level: str = "INFO",
                 host: str | None = None):
        self.m = manifest
        self.out_dir = out_dir
        #: the host of a distributed session this launcher runs (its nodes only), or None
        self.host = host
        if host is not None:
            only = [n for n, s in manifest.nodes.items() if s.host == host]
        self.only = list(only)
        self.log_level = log_level
        self.children: list[Child] = []
        self.alive: set[str] = set()
        self.seen_alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self.stop_requested = threading.Event()
        #: set by the signal handler, which may take no lock (it runs between
        #: two bytecodes of the main thread, perhaps inside say() or Event.set)
        self._signal: int | None = None
        self.end_reason = ""
        self.failed_nodes: list[str] = []
        self.audit = None  # framework.acl.DenialAudit, on the base host of a session with access control
        self.endpoints: list[str] = []
        self.bus: Bus | None = None
        #: one id per launch: a restarted node knows it is the same run (the Rerun logger's recording id)
        self.run_id = uuid.uuid4().hex
        self._next_hang_check = 0.0
        #: the last Progress of each node's current process (the drain after a stop waits on them), and
        #: every node that ever reported one
        self.progress: dict[str, dict[str, int]] = {}  # node -> robot -> the last scan it reported
        self.progress_nodes: set[str] = set()

    @property
    def shown_out(self) -> Path:
        """The output folder as the user would type it: relative when it lies under the current one."""
        try:
            return self.out_dir.resolve().relative_to(Path.cwd())
        except ValueError:
            return self.out_dir

    # -- children --------------------------------------------------------------
    def _start(self, child: Child) -> None:
        # IRMAP_RESTART: how many times this node was restarted (0 the first time), so
        # that a node can keep what its previous run wrote (the Rerun logger does)
        env = dict(os.environ, PYTHONUNBUFFERED="1", IRMAP_LAUNCHER_PID=str(os.getpid()),
                   IRMAP_RESTART=str(child.n_restarts), IRMAP_RUN_ID=self.run_id)
        # the bus credentials: in this child's environment only, never in its RunSpec or a log line
        env.update(self.auth.env())
        with self._alive_lock:
            self.progress.pop(child.name, None)  # a restarted process has caught up with nothing yet
        child.proc = subprocess.Popen(
            # -P: the working folder is not put on the node's import path, so nothing in it (a stray module, a
            # source tree's irmap.egg-info being rewritten by a build) shadows the installed package and its kinds
            [sys.executable, "-P", "-m", "irmap.framework.runner", str(child.spec_path)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=env, start_new_session=True, text=True, errors="replace",
        )
        child.restart_at = None
        child.started_at = time.monotonic()
        threading.Thread(target=self._pump, args=(child.name, child.proc), daemon=True).start()

    def _pump(self, name: str, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            say(name, line)

    def _stop(self, child: Child) -> bool:
        """SIGTERM, then SIGKILL after ``grace_s``. True when the node died of another signal meanwhile (killed from
        outside as it stopped: its outputs may be unwritten) and its policy restarts it: the caller finishes that
        restart, then stops it again."""
        proc = child.proc
        if proc is None:
            return False
        killed = False
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=child.spec.grace_s)
            except subprocess.TimeoutExpired:
                say("launch", f"{child.name} did not stop within {child.spec.grace_s:g} s: its stacks, then SIGKILL")
                proc.send_signal(signal.SIGUSR1)
                time.sleep(0.5)
                proc.kill()
                proc.wait()
                killed = True
        rc = proc.returncode
        if not killed and rc < 0 and rc != -signal.SIGTERM and not child.spec.ends_session \
                and child.spec.restart.policy != "never":
            self._handle_exit(child, rc, time.monotonic())  # counted and said as any crash, restarted by its policy
            return child.restart_at is not None
        child.exit_codes.append(proc.returncode)
        child.proc = None
        with self._alive_lock:
            was_up = child.name in self.seen_alive
        if proc.returncode == -signal.SIGTERM and not was_up:
            return  # stopped while the interpreter was still starting: nothing to lose
        if proc.returncode != 0:
            # a node that cannot stop cleanly may not have written its outputs
            say("launch", f"{child.name} stopped with exit code {proc.returncode}")
            self.failed_nodes.append(child.name)

    def _on_progress(self, sample) -> None:
        try:
            msg = codec.decode_as(Progress, sample.payload)
        except DecodeError:
            return
        with self._alive_lock:
            robots = self.progress.setdefault(msg.node, {})
            robots[msg.robot] = max(robots.get(msg.robot, -1), msg.seq)
            self.progress_nodes.add(msg.node)

    def _revive(self, child: Child) -> bool:
        """A node found dead of a failure at the end of a session, before its turn to stop, whose policy
        restarts it: its restart is due now (it has outputs to finish, the grid its maps)."""
        proc = child.proc
        if proc is None or child.spec.ends_session or child.spec.restart.policy == "never":
            return False
        rc = proc.poll()
        if rc is None or rc == 0:
            return False
        self._handle_exit(child, rc, time.monotonic())
        return child.restart_at is not None

    def _finish_restarts(self) -> None:
        from irmap.framework.runner import heartbeat_path

        pending = [c for c in self.children if c.proc is None and c.restart_at is not None]
        for child in pending:
            say("launch", f"{child.name} restarts now, to finish before the session ends")
            self._start(child)
        deadline = time.monotonic() + ALIVE_TIMEOUT_S
        for child in pending:
            def up() -> bool:
                hb = read_json(heartbeat_path(self.out_dir, child.name))
                return isinstance(hb, dict) and child.proc is not None and hb.get("pid") == child.proc.pid
            while not up() and time.monotonic() < deadline and child.proc is not None and child.proc.poll() is None:
                time.sleep(POLL_S)

    def _come_back(self, child: Child) -> None:
        """At the session's end: the restart ``child`` waits for, now, and the scans in flight finished; no other."""
        self._finish_restarts()
        self._drain()
        child.restart_at = None

    def _drain(self) -> None:
        """After a stop (Ctrl-C, SIGTERM), wait up to DRAIN_S for every node's Progress to reach the last scan."""
        published = None
        for child in self.children:
            if child.spec.ends_session:
                part = read_json(self.out_dir / "metrics" / f"{child.name}.json")
                if isinstance(part, dict) and isinstance(part.get("scans_published"), int):
                    published = part["scans_published"]
        if not published:
            return
        # every running node that reports Progress, with what its current process reported (-1: nothing yet)
        local = {c.name for c in self.children if c.proc is not None and c.proc.poll() is None}
        deadline = time.monotonic() + DRAIN_S
        while time.monotonic() < deadline:
            with self._alive_lock:
                # a node is as far as its slowest robot (a grid of several robots reports each)
                where = {n: min(self.progress.get(n, {}).values(), default=-1) for n in self.progress_nodes & local}
                behind = {n: seq for n, seq in where.items() if seq < published - 1}
            if not behind:
                return
            time.sleep(POLL_S)
        say("launch", f"still behind after {DRAIN_S:g} s: " + ", ".join(f"{n} at {s}" for n, s in sorted(behind.items())))

    def _on_liveliness(self, key: str, alive: bool) -> None:
        name = node_of(key)
        with self._alive_lock:
            if alive:
                self.alive.add(name)
                self.seen_alive.add(name)
            else:
                self.alive.discard(name)

    # -- supervision -------------------------------------------------------------
    def _check_hang(self, child: Child, now: float) -> None:
        """Kill a hung node (its own heartbeat file says so, or has stopped coming): it restarts by its policy.

        Local to this host: the node's runner writes ``.run/<node>.hb.json``
        once a second; a frozen process (SIGSTOP) stops writing it, and a node
        thread stuck in a handler leaves its input waiting. A network
        partition changes neither.
        """
        from irmap.framework.runner import heartbeat_path
        from irmap.framework.statefile import read_json

        proc = child.proc
        if proc is None or child.kill_reason is not None:
            return
        hb = read_json(heartbeat_path(self.out_dir, child.name))
        timeout = child.spec.hang_timeout_s
        why = None
        if not isinstance(hb, dict) or hb.get("pid") != proc.pid:
            # not up yet: a setup may be slow (imports, a checkpoint, the replay), but no slower than a first start
            # may be (ALIVE_TIMEOUT_S); a restarted process stuck there would otherwise hold the session for ever
            if now - child.started_at <= ALIVE_TIMEOUT_S + timeout:
                return
            why = f"not up {now - child.started_at:.1f} s after its start"
        elif hb.get("phase") != "run":
            return  # stopping: writing its outputs takes what it takes (its bus's close is bounded: runner.py)
        elif now - float(hb.get("t", now)) > timeout:
            why = f"no heartbeat for {now - float(hb['t']):.1f} s (stopped or frozen)"
        elif hb.get("pending", 0) > 0 and not hb.get("exempt") and now - float(hb.get("last_dispatch", now)) > timeout:
            why = f"{hb['pending']} messages waiting and no handler returned for {now - float(hb['last_dispatch']):.1f} s"
        if why is None:
            return
        say("launch", f"WARNING {child.name} is hung ({why}; hang_timeout_s {timeout:g}): killing it")
        child.kill_reason = "hung"
        try:
            proc.send_signal(signal.SIGUSR1)  # its stacks into its log, when it can still run
            time.sleep(0.2)
            proc.kill()
        except ProcessLookupError:
            pass

    def _handle_exit(self, child: Child, rc: int, now: float) -> None:
        child.exit_codes.append(rc)
        child.proc = None
        how = f"signal {-rc}" if rc < 0 else f"code {rc}"
        if child.kill_reason is not None:
            how, child.kill_reason = child.kill_reason, None
        if child.spec.ends_session and rc == 0:
            say("launch", f"{child.name} finished: ending the session")
            self.end_reason = f"{child.name} finished"
            self.stop_requested.set()
            return
        policy = child.spec.restart
        want = policy.policy == "always" or (policy.policy == "on-failure" and rc != 0)
        if not want:
            if rc == 0:
                say("launch", f"{child.name} exited with code 0")
                return
            say("launch", f"{child.name} failed ({how}); restart policy '{policy.policy}': stopping the session")
            self.failed_nodes.append(child.name)
            self.end_reason = f"{child.name} failed"
            self.stop_requested.set()
            return
        while child.restarts and now - child.restarts[0] > policy.window_s:
            child.restarts.popleft()
        if len(child.restarts) >= policy.max_restarts:
            say("launch", f"{child.name} failed ({how}) {len(child.restarts) + 1} times within "
                          f"{policy.window_s:g} s: giving up, stopping the session")
            self.failed_nodes.append(child.name)
            self.end_reason = f"{child.name} failed too often"
            self.stop_requested.set()
            return
        delay = policy.backoff_s * (2 ** len(child.restarts))
        child.restarts.append(now)
        child.n_restarts += 1
        child.restart_reasons.append(how)
        child.restart_at = now + delay
        say("launch", f"{child.name} exited ({how}); restarting in {delay:.2f} s "
                      f"({len(child.restarts)}/{policy.max_restarts} in {policy.window_s:g} s)")

    def _supervise_once(self) -> None:
        if self._signal is not None and not self.stop_requested.is_set():
            name = signal.Signals(self._signal).name
            say("launch", f"{name}: stopping the session")
            self.end_reason = name
            self.stop_requested.set()
        now = time.monotonic()
        check_hangs = now >= self._next_hang_check
        if check_hangs:
            self._next_hang_check = now + HANG_CHECK_S
        for child in self.children:
            if child.proc is not None:
                rc = child.proc.poll()
                if rc is not None:
                    self._handle_exit(child, rc, now)
                elif check_hangs and not self.stop_requested.is_set():
                    self._check_hang(child, now)
            elif child.restart_at is not None and now >= child.restart_at and not self.stop_requested.is_set():
                self._start(child)
        # a node that ends the session but runs elsewhere (--only): its token vanishing ends it here
        local = {c.name for c in self.children}
        with self._alive_lock:
            for name, spec in self.m.nodes.items():
                if spec.ends_session and name not in local and name in self.seen_alive and name not in self.alive:
                    self.end_reason = f"{name} (remote) finished"
                    self.stop_requested.set()

    def _wait_alive(self) -> None:
        deadline = time.monotonic() + ALIVE_TIMEOUT_S
        names = {c.name for c in self.children}
        while not self.stop_requested.is_set():
            with self._alive_lock:
                missing = names - self.seen_alive
            if not missing:
                say("launch", f"all {len(names)} nodes alive: {', '.join(c.name for c in self.children)}")
                return
            if time.monotonic() > deadline:
                raise LaunchError(f"nodes not alive after {ALIVE_TIMEOUT_S:g} s: {', '.join(sorted(missing))}",
                                  ["see their log lines above"])
            self._supervise_once()
            time.sleep(POLL_S)

    # -- the whole session -----------------------------------------------------
    def _topology(self):
        """(listen endpoints, whether this launcher opens the router, the TLS files) of this launcher."""
        m = self.m
        if self.host is None:
            return resolve_listen(m.bus.listen, m.bus.transport), True, m.bus.tls_files()
        from irmap.framework.tls import TlsFiles

        spec = m.hosts[self.host]
        tls = TlsFiles(spec.tls.ca, spec.tls.cert, spec.tls.key) if spec.tls else None
        if spec.role == "base":
            return resolve_listen(spec.listen, m.bus.transport), True, tls
        return list(spec.connect or m.hosts[m.base_host()].listen), False, tls

    def _join(self, zcfg: Path | None, tls) -> Bus:
        """A client of the base host's router, which may start after this host: asked again until JOIN_S."""
        deadline = time.monotonic() + JOIN_S
        while True:
            try:
                return Bus.client(self.endpoints, zcfg, auth=self.auth, tls=tls, transport=self.m.bus.transport,
                                  encrypt=self.m.encrypted())
            except BusError as exc:
                if time.monotonic() > deadline or self._signal is not None:
                    raise LaunchError(f"host {self.host}: the base host's router did not let it in within "
                                      f"{JOIN_S:g} s ({', '.join(self.endpoints)})", exc.problems) from None
                say("launch", f"host {self.host}: waiting for the base host's router on {', '.join(self.endpoints)}")

    def _acl(self) -> dict | None:
        """The base host's access control (framework/acl.py): when every host is known by its certificate."""
        m = self.m
        if self.host is None:
            return None
        if m.bus.transport == "zeromq":
            say("launch", "WARNING no access control by role: that is the Zenoh router's; on zeromq every host with "
                          "the credentials may publish any key (docs/interop.md, ZeroMQ)")
            return None
        if any(h.tls is None for h in m.hosts.values()):
            say("launch", "WARNING no access control: a host without bus TLS files cannot be told apart")
            return None
        from irmap.framework.acl import access_control

        return access_control(m.session, {h: s.role for h, s in m.hosts.items()},
                              {h: [n for n, s in m.nodes.items() if s.host == h] for h in m.hosts},
                              {h: [f"{s.config.get('robot') or DEFAULT_ROBOT_ID}/{s.config['learner']}" for s in m.nodes.values()
                                   if s.host == h and isinstance(s.config.get("learner"), str)] for h in m.hosts})

    def _hello(self, base: bool) -> None:
        """The base host answers what it speaks; another host asks and refuses a different protocol."""
        m = self.m
        mine = HostHello(host=self.host, irmap_version=installed_version("0+unknown"), schemas=schema_versions())
        if base:
            payload, encoding = codec.encode(mine)
            key = mine.key(m.session)
            self.bus.serve(key, lambda _k, _p: [(key, payload, encoding)])
            return
        base_host = m.base_host()
        key = HostHello.key_pattern(m.session, host=base_host)
        deadline = time.monotonic() + JOIN_S
        while True:
            for r in self.bus.query(key, timeout=2.0):
                try:
                    theirs = codec.decode_as(HostHello, r.payload)
                except DecodeError as exc:
                    raise LaunchError(f"host {self.host}: the base host {base_host} answered what it speaks in a form "
                                      f"this irmap {mine.irmap_version} cannot read", [str(exc)]) from None
                refuse_protocol(mine, theirs)
                return
            if time.monotonic() > deadline or self._signal is not None:
                raise LaunchError(f"host {self.host}: the base host {base_host} did not say what it speaks within "
                                  f"{JOIN_S:g} s", ["is its launcher running (irmap launch MANIFEST --host "
                                                    f"{base_host})?"])
            time.sleep(0.5)

    def run(self) -> int:
        m = self.m
        self.endpoints, opens_router, tls = self._topology()
        from irmap.framework.sessions import credentials_for

        if m.bus.credentials is not None:
            # a distributed session: every host presents the credentials of the file the manifest names
            self.auth, joins = Credentials.from_dict(json.loads(m.bus.credentials.read_text())), not opens_router
        else:
            # Fresh bus credentials, or (bus.connect) those of the session this launcher joins:
            # its router accepts only them; the registry entry (0600) and the nodes' environment carry them.
            self.auth, joins = credentials_for(m.session, m.bus.connect)
        # Register first: a launch refused as "already running" touches nothing,
        # not even the output folder that the running session may be using.
        entry_path = register(SessionEntry(m.session, self.endpoints, os.getpid(), str(self.out_dir), m.file,
                                           auth=self.auth.to_dict(), joined=joins,
                                           tls=tls.to_dict() if tls else None, transport=m.bus.transport,
                                           encrypt=m.encrypted()))
        old_handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}

        def on_signal(signum: int, _frame: object) -> None:
            self._signal = signum

        for s in old_handlers:
            signal.signal(s, on_signal)
        # like every node's runner: `kill -USR1 <launcher pid>` prints its threads' stacks, for a session that hangs
        try:
            faulthandler.register(signal.SIGUSR1, all_threads=True)
            dumps = True
        except (OSError, ValueError, AttributeError):  # no real stderr (a test's capture, an embedding program's)
            dumps = False
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            run_dir = self.out_dir / ".run"
            run_dir.mkdir(exist_ok=True)
            for f in (self.out_dir / "metrics").glob("*.json"):
                f.unlink()
            # a new run starts from nothing: checkpoints of an earlier run must not be resumed,
            # nor its heartbeats read
            shutil.rmtree(self.out_dir / STATE_DIR, ignore_errors=True)
            for f in [*run_dir.glob("*.hb.json"), *(self.out_dir / "logs").glob("*.log")]:
                f.unlink(missing_ok=True)  # a node's log holds its run: its restarts append, a new run starts anew
            zcfg = Path(m.bus.zenoh_config) if m.bus.zenoh_config else None
            if opens_router:
                acl = self._acl()
                if acl is not None:  # what the router refuses is counted and said (framework/acl.py)
                    from irmap.framework.acl import DenialAudit

                    self.audit = DenialAudit(lambda host, message, key: (
                        f"    launch | WARNING access control refused host {host}: {message} on {key} "
                        f"(not its role's; each one counted in metrics.json bus.denied)")).start()
                self.bus = Bus.router(self.endpoints, m.bus.connect, zcfg, auth=self.auth, tls=tls, acl=acl,
                                      transport=m.bus.transport, encrypt=m.encrypted())
            else:  # another host of the session: a client of the base host's router, as its nodes are
                self.bus = self._join(zcfg, tls)
        except BaseException:
            entry_path.unlink(missing_ok=True)
            for s, h in old_handlers.items():
                signal.signal(s, h)
            if dumps:
                faulthandler.unregister(signal.SIGUSR1)
            if self.audit is not None:
                self.audit.stop()
            raise
        rc = 0
        try:
            if self.host is not None:
                self._hello(opens_router)
            self.bus.watch(liveliness_key(m.session), self._on_liveliness)
            self.bus.subscribe(Progress.key_pattern(m.session), self._on_progress)
            connect = [ep.replace("0.0.0.0", "127.0.0.1") for ep in self.endpoints] + list(m.bus.connect)
            for name, spec in m.nodes.items():
                if self.only and name not in self.only:
                    continue
                run = RunSpec(session=m.session, name=name, kind=spec.kind, config=m.configs[name].model_dump(mode="json"),
                              connect=connect, transport=m.bus.transport, encrypt=m.encrypted(), zenoh_config=str(zcfg) if zcfg else None,
                              tls=tls.to_dict() if tls else None,
                              out_dir=str(self.out_dir), log_level=self.log_level)
                path = run_dir / f"{name}.json"
                path.write_text(run.model_dump_json(indent=2))
                self.children.append(Child(name, spec, path))
            say("launch", f"session {m.session!r} on {', '.join(self.endpoints)}; outputs in {self.shown_out}")
            for child in self.children:
                self._start(child)
            try:
                self._wait_alive()
            except LaunchError as exc:
                say("launch", str(exc))
                self.failed_nodes.append("startup")
                self.stop_requested.set()
            while not self.stop_requested.is_set():
                self._supervise_once()
                time.sleep(POLL_S)
        finally:
            # producers first: the simulator says how far it got ("done"); the others may then
            # finish the scans in flight (their Progress reaching the last one) before they stop
            for child in self.children:
                if child.spec.ends_session:
                    child.restart_at = None
                    self._stop(child)
            # a node that crashed and waits for its restart, or is found dead now (the grid, just as the run
            # ended), comes back first: it resumes from its checkpoint and the replay, and catches up
            for _ in range(3):
                revived = [c.name for c in self.children if self._revive(c)]
                self._finish_restarts()
                self._drain()
                if not revived:
                    break
            # then downstream first: with nothing in flight, a node found dead at its turn (the grid) can
            # still be restarted while the nodes upstream of it are there to replay what it lacks
            for child in self.children:
                child.restart_at = None
            for child in reversed(self.children):
                if self._revive(child):
                    self._come_back(child)
                if self._stop(child):  # killed from outside as it stopped: it comes back and finishes, once
                    self._come_back(child)
                    if self._stop(child):
                        say("launch", f"{child.name} killed again as it stopped: its outputs may be unwritten")
                        child.restart_at = None
                        self.failed_nodes.append(child.name)
            for s, h in old_handlers.items():
                signal.signal(s, h)
            if dumps:
                faulthandler.unregister(signal.SIGUSR1)
            self.bus.close()
            if self.audit is not None:
                self.audit.stop()  # after the router: every refusal it logged is counted before the merge
            metrics = self._merge_metrics()
            entry_path.unlink(missing_ok=True)
        lost = {name: m.get("scans_lost") for name, m in (metrics.get("streams") or {}).items()
                if m.get("scans_lost")}
        if self.failed_nodes:
            rc = EXIT_FAILED
            say("launch", f"session failed: {', '.join(self.failed_nodes)}")
        elif lost:
            rc = EXIT_LOST
        say("launch", f"done ({self.end_reason or 'stopped'}). Outputs in {self.shown_out}")
        say("launch", summary_line(metrics))
        if lost:
            say("launch", "WARNING scans lost: " + ", ".join(f"{n} {k}" for n, k in sorted(lost.items()))
                + f" (exit code {rc}; see {self.shown_out / 'logs'})")
        return rc

    def _merge_metrics(self) -> dict[str, Any]:
        nodes = {c.name: {"exit_codes": c.exit_codes, "restarts": c.n_restarts, "restart_reasons": c.restart_reasons}
                 for c in self.children}
        bus: dict[str, Any] = {"transport": self.m.bus.transport}
        if self.audit is not None:
            bus["denied"] = self.audit.counts()
        if self.m.bus.transport == "zeromq" and self.bus is not None:
            bus["refused_connections"] = self.bus.denied  # failed CURVE handshakes at the proxy
        extra = {"bus": bus}
        return merge_metrics(self.out_dir, self.m.session, nodes, warn=lambda line: say("launch", line), extra=extra)


def refuse_protocol(mine: HostHello, theirs: HostHello) -> None:
    """LaunchError naming the schemas whose versions differ and which host to upgrade, or nothing."""
    names = sorted(set(mine.schemas) | set(theirs.schemas))
    diff = [f"{n}: {mine.host} {mine.schemas.get(n, 'none')}, {theirs.host} {theirs.schemas.get(n, 'none')}"
            for n in names if mine.schemas.get(n) != theirs.schemas.get(n)]
    if not diff:
        return

    def key(v: str) -> tuple:
        return tuple(int(p) if p.isdigit() else -1 for p in v.replace("+", ".").split("."))

    older = mine if key(mine.irmap_version) < key(theirs.irmap_version) else theirs
    newer = theirs if older is mine else mine
    raise LaunchError(f"host {mine.host} (irmap {mine.irmap_version}) and the base host {theirs.host} (irmap "
                      f"{theirs.irmap_version}) speak different protocols: upgrade host {older.host} to irmap "
                      f"{newer.irmap_version}", diff)


def launch(manifest: Manifest, out_dir: Path, only: list[str] = (), log_level: str = "INFO",
           host: str | None = None) -> int:
    return Launcher(manifest, out_dir, only, log_level, host).run()
