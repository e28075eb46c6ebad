"""The node contract: what a node kind provides and what the runner gives it.

A kind subclasses :class:`Node`, declares a pydantic ``Config`` and sets
``NODE = ThatClass`` in its module. The runner (:mod:`framework.runner`)
constructs it with a :class:`NodeContext` and its validated config, then calls
``setup()``, ``run()`` and ``close()`` in that order, in one thread.

Incoming messages are decoded on bus threads and queued; the node's handlers
run in the node's own thread when ``run()`` (or :meth:`NodeContext.poll`)
dispatches them, so node code needs no locks. A payload that does not decode
is counted as rejected, logged and dropped; the node goes on.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import pydantic

from framework import codec
from framework.bus import Bus, Received
from framework.errors import BusError, DecodeError
from framework.messages import Message

M = TypeVar("M", bound=Message)

#: how often a node's rejected payloads are logged at most (one line per key per period)
REJECT_LOG_PERIOD_S = 5.0


class Counters:
    """received / rejected / published / dropped: the numbers every node status carries.

    Bus threads (one per subscription) and the node thread both count, so
    every increment goes through :meth:`add` and its lock.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received = 0
        self.rejected = 0
        self.published = 0
        #: valid messages dropped because the node fell behind (``max_pending``)
        self.dropped = 0

    def add(self, name: str, n: int = 1) -> int:
        with self._lock:
            value = getattr(self, name) + n
            setattr(self, name, value)
            return value


