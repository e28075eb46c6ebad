"""The node runner: one OS process, one node.

``python -m framework.runner SPEC.json`` is what the launcher starts for each
node. It loads the kind, validates the config, opens the process's single
bus session, runs the node, and gives it a liveliness token
(``irmap/<session>/@node/<name>``), a ``NodeStatus`` once a second and a clean
stop on SIGINT/SIGTERM. On the way out it writes the node's metrics to
``<out>/metrics/<name>.json`` for the launcher to merge (another package's
kind under ``nodes.<name>``, framework/metrics.py).
"""

from __future__ import annotations

import faulthandler
import logging
import os
import select
import signal
import sys
import threading
import time
from pathlib import Path

from typing import TYPE_CHECKING

# Only the standard library at import time: main() must install its signal
# handling before the slow imports (Zenoh, pydantic, the kind's own), or a
# SIGTERM during start-up would kill the node by the default action.
if TYPE_CHECKING:
    from irmap.framework.node import Node, NodeContext
    from irmap.framework.runspec import RunSpec

#: NodeStatus period (s)
STATUS_PERIOD_S = 1.0


def _status(ctx: NodeContext, node: Node, started: float):
    from irmap.framework.messages import NodeStatus

    c = ctx.counters
    try:
        extra = {k: float(v) for k, v in node.status_extra().items()}
    except Exception:
        ctx.log.debug("status_extra failed", exc_info=True)
        extra = {}
    return NodeStatus(
        node=ctx.name, kind=ctx.kind, pid=os.getpid(), uptime_s=time.monotonic() - started,
        received=c.received, rejected=c.rejected, published=c.published, extra=extra,
    )


def _publish_status(ctx: NodeContext, node: Node, started: float) -> None:
    from irmap.framework import codec

    msg = _status(ctx, node, started)
    payload, encoding = codec.encode(msg)
    ctx.bus.publish(msg.key(ctx.session), payload, encoding, lossless=False)


def heartbeat_path(out_dir: Path, name: str) -> Path:
    """``<out>/.run/<node>.hb.json``: what the launcher's hang watchdog reads (same host, same clock)."""
    return Path(out_dir) / ".run" / f"{name}.hb.json"


def _beat(ctx: NodeContext, phase: str) -> None:
    """Write the heartbeat: the node thread's last dispatch, its queue, whether a long operation is exempt.

    CLOCK_MONOTONIC is one clock for every process of the machine, so the
    launcher compares these times with its own.
    """
    from irmap.framework.statefile import node_state_dir, write_json

    pending, last, exempt = ctx.hang_state()
    write_json(heartbeat_path(ctx.out_dir, ctx.name),
               {"pid": os.getpid(), "t": time.monotonic(), "phase": phase, "pending": pending,
                "last_dispatch": last, "exempt": exempt})
    write_json(node_state_dir(ctx.out_dir, ctx.name) / "counters.json", ctx.counters.snapshot())


def _watch_signals(stop_event: threading.Event, log: logging.Logger) -> None:
    """SIGINT/SIGTERM set the stop event, a second one exits at once; SIGHUP
    (the launcher died, see :func:`_die_with_launcher`) sets the stop event.

    A Python signal handler runs on the main thread between two bytecodes,
    possibly inside ``Event.set`` itself: taking the event's lock there can
    deadlock. So the handler does nothing; the C-level handler writes the
    signal number to a pipe (``set_wakeup_fd``) and a thread sets the event.
    """
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: None)

    launcher = int(os.environ.get("IRMAP_LAUNCHER_PID", "0"))

    def watch() -> None:
        count = 0
        while True:
            ready, _, _ = select.select([r], [], [], 0.5)
            if not ready:
                # The parent-death signal is not always delivered when a
                # multi-threaded launcher is SIGKILLed: look for ourselves.
                if launcher and os.getppid() != launcher and not stop_event.is_set():
                    log.warning("the launcher (pid %d) is gone: stopping", launcher)
                    stop_event.set()
                continue
            for signum in os.read(r, 16):
                if signum == signal.SIGHUP:  # the launcher died (may come more than once)
                    stop_event.set()
                    continue
                if signum not in (signal.SIGTERM, signal.SIGINT):
                    continue
                count += 1
                if count == 1:
                    stop_event.set()
                else:
                    # asked twice: the user wants it gone, outputs or not
                    log.warning("second %s: exiting now", signal.Signals(signum).name)
                    os._exit(128 + signum)

    threading.Thread(target=watch, name="signals", daemon=True).start()


