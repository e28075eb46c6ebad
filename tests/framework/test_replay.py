"""Replay: the ring and the ordered stream alone, then both halves over a real Zenoh router."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from irmap.framework import codec
from irmap.framework.bus import Bus
from irmap.framework.messages import ReplayRequest, Scan
from irmap.framework.node import NodeContext
from irmap.framework.replay import GAP_TRIES, REPLAY_DEPTH, OrderedStream, ReplayRing


def scan(seq: int) -> Scan:
    return Scan(robot="k3", seq=seq, t=seq * 0.016, ir=np.full(9, seq, np.float32),
                pose_true=np.zeros(3), pose_odom=np.zeros(3))


# -- the ring ------------------------------------------------------------------
def test_the_ring_keeps_the_last_depth_messages_in_order_and_answers_ranges():
    ring = ReplayRing(depth=10)
    for seq in range(25):
        ring.add("k", seq, bytes([seq]), "e")
    assert [s for s, _, _ in ring.get("k", 0)] == list(range(15, 25))
    assert [s for s, _, _ in ring.get("k", 17, 19)] == [17, 18, 19]
    assert ring.get("other", 0) == []
    # a restarted publisher goes over old ground: the ring stays in order, the new copy wins
    ring.add("k", 20, b"new", "e")
    assert [s for s, _, _ in ring.get("k", 0)] == list(range(15, 21))
    assert ring.get("k", 20)[0][1] == b"new"


# -- the ordered stream, its replies fed by hand ------------------------------------
class Harness:
    def __init__(self, start=0):
        self.delivered, self.fetches, self.lost = [], [], []
        self.s = OrderedStream("k", start, lambda m: self.delivered.append(m.seq),
                               lambda a, b, delay=0.0: self.fetches.append((a, b)), lambda first, n: self.lost.append((first, n)))


def test_in_order_messages_pass_and_duplicates_are_dropped_and_counted():
    h = Harness()
    for seq in (0, 1, 2, 1, 0, 3):
        h.s.offer(scan(seq))
    assert h.delivered == [0, 1, 2, 3]
    assert h.s.duplicates == 2 and h.s.lost == 0 and h.fetches == []


def test_a_gap_is_fetched_and_filled_in_order():
    h = Harness()
    h.s.offer(scan(0))
    h.s.offer(scan(4))
    h.s.offer(scan(5))
    assert h.delivered == [0] and h.fetches == [(1, 3)]  # one fetch for the gap, not one per message
    for seq in (1, 2, 3):
        h.s.offer(scan(seq), replayed=True)
    h.s.fetched(1, 3, 3)
    assert h.delivered == [0, 1, 2, 3, 4, 5] and h.s.lost == 0 and h.s.replayed == 3


def test_a_gap_nobody_answers_is_tried_again_then_counted_lost():
    h = Harness(start=10)
    h.s.offer(scan(20))
    h.s.fetched(10, 19, 0)  # nobody answered: tried again, the publisher may be restarting
    assert h.fetches == [(10, 19), (10, 19)] and h.s.lost == 0 and h.delivered == []
    for _ in range(GAP_TRIES - 1):
        h.s.fetched(10, 19, 0)
    assert h.s.lost == 10 and h.lost == [(10, 10)] and h.delivered == [20]


def test_a_partial_replay_skips_only_the_missing_part():
    h = Harness(start=10)
    h.s.offer(scan(20))
    for seq in (15, 16, 17, 18, 19):
        h.s.offer(scan(seq), replayed=True)
    h.s.fetched(10, 19, 5, 15, 19)
    assert h.s.lost == 5 and h.lost == [(10, 5)]
    assert h.delivered == [15, 16, 17, 18, 19, 20]


# -- both halves over Zenoh -------------------------------------------------------
def context(endpoints, name, tmp_path) -> NodeContext:
    bus = Bus.client(endpoints)
    return NodeContext(session="s", name=name, kind="k", bus=bus, out_dir=tmp_path, log=logging.getLogger(name))


def replayable(endpoints, stream: str = "k3/scan", timeout: float = 10.0) -> None:
    """Wait until the publisher's replay queryable has reached the router (declarations travel asynchronously)."""
    req, _ = codec.encode(ReplayRequest(stream=stream, from_seq=0, to_seq=-1))
    with Bus.client(endpoints) as probe:
        deadline = time.monotonic() + timeout
        while not probe.query(f"irmap/s/@replay/{stream}", req, timeout=1.0, every_reply=True):
            assert time.monotonic() < deadline, "the replay queryable never appeared"
            time.sleep(0.05)


