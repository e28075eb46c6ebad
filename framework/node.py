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

import contextlib
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import pydantic

from irmap.framework import codec
from irmap.framework.bus import Bus, Received
from irmap.framework.errors import BusError, DecodeError, ManifestError
from irmap.framework.mapping.robot import RobotDescription, parse_robot
from irmap.framework.messages import Message, Progress, ReplayRequest, RobotDescriptionMsg, session_key
from irmap.framework.replay import CHECKPOINT_LEAD, OrderedStream, ReplayRing
from irmap.framework.trace import Tracer, trace_every

M = TypeVar("M", bound=Message)

#: A busy node reports its Progress every this many scans at most; one that has caught up (nothing left
#: in its inbox) reports at once. A quarter of the simulator's default window (32): the run never waits on a
#: report held back, and the simulator hears an eighth as many (docs/protocol.md, section 7).
PROGRESS_EVERY = 8
#: The most messages of one numbered stream a node sends in one batch (``publish(..., batch=True)``,
#: docs/protocol.md "Batches"). A busy node's batch is also cut by its next Progress (every
#: PROGRESS_EVERY scans at most), so this bounds only a source that batches on its own (the simulator).
BATCH_MAX = 16
#: how often a node's rejected payloads are logged at most (one line per key per period)
REJECT_LOG_PERIOD_S = 5.0
#: How long a node asks for a robot's description before it gives up (s): the simulator
#: serves it before its first scan, so a consumer that has a scan in hand gets it at once.
ROBOT_DESCRIPTION_TIMEOUT_S = 10.0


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
        #: rejected payloads by reason (``decode``, ``handler``, or a node's own: ``outside_extent``, ...)
        self.rejected_by: dict[str, int] = {}

    def add(self, name: str, n: int = 1) -> int:
        with self._lock:
            value = getattr(self, name) + n
            setattr(self, name, value)
            return value

    def add_rejected(self, reason: str, n: int = 1) -> int:
        with self._lock:
            self.rejected += n
            self.rejected_by[reason] = self.rejected_by.get(reason, 0) + n
            return self.rejected

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {"received": self.received, "rejected": self.rejected, "published": self.published,
                    "dropped": self.dropped, "rejected_by": dict(self.rejected_by)}

    def restore(self, saved: dict[str, Any]) -> None:
        """Counts of this node's previous process (a restart within the run), added to these."""
        with self._lock:
            for name in ("received", "rejected", "published", "dropped"):
                setattr(self, name, getattr(self, name) + int(saved.get(name, 0)))
            for reason, n in (saved.get("rejected_by") or {}).items():
                self.rejected_by[reason] = self.rejected_by.get(reason, 0) + int(n)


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
        #: what this node published of its numbered streams, for replay queries (framework/replay.py)
        self.replay = ReplayRing()
        self._replay_served: set[str] = set()
        #: the last Progress per key, published again once a second (a restarted node learns where others are)
        self._progress: dict[str, tuple[bytes, str]] = {}
        self._progress_lock = threading.Lock()
        #: per key: the seq of the last Progress sent, and one held back while busy (PROGRESS_EVERY)
        self._progress_seq: dict[str, int] = {}
        self._progress_held: dict[str, tuple[int, bytes, str]] = {}
        #: per key: (message class, payloads) held back by publish(batch=True), sent together (flush_batches)
        self._batches: dict[str, tuple[type[Message], list[bytes]]] = {}
        #: per key with a batch held: the seq of its first held message. The replay ring holds a message from
        #: the moment it is published, but a replay answers only what was sent: a held message served from the
        #: ring, then sent live, would reach the asker twice (set before the ring has it, cleared once sent;
        #: read without a lock by the replay thread)
        self._held_from: dict[str, int] = {}
        #: a batch's pop and send under one lock: two threads flushing never reorder a stream's batches
        self._send_lock = threading.RLock()
        #: a batch is sent once it holds this many messages
        self.batch_max = BATCH_MAX
        #: False (reactive nodes): what is held goes out as soon as the inbox is empty. True (a source that
        #: knows better, the simulator): only when full, before any other message, or on flush_batches()
        self.batch_until_flush = False
        #: batches being handed to their handlers right now (node thread only)
        self._busy = 0
        self.streams: list[OrderedStream] = []
        #: hang watchdog (framework.runner): when the node thread last dispatched or polled, and
        #: how many operations that may take long on purpose (a swap) are under way
        self.last_dispatch = time.monotonic()
        self._exempt = 0
        #: how many times this node was restarted within the run (0: a fresh start)
        self.restart = int(os.environ.get("IRMAP_RESTART", "0") or 0)
        self._robots: dict[str, RobotDescription] = {}
        #: the process's CPU time when run() began (framework.runner): nodes.<name>.cpu_s is what the run cost
        self.cpu_at_run: float | None = None
        #: wall-clock stamps of sampled seqs along a scan's path, with IRMAP_TRACE_EVERY (framework/trace.py)
        every = trace_every()
        self.tracer: Tracer | None = Tracer(every) if every else None

    # -- robots ------------------------------------------------------------------
    def serve_robot(self, robot: str, description: RobotDescription, text: str) -> None:
        """Answer queries on ``irmap/<session>/<robot>/description`` with the description's file text."""
        msg = RobotDescriptionMsg(robot=robot, model=description.name, hash=description.content_hash, yaml=text)
        self._robots[robot] = description
        self.serve(session_key(self.session, robot, "description"), lambda _k, _p: [msg])

    def scan_robot(self, scan: Any) -> tuple[RobotDescription | None, str | None]:
        """(the description of a scan's robot, None), or (None, why the scan cannot be read): no description
        (``no_robot_description``) or not as many readings as the robot has sensors (``ir_count``)."""
        try:
            robot = self.robot_description(scan.robot)
        except BusError as exc:
            return None, f"no_robot_description: {exc}"
        if len(scan.ir) != robot.n_ir:
            return None, f"ir_count: {len(scan.ir)} readings, the {robot.name} has {robot.n_ir} IR sensors"
        return robot, None

    def robot_description(self, robot: str, timeout: float = ROBOT_DESCRIPTION_TIMEOUT_S) -> RobotDescription:
        """The description of ``robot``, asked once of the bus (its simulator or driver serves it) and kept.

        A reply that does not decode, parse, or match its hash is counted as a
        rejection and logged; with no valid reply within ``timeout`` this raises
        :class:`BusError` saying what to check.
        """
        got = self._robots.get(robot)
        if got is not None:
            return got
        key = session_key(self.session, robot, "description")
        deadline = time.monotonic() + timeout
        while True:
            for r in self.bus.query(key, timeout=min(2.0, timeout)):
                try:
                    if r.encoding == "error":
                        raise DecodeError(f"the server answered an error: {r.payload[:200]!r}")
                    msg = codec.decode_as(RobotDescriptionMsg, r.payload)
                    desc = parse_robot(msg.yaml, key)
                    if desc.content_hash != msg.hash or desc.name != msg.model or msg.robot != robot:
                        raise DecodeError(f"robot {msg.robot!r} model {msg.model!r} hash {msg.hash[:12]} does not "
                                          f"match its text ({desc.name!r}, {desc.content_hash[:12]})")
                except (DecodeError, ManifestError) as exc:
                    self.reject(key, exc, reason="robot_description")
                    continue
                self._robots[robot] = desc
                self.log.info("robot %s: %s (description %s, %d IR sensors)", robot, desc.name,
                              desc.content_hash[:12], desc.n_ir)
                return desc
            if time.monotonic() >= deadline or self.stop_event.is_set():
                raise BusError(f"no description of robot {robot!r} on {key} after {timeout:g} s",
                               ["is the robot's simulator (or driver) running in this session? it serves the "
                                "description (docs/protocol.md, 'Robot description')"])
            self.stop_event.wait(0.2)

    # -- publishing ------------------------------------------------------------
    def publish(self, msg: Message, *, lossless: bool = True, batch: bool = False) -> None:
        """Put ``msg`` on the bus. A Progress within PROGRESS_EVERY of the last one sent is held back while
        the inbox is not empty. With ``batch`` (numbered streams only) the message is held and sent with
        the next ones of its stream in one sample (docs/protocol.md "Batches"): when ``batch_max`` are
        held, when the inbox is empty, or before this node's next message of any other kind, so that a
        Progress never goes out before the scans or patches it covers."""
        payload, encoding = codec.encode(msg)
        key = msg.key(self.session)
        cls = type(msg)
        if cls.replayable:
            if batch:
                with self._send_lock:
                    # before the ring has it (_held_from); the lowest held, should a restarted publisher go back.
                    # Should _keep fail, the mark stays until this key's next batch is sent, which clears it
                    self._held_from[key] = min(self._held_from.get(key, msg.seq), msg.seq)
                    self._keep(key, msg.seq, payload, encoding)
                    entry = self._batches.setdefault(key, (cls, []))
                    self._traced(key, msg.seq)
                    entry[1].append(payload)
                    if len(entry[1]) >= self.batch_max:
                        self._send_batch(key)
                return
            self._keep(key, msg.seq, payload, encoding)
            self._traced(key, msg.seq)
        elif cls is Progress:
            with self._progress_lock:
                last = self._progress_seq.get(key)
                busy = self._busy or not self._inbox.empty()
                if last is not None and 0 <= msg.seq - last < PROGRESS_EVERY and busy:
                    self._progress_held[key] = (msg.seq, payload, encoding)  # sent when caught up (poll)
                    return
                self._progress_held.pop(key, None)
                self._progress_seq[key] = msg.seq
                self._progress[key] = (payload, encoding)
        with self._send_lock:
            if self._batches:
                self.flush_batches()
            self.bus.publish(key, payload, encoding, lossless=lossless)
        self.counters.add("published")

    def _send_batch(self, key: str) -> None:
        """Send what is held of ``key``: one message alone as itself, several as one batch (under _send_lock)."""
        cls, held = self._batches.pop(key)
        try:
            if len(held) == 1:
                self.bus.publish(key, held[0], codec.encoding_of(cls))
            else:
                self.bus.publish(key, *codec.encode_batch(cls, held))
        finally:  # sent, or its sending failed: either way a replay may answer them now (and recover them)
            self._held_from.pop(key, None)
        self.counters.add("published", len(held))

    def flush_batches(self) -> None:
        """Send every message held by ``publish(batch=True)``."""
        with self._send_lock:
            for key in list(self._batches):
                self._send_batch(key)

    def flush_progress(self) -> None:
        """Publish every batch and Progress held back while the node was busy (it has caught up, or it stops)."""
        with self._send_lock:
            if self._batches:
                self.flush_batches()
            with self._progress_lock:
                held, self._progress_held = self._progress_held, {}
                for key, (seq, payload, encoding) in held.items():
                    self._progress_seq[key] = seq
                    self._progress[key] = (payload, encoding)
            for key, (_seq, payload, encoding) in held.items():
                self.bus.publish(key, payload, encoding)
                self.counters.add("published")

    def _caught_up(self) -> None:
        """The inbox is empty: what was held back while busy goes out now."""
        if self._progress_held or (self._batches and not self.batch_until_flush):
            self.flush_progress()

    def keep(self, msg: Message) -> None:
        """Hold a message of a numbered stream for replay without publishing it (a restarted simulator
        rebuilding its ring from the scans it published before)."""
        self._keep(msg.key(self.session), msg.seq, *codec.encode(msg))

    def _traced(self, key: str, seq: int) -> None:
        if self.tracer is not None and self.tracer.wants(seq):
            self.tracer.on_publish(self._replay_key(key)[0], seq)

    def _keep(self, key: str, seq: int, payload: bytes, encoding: str) -> None:
        self.replay.add(key, seq, payload, encoding)
        if key not in self._replay_served:
            self._serve_replay(key)

    def _replay_key(self, key: str) -> tuple[str, str]:
        """A stream's key after ``irmap/<session>/``, and the key its replay is asked on."""
        stream = key[len(session_key(self.session)) + 1:]
        return stream, ReplayRequest.key_pattern(self.session, stream=stream)

    def republish_progress(self) -> None:
        """Each Progress once more (the runner's status thread calls it every second). Under the send
        lock, as the node thread sends: a Progress is never repeated ahead of the patches it covers."""
        with self._send_lock:
            self.flush_progress()
            with self._progress_lock:
                items = list(self._progress.items())
            for key, (payload, encoding) in items:
                self.bus.publish(key, payload, encoding, lossless=False)

    def _serve_replay(self, key: str) -> None:
        """Answer ReplayRequest queries for ``key`` from the ring, on the bus thread (no node-thread wait)."""
        self._replay_served.add(key)
        stream, rkey = self._replay_key(key)

        def on_query(qkey: str, payload: bytes) -> list[tuple[str, bytes, str]]:
            req = codec.decode_as(ReplayRequest, payload)  # DecodeError: the error reply says why
            if req.stream != stream:
                raise DecodeError(f"replay query on {qkey} asks for stream {req.stream!r}")
            got = self.replay.get(key, req.from_seq, req.to_seq)
            held = self._held_from.get(key)  # read after the ring: what the ring had then and is still held
            return [(rkey, p, e) for seq, p, e in got if held is None or seq < held]

        self.bus.serve(rkey, on_query)

    # -- subscribing ---------------------------------------------------------
    def subscribe(
        self, cls: type[M], handler: Callable[[M], None], key: str | None = None, max_pending: int | None = None,
        *, traced: str | None = None, declare: bool = True, many: Callable[[list[M]], None] | None = None,
    ) -> Callable[[Received], None]:
        """Queue every valid ``cls`` message under ``key`` (default: all of them) for ``handler``.

        With ``max_pending``, a message that arrives while that many of this
        subscription are still queued is dropped and counted: for nodes that
        must never slow the pipeline (the Rerun logger). Without it nothing
        is dropped; the simulator's flow control bounds the queue. ``traced``:
        the stream name under which the tracer stamps each sampled receipt.
        A batch (docs/protocol.md "Batches") is decoded item by item, and a bad
        item costs only itself; its good messages are queued together and go
        to ``many(messages)`` if given, else to ``handler`` one by one.
        Returns the bus callback; with ``declare`` False no subscriber is
        declared, and the caller feeds the callback the samples of ``key``
        (one subscriber of a wildcard routing to several streams).
        """
        key = key or cls.key_pattern(self.session)
        # each counter is written by one thread only (bus thread / node thread)
        enqueued, dispatched = [0], [0]

        def run_handler(msg: M) -> None:
            dispatched[0] += 1
            handler(msg)

        def run_many(msgs: list[M]) -> None:
            dispatched[0] += len(msgs)
            self._busy += 1  # a batch is work waiting too: its Progress is held back as for a full inbox
            try:
                if many is not None:
                    many(msgs)
                    return
                for msg in msgs:  # as poll() does for one: a handler's failure drops its message only
                    self._handle(handler, msg)
            finally:
                self._busy -= 1

        def on_sample(sample: Received) -> None:
            try:
                if sample.encoding == codec.BATCH_ENCODING:
                    got, items = codec.decode_batch(sample.payload)
                else:
                    got, items = codec.parse_encoding(sample.encoding), (sample.payload,)
                if got is not cls:
                    raise DecodeError(f"expected {cls.schema_name}, got {got.schema_name}")
            except DecodeError as exc:
                self.reject(sample.key, exc)
                return
            msgs = []
            # a batch is queued whole or dropped whole: a bound smaller than a batch still lets it through
            full = max_pending is not None and enqueued[0] - dispatched[0] >= max_pending
            for item in items:
                try:
                    msg = codec.decode_as(cls, item)
                    if msg.key(self.session) != sample.key:
                        # the key is derived from the fields: a mismatch is a lying sender
                        raise DecodeError(f"fields say {msg.key(self.session)}, published on {sample.key}")
                except DecodeError as exc:
                    self.reject(sample.key, exc)
                    continue
                self.counters.add("received")
                if traced is not None and self.tracer is not None and self.tracer.wants(msg.seq):
                    self.tracer.on_receive(traced, msg.seq)
                if full:
                    self.counters.add("dropped")
                    continue
                msgs.append(msg)
            if not msgs:
                return
            enqueued[0] += len(msgs)
            if len(msgs) == 1:
                self._inbox.put((run_handler, msgs[0]))
            else:
                self._inbox.put((run_many, msgs))

        if declare:
            self.bus.subscribe(key, on_sample)
        return on_sample

    def subscribe_stream(self, cls: type[M], handler: Callable[[M], None], key: str, start_seq: int = 0,
                         gate: Callable[[M], str | None] | None = None,
                         on_lost: Callable[[int, int], None] | None = None, *,
                         declare: bool = True, many: Callable[[list[M]], None] | None = None) -> OrderedStream:
        """Every ``cls`` message of the numbered stream ``key`` exactly once, in ``seq`` order, from ``start_seq``.

        Gaps are filled from the publisher's replay ring; what it no longer
        holds is counted lost (``stream.lost``). ``gate(msg)`` may refuse a
        message before it takes its place in the stream (``gate(msg, replayed)``,
        ``replayed``: the copy came from the publisher's ring): it returns the
        reason (counted and logged as a rejection) or None; the publisher is
        then asked for its own copy of that seq, and if that is refused too
        the seq is lost. ``on_lost(first, n)`` is told of every seq lost.
        ``many(messages)``, if given, takes the place of ``handler`` for the
        messages that became deliverable together (a batch, a replay): still
        each once and in order, for a node that computes them in one go.
        With ``declare`` False the caller feeds ``stream.on_sample`` the samples
        of ``key`` from a subscriber of its own (:meth:`subscribe`).
        """
        if not cls.replayable:
            raise TypeError(f"{cls.schema_name} is not a numbered stream")
        stream_part, rkey = self._replay_key(key)

        def fetch(from_seq: int, to_seq: int, delay: float = 0.0) -> None:
            threading.Thread(target=self._fetch, args=(cls, stream, rkey, stream_part, from_seq, to_seq, delay),
                             name=f"replay {stream_part}", daemon=True).start()

        unlogged = [0, -1e9]  # lost since the last line, when that line was

        def lost(first: int, n: int) -> None:
            unlogged[0] += n
            now = time.monotonic()
            if now - unlogged[1] >= REJECT_LOG_PERIOD_S:
                self.log.warning("%s: %d scan(s) lost up to scan %d (%d in all): refused, or no longer held by "
                                 "their publisher", key, unlogged[0], first + n - 1, stream.lost)
                unlogged[:] = [0, now]
            if on_lost is not None:
                on_lost(first, n)

        def passes(msg: M, replayed: bool) -> bool:
            reason = gate(msg, replayed) if gate is not None else None
            if reason is not None:
                self.reject(key, ValueError(f"seq {msg.seq}: {reason}"), reason=reason.split(":")[0])
                stream.refused(msg.seq, replayed)
                return False
            return True

        def offer(msg: M, replayed: bool = False) -> None:
            if passes(msg, replayed):
                stream.offer(msg, replayed)

        def offer_many(msgs: list[M], replayed: bool = False) -> None:
            stream.offer_many([m for m in msgs if passes(m, replayed)], replayed)

        tracer = self.tracer
        if tracer is not None:  # the handler's own time, seq by seq, in order (framework/trace.py)
            inner, inner_many = handler, many

            def handler(msg: M) -> None:
                if not tracer.wants(msg.seq):
                    return inner(msg)
                start = time.time()
                inner(msg)
                tracer.on_handled(stream_part, msg.seq, start, time.time())

            if inner_many is not None:
                def many(msgs: list[M]) -> None:
                    start = time.time()
                    inner_many(msgs)
                    end = time.time()
                    for msg in msgs:
                        if tracer.wants(msg.seq):
                            tracer.on_handled(stream_part, msg.seq, start, end)

        stream = OrderedStream(key, start_seq, handler, fetch, lost, deliver_many=many)
        stream.offer_gated_many = offer_many  # the replay fetch offers through the same gate
        self.streams.append(stream)
        stream.on_sample = self.subscribe(cls, offer, key, traced=stream_part, declare=declare, many=offer_many)
        stream.start()
        return stream

    def _fetch(self, cls: type[M], stream: OrderedStream, rkey: str, stream_part: str, from_seq: int,
               to_seq: int, delay: float = 0.0) -> None:
        """One replay query (a bus-side thread); its messages, then its end, go to the node thread."""
        if delay and self.stop_event.wait(delay):
            return
        req = ReplayRequest(stream=stream_part, from_seq=from_seq, to_seq=to_seq)
        payload, _ = codec.encode(req)
        got = []
        try:
            replies = self.bus.query(rkey, payload, timeout=5.0, every_reply=True)
        except Exception as exc:  # a closing bus: nothing came back
            self.log.debug("replay query on %s failed: %s", rkey, exc)
            replies = []
        for r in replies:
            if r.encoding == "error":
                self.log.warning("replay query on %s refused: %s", rkey, r.payload[:200])
                continue
            try:
                msg = codec.decode_as(codec.parse_encoding(r.encoding), r.payload)
                if type(msg) is not cls or msg.key(self.session) != stream.key:
                    raise DecodeError(f"a replay of {stream.key} answered with {type(msg).__name__} on {msg.key(self.session)}")
            except DecodeError as exc:
                self.reject(rkey, exc)
                continue
            got.append(msg)
        got.sort(key=lambda m: m.seq)
        if got:
            self._inbox.put((lambda ms: stream.offer_gated_many(ms, True), got))
        first, last = (got[0].seq, got[-1].seq) if got else (-1, -1)
        self._inbox.put((lambda _: stream.fetched(from_seq, to_seq, len(got), first, last), None))

    def resume_point(self, robot: str, wait_s: float = 2.5, rewind: int = CHECKPOINT_LEAD) -> int:
        """Where a consumer of the robot's scans starts: 0 in a fresh run; after a restart, one past the
        slowest Progress the other nodes report (their heartbeats come once a second), moved back by
        ``rewind`` scans.

        The slowest progress is the first scan some downstream node may still
        need. The rewind (default CHECKPOINT_LEAD) is for the grid: it may
        later restart from a checkpoint up to that many scans behind its
        progress, and must then find those patches in this node's new replay
        ring, so they are computed again (the grid drops them as duplicates
        now). The simulator, which rebuilds its ring by re-simulating, passes 0.
        """
        if not self.restart:
            return 0
        heard: dict[str, int] = {}
        lock = threading.Lock()

        def on_progress(sample: Received) -> None:
            try:
                msg = codec.decode_as(Progress, sample.payload)
            except DecodeError:
                return
            if msg.node != self.name:
                with lock:
                    heard[msg.node] = max(heard.get(msg.node, -1), msg.seq)

        sub = self.bus.subscribe(Progress.key_pattern(self.session, robot=robot), on_progress)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not self.stop_event.is_set():
            time.sleep(0.05)
        try:
            sub.undeclare()
        except Exception:
            pass
        with lock:
            heard = dict(heard)
        slowest = min(heard.values()) if heard else -1
        start = max(0, slowest + 1 - rewind)
        self.log.info("restarted: resuming at scan %d (slowest progress heard %d, rewound by up to %d; heard: %s)",
                      start, slowest, rewind, ", ".join(f"{k} {v}" for k, v in sorted(heard.items())) or "none")
        return start

    @contextlib.contextmanager
    def no_hang_check(self) -> Iterator[None]:
        """A handler that is slow on purpose (loading and checking a model) is not a hang."""
        self._exempt += 1
        try:
            yield
        finally:
            self._exempt -= 1
            self.last_dispatch = time.monotonic()

    def hang_state(self) -> tuple[int, float, bool]:
        """(messages waiting, when the node thread last dispatched, exempt now) for the watchdog."""
        return self._inbox.qsize(), self.last_dispatch, self._exempt > 0

    def reject(self, key: str, exc: Exception, reason: str = "decode") -> None:
        """Count (by reason), log (rate-limited) and drop one bad payload."""
        rejected = self.counters.add_rejected(reason)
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

    def _handle(self, handler: Callable[[Any], None], msg: Any) -> None:
        """Run one handler; a failure is counted, logged and costs that message only."""
        try:
            handler(msg)
        except Exception:
            self.counters.add_rejected("handler")
            self.log.exception("handler failed on %s seq=%s; message dropped", type(msg).__name__, getattr(msg, "seq", "-"))

    def poll(self, timeout: float = 0.0) -> int:
        """Run the handlers of queued messages in this thread; wait up to ``timeout`` for the first.

        Handles at most what was queued when it started (plus the first it
        waited for), so a stream that outpaces its handler cannot keep it
        from returning, and the caller can see its stop flag.
        """
        self.last_dispatch = time.monotonic()
        for stream in self.streams:
            stream.poke(self.last_dispatch)
        if self._inbox.empty():  # caught up: what it held back goes before it waits
            self._caught_up()
        try:
            first = self._inbox.get(timeout=timeout) if timeout > 0 else self._inbox.get_nowait()
        except queue.Empty:
            self.last_dispatch = time.monotonic()
            self._caught_up()
            return 0
        budget = self._inbox.qsize()
        item, n = first, 0
        while True:
            self._handle(*item)
            self.last_dispatch = time.monotonic()
            n += 1
            if n > budget or self.stop_event.is_set():
                if self._inbox.empty():
                    self._caught_up()
                return n
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                self._caught_up()  # what it held back goes now
                return n

    def spin(self, period: float = 0.1, tick: Callable[[], None] | None = None) -> None:
        """Dispatch until stopped; call ``tick`` about every ``period`` seconds."""
        next_tick = time.monotonic() + period
        while not self.stop_event.is_set():
            self.poll(timeout=min(period, max(0.0, next_tick - time.monotonic())) or 0.001)
            if time.monotonic() >= next_tick:  # without a tick too: else it would wait 1 ms at a time
                if tick is not None:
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
