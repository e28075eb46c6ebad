"""Replay: a numbered stream survives the restart of its consumer, or of its publisher.

Scans and ISM patches are numbered streams (``Message.replayable``): one
publisher per key, ``seq`` rising by one. Two halves, both defined by the
protocol itself (docs/protocol.md, "Replay") rather than by one transport, so
that a second transport carries them over unchanged:

* **publisher**: every replayable message a node publishes is also kept in a
  :class:`ReplayRing` of the last :data:`REPLAY_DEPTH` messages of its key,
  and the node answers ``ReplayRequest`` queries on
  ``irmap/<session>/@replay/<stream key>`` with the messages it holds in the
  range asked, oldest first, each as its original payload and encoding;
* **consumer**: :class:`OrderedStream` hands a node's handler every message
  of one stream exactly once and in ``seq`` order. Duplicates (a restarted
  publisher resends, a replay overlaps the live stream) are dropped and
  counted; a gap (a message ahead of the next expected one) is filled by a
  replay query; what the publisher no longer holds is counted lost and
  skipped. A stream starts at a given seq: 0 in a fresh run, the checkpoint
  of a restarted grid, or the progress of the slowest consumer for a
  restarted learner (:meth:`framework.node.NodeContext.resume_point`).

Why the depth suffices: the simulator never runs more than its ``window``
(at most :data:`MAX_WINDOW`) scans ahead of its slowest consumer, and the grid
never reports progress more than :data:`CHECKPOINT_LEAD` scans past its last
checkpoint; so whatever a restarted consumer needs is within the last
``REPLAY_DEPTH`` messages of every publisher.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

#: messages kept per replayable key by its publisher (scans ~0.2 kB, patches up to ~10 kB: at most ~10 MB a stream)
REPLAY_DEPTH = 1024
#: the most scans the simulator may publish ahead of its slowest consumer (its ``window`` is bounded by it)
MAX_WINDOW = 256
#: the grid reports progress at most this far past its last checkpoint, so that a restarted grid
#: finds every patch since that checkpoint still held by the learners: REPLAY_DEPTH - MAX_WINDOW - margin
CHECKPOINT_LEAD = REPLAY_DEPTH - MAX_WINDOW - 64
#: tries of a gap replay that gets no answer at all before the gap is counted lost (the publisher may be restarting)
GAP_TRIES = 3
#: a stream holds at most this many messages ahead of a gap; beyond, the gap is given up as lost
MAX_PENDING = REPLAY_DEPTH
#: seconds before a gap query that got no answer (or a cut one) is asked again
RETRY_DELAY_S = 0.5
#: refused seqs whose publisher's copy is asked for, at most, at a time
MAX_VERIFY = MAX_WINDOW
#: a stream silent for this long asks its publisher for anything after the last seq it has (s): a
#: message published while the subscription was still travelling to the router is otherwise noticed
#: only when a later one arrives, and the last one of a run never is
IDLE_FETCH_S = 1.0


#: the place of a seq whose publisher's own copy was refused: counted lost when the stream reaches it
TOMBSTONE = object()


class ReplayRing:
    """The last ``depth`` messages published on each key, as (seq, payload, encoding); thread-safe."""

    def __init__(self, depth: int = REPLAY_DEPTH):
        self.depth = depth
        self._lock = threading.Lock()
        self._rings: dict[str, collections.deque] = {}

    def add(self, key: str, seq: int, payload: bytes, encoding: str) -> None:
        with self._lock:
            ring = self._rings.get(key)
            if ring is None:
                ring = self._rings[key] = collections.deque(maxlen=self.depth)
            if ring and seq <= ring[-1][0]:
                # a restarted publisher goes over old ground again: keep the ring in seq order
                while ring and ring[-1][0] >= seq:
                    ring.pop()
            ring.append((seq, payload, encoding))

    def get(self, key: str, from_seq: int, to_seq: int = -1) -> list[tuple[int, bytes, str]]:
        """What the ring holds of ``key`` in ``[from_seq, to_seq]`` (``to_seq`` -1: no end), oldest first."""
        with self._lock:
            ring = list(self._rings.get(key, ()))
        return [e for e in ring if e[0] >= from_seq and (to_seq < 0 or e[0] <= to_seq)]

    def keys(self) -> list[str]:
        with self._lock:
            return list(self._rings)


class OrderedStream:
    """One numbered stream delivered exactly once, in order. Runs in the node thread only.

    ``fetch(from_seq, to_seq, delay=0)`` starts a replay query in the
    background (after ``delay`` s); its results come back through
    :meth:`offer` and then :meth:`fetched`, both called in the node thread
    like every handler.
    """

    def __init__(self, key: str, start_seq: int, deliver: Callable[[object], None],
                 fetch: Callable[[int, int], None], on_lost: Callable[[int, int], None] | None = None,
                 deliver_many: Callable[[list], None] | None = None):
        self.key = key
        self.next_seq = start_seq
        self._deliver = deliver
        #: takes the place of ``deliver`` for the messages that become deliverable together
        self._deliver_many = deliver_many
        self._fetch = fetch
        self._on_lost = on_lost
        self.pending: dict[int, object] = {}
        self.fetching = False
        self._empty_tries = 0
        self.delivered = 0
        self.duplicates = 0
        self.lost = 0
        self.replayed = 0
        self.last_activity = time.monotonic()
        #: seqs refused live, whose publisher's copy is still to be asked for
        self._verify: set[int] = set()

    def start(self) -> None:
        """Ask for everything from the start seq on: a restarted consumer catches up without waiting for a gap."""
        self.fetching = True
        self._fetch(self.next_seq, -1)

    def poke(self, now: float) -> None:
        """Called now and then by the node thread: a silent stream asks for what may have slipped by."""
        if not self.fetching and now - self.last_activity > IDLE_FETCH_S:
            self.last_activity = now
            self.fetching = True
            self._fetch(self.next_seq, -1)

    def offer(self, msg, replayed: bool = False) -> None:
        self.offer_many([msg], replayed)

    def offer_many(self, msgs: list, replayed: bool = False) -> None:
        """Several messages (a batch, a replay); those that become deliverable are delivered together."""
        self.last_activity = time.monotonic()
        for msg in msgs:
            seq = msg.seq
            if seq < self.next_seq or seq in self.pending:
                self.duplicates += 1
                continue
            if replayed:
                self.replayed += 1
            self.pending[seq] = msg
        self._drain()
        if self.pending and not self.fetching:
            self.fetching = True
            self._fetch(self.next_seq, min(self.pending) - 1)
        if len(self.pending) > MAX_PENDING:
            self._skip_to(min(self.pending))

    def refused(self, seq: int, replayed: bool) -> None:
        """A message the node's gate refused. Live, it may be an impostor's: the publisher is asked for
        its own copy of that seq. Replayed, it is the publisher's own copy: the seq is counted lost
        (a tombstone takes its place), so the stream goes on instead of waiting for ever."""
        if seq < self.next_seq or seq in self.pending:
            return
        if replayed:
            self.pending[seq] = TOMBSTONE
            self._drain()
            if self.pending and not self.fetching:
                self.fetching = True
                self._fetch(self.next_seq, min(self.pending) - 1)
            return
        if len(self._verify) < MAX_VERIFY:
            self._verify.add(seq)
        self._next_verify()

    def _next_verify(self) -> None:
        self._verify = {s for s in self._verify if s >= self.next_seq and s not in self.pending}
        if self._verify and not self.fetching:
            seq = min(self._verify)
            self._verify.discard(seq)
            self.fetching = True
            self._fetch(seq, seq)

    def fetched(self, from_seq: int, to_seq: int, n_replies: int, first_got: int = -1, last_got: int = -1) -> None:
        """A replay query is over (its replies, seqs ``first_got..last_got``, were offered before this)."""
        self.fetching = False
        if n_replies:
            self._empty_tries = 0
        if self.pending:
            gap_end = min(self.pending) - 1
            if gap_end >= self.next_seq and not (from_seq <= self.next_seq and (to_seq < 0 or to_seq >= gap_end)):
                # this query did not ask for the whole gap (it verified one seq): ask for the gap itself
                self.fetching = True
                self._fetch(self.next_seq, gap_end)
                return
            # the publisher's ring is contiguous up to its latest: replies that stop short of the gap's
            # end were cut (a timeout), and nothing at all may be a publisher coming back; ask again
            cut = n_replies and last_got < gap_end
            if (n_replies == 0 or cut) and self._empty_tries + 1 < GAP_TRIES:
                self._empty_tries += 1
                self.fetching = True
                self._fetch(self.next_seq, gap_end, RETRY_DELAY_S)
                return
            # the publisher answered with what it holds: anything still missing before the first
            # message waiting is gone (evicted from its ring, or never published)
            self._empty_tries = 0
            self._skip_to(min(self.pending))
        self._next_verify()

    def _skip_to(self, seq: int) -> None:
        if seq > self.next_seq:
            n = seq - self.next_seq
            self.lost += n
            if self._on_lost is not None:
                self._on_lost(self.next_seq, n)
            self.next_seq = seq
        self._drain()

    def _drain(self) -> None:
        """Deliver every message now in order; a handler's failure is raised once all of them were offered
        (and every seq lost on the way counted), so that one failure never costs the messages after it."""
        ready: list = []
        failed = None
        while self.next_seq in self.pending:
            msg = self.pending.pop(self.next_seq)
            self.next_seq += 1
            if msg is TOMBSTONE:
                failed = self._hand_over(ready) or failed  # what came before it, first
                ready = []
                self.lost += 1
                if self._on_lost is not None:
                    self._on_lost(self.next_seq - 1, 1)
                continue
            self.delivered += 1
            ready.append(msg)
        failed = self._hand_over(ready) or failed
        if failed is not None:
            raise failed

    def _hand_over(self, ready: list) -> Exception | None:
        """``ready`` to the handler of many, or one by one; the first failure is returned, not raised.

        If the handler of many fails, they go again one by one to the handler of one: only the message
        that fails is lost (one that was handled before the failure is handled again: its answer is a
        duplicate, which every consumer drops)."""
        if not ready:
            return None
        if self._deliver_many is not None and len(ready) > 1:
            try:
                self._deliver_many(ready)
                return None
            except Exception:
                pass
        failed = None
        for msg in ready:
            try:
                self._deliver(msg)
            except Exception as exc:
                failed = failed or exc
        return failed