def pump(ctx: NodeContext, until, timeout=10.0) -> None:
    deadline = time.monotonic() + timeout
    while not until() and time.monotonic() < deadline:
        ctx.poll(timeout=0.05)
    assert until(), "timed out"


def test_a_late_consumer_gets_every_earlier_message_from_the_publishers_ring(router, tmp_path):
    pub, sub = context(router, "pub", tmp_path), context(router, "sub", tmp_path)
    try:
        for seq in range(50):
            pub.publish(scan(seq))
        replayable(router)
        got = []
        stream = sub.subscribe_stream(Scan, lambda m: got.append(m.seq), Scan.key_pattern("s", robot="k3"), start_seq=0)
        pump(sub, lambda: not stream.fetching and len(got) == 50)
        for seq in range(50, 60):  # then the live stream, no gap and no duplicate
            pub.publish(scan(seq))
        pump(sub, lambda: len(got) == 60)
        assert got == list(range(60))
        assert stream.replayed == 50 and stream.duplicates == 0 and stream.lost == 0
    finally:
        pub.bus.close()
        sub.bus.close()


def test_a_consumer_that_starts_beyond_the_ring_counts_exactly_what_is_gone(router, tmp_path):
    pub, sub = context(router, "pub", tmp_path), context(router, "sub", tmp_path)
    try:
        n = REPLAY_DEPTH + 100
        for seq in range(n):
            pub.publish(scan(seq))
        replayable(router)
        got = []
        stream = sub.subscribe_stream(Scan, lambda m: got.append(m.seq), Scan.key_pattern("s", robot="k3"), start_seq=0)
        pump(sub, lambda: not stream.fetching and got)
        pub.publish(scan(n))  # a live one shows the hole at the front: 0..99 are no longer held
        pump(sub, lambda: len(got) == REPLAY_DEPTH + 1 and not stream.fetching, timeout=30)
        assert got == list(range(100, n + 1))
        assert stream.lost == 100 and stream.replayed == REPLAY_DEPTH
    finally:
        pub.bus.close()
        sub.bus.close()


def test_a_replay_query_from_a_raw_client_gets_the_range_in_order(router, tmp_path):
    pub = context(router, "pub", tmp_path)
    raw = Bus.client(router)
    try:
        for seq in range(30):
            pub.publish(scan(seq))
        replayable(router)
        req, _ = codec.encode(ReplayRequest(stream="k3/scan", from_seq=5, to_seq=9))
        replies = raw.query("irmap/s/@replay/k3/scan", req, every_reply=True)
        assert [codec.decode(r.payload, r.encoding).seq for r in replies] == [5, 6, 7, 8, 9]
        bad = raw.query("irmap/s/@replay/k3/scan", b"\x01garbage", every_reply=True)
        assert len(bad) == 1 and bad[0].encoding == "error"
    finally:
        pub.bus.close()
        raw.close()


@pytest.mark.parametrize("restart", ["0", "1"])
def test_resume_point_is_zero_fresh_and_the_slowest_progress_after_a_restart(router, tmp_path, monkeypatch, restart):
    from irmap.framework.messages import Progress

    others = context(router, "others", tmp_path)
    monkeypatch.setenv("IRMAP_RESTART", restart)
    me = context(router, "nn", tmp_path)
    try:
        for node, seq in (("grid", 41), ("classic", 57), ("nn", 99)):  # nn: my own, before I died
            others.publish(Progress(robot="k3", node=node, seq=seq))

        import threading

        def heartbeat():
            for _ in range(30):
                others.republish_progress()
                time.sleep(0.1)

        t = threading.Thread(target=heartbeat)
        t.start()
        assert me.resume_point("k3", wait_s=1.0, rewind=0) == (42 if restart == "1" else 0)
        # by default it goes back CHECKPOINT_LEAD scans more: here past the start of the run
        assert me.resume_point("k3", wait_s=1.0) == 0
        t.join()
    finally:
        others.bus.close()
        me.bus.close()