class NodeContext:
    """Everything the runner gives a node: its name, session, bus, outputs, stop flag."""

    def __init__(self, *, session: str, name: str, kind: str, bus: Bus, out_dir: Path, log: logging.Logger,
                 stop_event: threading.Event | None = None):
        self.session = session
        self.name = name
        self.kind = kind
        self.bus = bus
        self.out_dir = out_dir
        self.log = log
        self.counters = Counters()
        self.stop_event = stop_event or threading.Event()
        # queue.Queue, not SimpleQueue: CPython 3.11's SimpleQueue.get(timeout)
        # can block for ever once a signal interrupts its wait (seen here as
        # nodes that would not stop on SIGTERM); Queue waits through a
        # threading.Condition, which retries correctly.
        self._inbox: queue.Queue[tuple[Callable[[Any], None], Message]] = queue.Queue()
        self._last_reject_log: dict[str, float] = {}

    # -- publishing ------------------------------------------------------------
    def publish(self, msg: Message, *, lossless: bool = True) -> None:
        payload, encoding = codec.encode(msg)
        self.bus.publish(msg.key(self.session), payload, encoding, lossless=lossless)
        self.counters.add("published")

    # -- subscribing ---------------------------------------------------------
    def subscribe(
        self, cls: type[M], handler: Callable[[M], None], key: str | None = None, max_pending: int | None = None
    ) -> None:
        """Queue every valid ``cls`` message under ``key`` (default: all of them) for ``handler``.

        With ``max_pending``, a message that arrives while that many of this
        subscription are still queued is dropped and counted: for nodes that
        must never slow the pipeline (the Rerun logger). Without it nothing
        is dropped; the simulator's flow control bounds the queue.
        """
        key = key or cls.key_pattern(self.session)
        # each counter is written by one thread only (bus thread / node thread)
        enqueued, dispatched = [0], [0]

        def run_handler(msg: M) -> None:
            dispatched[0] += 1
            handler(msg)

        def on_sample(sample: Received) -> None:
            try:
                got = codec.parse_encoding(sample.encoding)
                if got is not cls:
                    raise DecodeError(f"expected {cls.schema_name}, got {got.schema_name}")
                msg = codec.decode_as(cls, sample.payload)
                if msg.key(self.session) != sample.key:
                    # the key is derived from the fields: a mismatch is a lying sender
                    raise DecodeError(f"fields say {msg.key(self.session)}, published on {sample.key}")
            except DecodeError as exc:
                self.reject(sample.key, exc)
                return
            self.counters.add("received")
            if max_pending is not None and enqueued[0] - dispatched[0] >= max_pending:
                self.counters.add("dropped")
                return
            enqueued[0] += 1
            self._inbox.put((run_handler, msg))

        self.bus.subscribe(key, on_sample)

    def reject(self, key: str, exc: Exception) -> None:
        """Count, log (rate-limited) and drop one bad payload."""
        rejected = self.counters.add("rejected")
        now = time.monotonic()
        if now - self._last_reject_log.get(key, -1e9) >= REJECT_LOG_PERIOD_S:
            self._last_reject_log[key] = now
            self.log.warning("dropped a bad payload on %s (%d rejected so far): %s", key, rejected, exc)

    # -- dispatching ---------------------------------------------------------
    def serve(self, key: str, handler: Callable[[str, bytes], list[Message]], timeout: float = 5.0) -> None:
        """Answer queries on ``key`` with ``handler(query key, payload) -> messages``, run in the node thread.

        The bus thread hands the query over and waits (up to ``timeout``) for
        the node thread, so a handler reads the node's state without locks.
        """

        def on_query(qkey: str, payload: bytes) -> list[tuple[str, bytes, str]]:
            done, lock, box = threading.Event(), threading.Lock(), {}

            def run(_: object) -> None:
                with lock:  # a query its asker was told timed out must not act later
                    if box.get("cancelled"):
                        return
                    box["started"] = True
                try:
                    box["msgs"] = handler(qkey, payload)
                except Exception as exc:  # answered as an error reply, node goes on
                    box["err"] = exc
                finally:
                    done.set()

            self._inbox.put((run, None))
            deadline = time.monotonic() + timeout
            while not done.wait(0.1):
                if time.monotonic() < deadline and not self.stop_event.is_set():
                    continue
                with lock:
                    if not box.get("started"):
                        box["cancelled"] = True
                        why = "is stopping" if self.stop_event.is_set() else f"did not get to it within {timeout:g} s"
                        raise BusError(f"{self.name} {why}: the query was not handled, nothing was done")
                done.wait()  # it is running: its answer is the truth
                break
            if "err" in box:
                raise box["err"]
            return [(m.key(self.session), *codec.encode(m)) for m in box["msgs"]]

        self.bus.serve(key, on_query)

    def watch(self, pattern: str, handler: Callable[[str, bool], None]) -> None:
        """Liveliness changes under ``pattern`` as ``handler(key, alive)``, run in the node thread."""
        self.bus.watch(pattern, lambda key, alive: self._inbox.put((lambda m: handler(*m), (key, alive))))

    def poll(self, timeout: float = 0.0) -> int:
        """Run the handlers of queued messages in this thread; wait up to ``timeout`` for the first.

        Handles at most what was queued when it started (plus the first it
        waited for), so a stream that outpaces its handler cannot keep it
        from returning, and the caller can see its stop flag.
        """
        try:
            first = self._inbox.get(timeout=timeout) if timeout > 0 else self._inbox.get_nowait()
        except queue.Empty:
            return 0
        budget = self._inbox.qsize()
        item, n = first, 0
        while True:
            handler, msg = item
            try:
                handler(msg)
            except Exception:
                self.counters.add("rejected")
                self.log.exception("handler failed on %s seq=%s; message dropped", type(msg).__name__, getattr(msg, "seq", "-"))
            n += 1
            if n > budget or self.stop_event.is_set():
                return n
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return n

    def spin(self, period: float = 0.1, tick: Callable[[], None] | None = None) -> None:
        """Dispatch until stopped; call ``tick`` about every ``period`` seconds."""
        next_tick = time.monotonic() + period
        while not self.stop_event.is_set():
            self.poll(timeout=min(period, max(0.0, next_tick - time.monotonic())) or 0.001)
            if tick is not None and time.monotonic() >= next_tick:
                tick()
                next_tick = time.monotonic() + period
        self.poll()


class Node:
    """Base class of every node kind.

    Subclasses set ``Config`` (a pydantic model with ``extra='forbid'``) and
    override what they need:

    * ``setup()``: declare subscriptions and queryables (before the node is
      announced alive, so nothing published after "alive" is missed);
    * ``run()``: the main loop; the default dispatches messages until stopped.
      Return an exit code (0 / None for success);
    * ``close()``: flush outputs; called after ``run()``, also on SIGTERM;
    * ``metrics()``: a dict merged into the session's ``metrics.json``;
    * ``status_extra()``: extra numbers for the once-a-second ``NodeStatus``;
      called from the runner's status thread, so it must only read.
    """

    Config: ClassVar[type[pydantic.BaseModel]]

    def __init__(self, ctx: NodeContext, config: pydantic.BaseModel):
        self.ctx = ctx
        self.config = config

    def setup(self) -> None:
        pass

    def run(self) -> int | None:
        self.ctx.spin()
        return 0

    def close(self) -> None:
        pass

    def metrics(self) -> dict[str, Any]:
        return {}

    def status_extra(self) -> dict[str, float]:
        return {}