def run_node(spec: RunSpec, stop_event: threading.Event) -> int:
    from irmap.framework.bus import Bus
    from irmap.framework.errors import IrmapError
    from irmap.framework.messages import liveliness_key
    from irmap.framework.node import NodeContext
    from irmap.framework.plugins import load_kind

    log = logging.getLogger(spec.name)
    node_cls = load_kind(spec.kind)
    config = node_cls.Config.model_validate(spec.config)
    out_dir = Path(spec.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    from irmap.framework.tls import TlsFiles

    tls = TlsFiles.from_dict(spec.tls) if spec.tls else None
    bus = Bus.client(spec.connect, Path(spec.zenoh_config) if spec.zenoh_config else None, auth_from_env=True,
                     tls=tls, transport=spec.transport, encrypt=spec.encrypt)
    ctx = NodeContext(session=spec.session, name=spec.name, kind=spec.kind, bus=bus, out_dir=out_dir, log=log,
                      stop_event=stop_event)

    started = time.monotonic()
    node: Node | None = None
    status_thread: threading.Thread | None = None
    beat_thread: threading.Thread | None = None
    rc = 1
    if ctx.restart:
        from irmap.framework.statefile import node_state_dir, read_json

        saved = read_json(node_state_dir(out_dir, spec.name) / "counters.json")
        if isinstance(saved, dict):
            ctx.counters.restore(saved)  # counts of the process before this restart
    try:
        node = node_cls(ctx, config)
        node.setup()
        bus.declare_token(liveliness_key(spec.session, spec.name))
        ctx.last_dispatch = time.monotonic()

        def status_loop() -> None:
            while not ctx.stop_event.wait(STATUS_PERIOD_S):
                try:
                    _publish_status(ctx, node, started)
                    ctx.republish_progress()
                except Exception:
                    log.debug("status publish failed", exc_info=True)

        def beat_loop() -> None:
            # its own thread, touching no bus: a congested bus must not look like a hang
            while True:
                try:
                    _beat(ctx, "run")
                except Exception:
                    log.debug("heartbeat failed", exc_info=True)
                if ctx.stop_event.wait(STATUS_PERIOD_S):
                    break

        beat_thread = threading.Thread(target=beat_loop, name="heartbeat", daemon=True)
        beat_thread.start()
        status_thread = threading.Thread(target=status_loop, name="status", daemon=True)
        status_thread.start()
        log.info("alive (pid %d)", os.getpid())
        ctx.cpu_at_run = time.process_time()  # the CPU a node's run costs, every thread (nodes.<name>.cpu_s)
        rc = int(node.run() or 0)
    except IrmapError as exc:
        log.error("%s", exc)
        rc = 2
    except Exception:
        log.exception("node failed")
        rc = 1
    finally:
        ctx.stop_event.set()
        if status_thread is not None:
            status_thread.join(timeout=2 * STATUS_PERIOD_S)  # no publish may race the close below
        if beat_thread is not None:
            beat_thread.join()  # it only writes a file: no "run" beat may come after the "closing" one
        try:
            _beat(ctx, "closing")  # the watchdog leaves a stopping node alone
        except Exception:
            log.debug("heartbeat failed", exc_info=True)
        if node is not None:
            rc = _finish(ctx, node, started, out_dir, rc)
        _close_bus(bus, log)
    return rc


#: how long a node's bus may take to close once its outputs are written, s; the process then exits anyway
BUS_CLOSE_S = 5.0


def _close_bus(bus, log: logging.Logger) -> None:
    """Close the bus, BUS_CLOSE_S at most: everything is written by then, and a close stuck in the bus library
    (a callback thread that does not end) must not keep the process, and the session waiting on it, alive."""
    closer = threading.Thread(target=bus.close, name="bus close", daemon=True)
    closer.start()
    closer.join(BUS_CLOSE_S)
    if closer.is_alive():
        log.warning("the bus did not close within %g s: exiting without it; every thread's stack follows", BUS_CLOSE_S)
        faulthandler.dump_traceback(all_threads=True)


def _finish(ctx: NodeContext, node: Node, started: float, out_dir: Path, rc: int) -> int:
    """Flush outputs, write metrics, publish a last status; never raise."""
    from irmap.framework.metrics import json_text

    try:
        node.close()
        ctx.flush_progress()  # what a busy node held back: its last scans are processed, say so
    except Exception:
        ctx.log.exception("close failed")
        rc = rc or 1
    try:
        from irmap.framework.metrics import node_part, third_party_kind
        from irmap.framework.statefile import write_atomic

        # another package's kind writes under nodes.<name>: its keys cannot collide with another node's
        metrics = node_part(ctx.name, ctx.counters.snapshot(), node.metrics() or {},
                            namespaced=third_party_kind(ctx.kind), warn=lambda line: ctx.log.warning("%s", line))
        if ctx.cpu_at_run is not None:
            metrics["nodes"][ctx.name]["cpu_s"] = round(time.process_time() - ctx.cpu_at_run, 4)
        mdir = out_dir / "metrics"
        mdir.mkdir(parents=True, exist_ok=True)
        write_atomic(mdir / f"{ctx.name}.json", json_text(metrics))
        if ctx.tracer is not None:
            ctx.tracer.dump(out_dir / "trace" / f"{ctx.name}.json")
    except Exception:
        ctx.log.exception("writing metrics failed")
        rc = rc or 1
    try:
        _publish_status(ctx, node, started)
    except Exception:
        ctx.log.debug("last status publish failed", exc_info=True)
    return rc


class _LaunchPipeHandler(logging.StreamHandler):
    """Logs to the launcher's pipe; once that pipe is broken (the launcher died),
    logs go nowhere instead of failing on every line while the node stops."""

    def handleError(self, record: logging.LogRecord) -> None:
        if isinstance(sys.exc_info()[1], OSError):
            self.setStream(open(os.devnull, "w"))
            return
        super().handleError(record)


def _die_with_launcher() -> None:
    """Ask the kernel for SIGHUP when the launcher dies, so no node outlives it.

    Not SIGTERM: the kernel may deliver the parent-death signal more than
    once, and a second SIGTERM means "exit now, outputs or not".
    """
    launcher = os.environ.get("IRMAP_LAUNCHER_PID")
    if not launcher or not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGHUP)
    except OSError:
        return
    if os.getppid() != int(launcher):  # it died before we asked
        sys.exit(1)