def test_a_silent_stream_asks_for_what_may_have_slipped_by_once_a_second():
    from irmap.framework.replay import IDLE_FETCH_S

    h = Harness(start=7)
    t0 = h.s.last_activity
    h.s.poke(t0 + IDLE_FETCH_S / 2)
    assert h.fetches == []  # not silent long enough
    h.s.poke(t0 + IDLE_FETCH_S + 0.01)
    h.s.poke(t0 + 3 * IDLE_FETCH_S)  # one query at a time
    assert h.fetches == [(7, -1)]
    h.s.offer(scan(7), replayed=True)  # the scan a subscription still travelling missed
    h.s.fetched(7, -1, 1)
    assert h.delivered == [7] and h.s.lost == 0


def test_a_refused_live_copy_asks_for_the_publishers_and_a_refused_replay_is_lost():
    h = Harness(start=5)
    h.s.refused(5, replayed=False)  # an impostor's bad copy of 5: the publisher is asked for its own
    assert h.fetches == [(5, 5)] and h.delivered == [] and h.s.lost == 0
    h.s.offer(scan(5), replayed=True)  # the publisher's copy is good: it takes the place
    h.s.fetched(5, 5, 1)
    assert h.delivered == [5] and h.s.lost == 0
    h.s.refused(6, replayed=False)
    h.s.offer(scan(7))  # a later one arrives while 6 is being verified
    h.s.refused(6, replayed=True)  # the publisher's own copy is refused too: 6 is lost, the stream goes on
    h.s.fetched(6, 6, 1)
    assert h.delivered == [5, 7] and h.s.lost == 1 and h.lost == [(6, 1)]
    h.s.refused(3, replayed=False)  # older than the stream: nothing to ask
    assert h.fetches == [(5, 5), (6, 6)]


def test_replies_cut_short_of_the_gap_are_asked_again_not_counted_lost():
    h = Harness(start=0)
    h.s.offer(scan(10))
    for seq in (0, 1, 2):  # a reply set cut by the query's timeout: the ring holds 3..9 too
        h.s.offer(scan(seq), replayed=True)
    h.s.fetched(0, 9, 3, 0, 2)
    assert h.fetches == [(0, 9), (3, 9)] and h.s.lost == 0
    for seq in range(3, 10):
        h.s.offer(scan(seq), replayed=True)
    h.s.fetched(3, 9, 7, 3, 9)
    assert h.delivered == list(range(11)) and h.s.lost == 0


def test_a_handler_of_many_that_fails_costs_only_the_message_it_fails_on():
    """The group goes again one by one: the failing seq is the one lost to the handler, the others are handled
    (those handled before the failure twice: their answers are duplicates, which consumers drop), and a seq lost
    after it is still counted."""
    groups, singles, lost = [], [], []

    def many(msgs):
        groups.append([m.seq for m in msgs])
        raise RuntimeError("the batch's inference failed")

    def one(msg):
        if msg.seq == 2:
            raise ValueError("scan 2 is bad")
        singles.append(msg.seq)

    s = OrderedStream("k", 0, one, lambda a, b, delay=0.0: None, lambda first, n: lost.append((first, n)),
                      deliver_many=many)
    s.refused(4, replayed=True)  # a tombstone at 4: after the group 0..3, before 5
    with pytest.raises(ValueError, match="scan 2 is bad"):
        s.offer_many([scan(q) for q in (0, 1, 2, 3, 5)])
    assert groups == [[0, 1, 2, 3]] and singles == [0, 1, 3, 5]
    assert s.next_seq == 6 and s.lost == 1 and lost == [(4, 1)] and s.pending == {}