def main(argv: list[str] | None = None) -> int:
    # Signals first: a Ctrl-C while the kind's imports or the bus connection
    # are still under way must stop the node cleanly, not kill it.
    stop_event = threading.Event()
    _watch_signals(stop_event, logging.getLogger("runner"))
    _die_with_launcher()
    # SIGUSR1 dumps every thread's stack: the launcher asks for it before it
    # SIGKILLs a node that did not stop in time, so a hang leaves a trace.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m framework.runner SPEC.json  (started by `irmap launch`)", file=sys.stderr)
        return 2
    import pydantic

    from irmap.framework.errors import IrmapError
    from irmap.framework.runspec import RunSpec

    try:
        spec = RunSpec.model_validate_json(Path(argv[0]).read_text())
    except (OSError, pydantic.ValidationError) as exc:
        print(f"runner: bad spec {argv[0]}: {exc}", file=sys.stderr)
        return 2
    handler = _LaunchPipeHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("%(levelname)-7s %(message)s"))
    handlers: list[logging.Handler] = [handler]
    try:  # the node's log in the output folder too, kept across its restarts
        logs = Path(spec.out_dir) / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        to_file = logging.FileHandler(logs / f"{spec.name}.log", encoding="utf-8")
        to_file.setFormatter(logging.Formatter("%(asctime)s pid %(process)d %(levelname)-7s %(message)s"))
        handlers.append(to_file)
    except OSError as exc:
        print(f"runner: cannot write the log file: {exc}", file=sys.stderr)
    logging.basicConfig(level=spec.log_level, handlers=handlers)
    try:
        rc = run_node(spec, stop_event)
    except IrmapError as exc:
        logging.getLogger(spec.name).error("%s", exc)
        rc = 2
    # Outputs are written and the bus is closed: leave now rather than wait in
    # interpreter shutdown for threads the bus library may still hold.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    sys.exit(main())
