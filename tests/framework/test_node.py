"""NodeContext, the code around the bus: dispatch, drops, refusals (a stand-in bus records the callbacks)."""

from __future__ import annotations

import logging
import threading

import numpy as np
from fakebus import FakeBus, deliver

from irmap.framework import codec
from irmap.framework.bus import Received
from irmap.framework.messages import Progress, ReplayRequest, Scan
from irmap.framework.node import NodeContext


def ctx_with(bus, tmp_path) -> NodeContext:
    return NodeContext(session="s", name="n", kind="k", bus=bus, out_dir=tmp_path, log=logging.getLogger("test"))


def test_valid_messages_are_dispatched_in_order_in_the_calling_thread(tmp_path):
    bus, seen = FakeBus(), []
    ctx = ctx_with(bus, tmp_path)
    ctx.subscribe(Progress, lambda m: seen.append((m.seq, threading.current_thread().name)))
    for i in range(5):
        deliver(bus, Progress(robot="k3", node="x", seq=i))
    assert seen == []  # queued, not run on the bus thread
    assert ctx.poll() == 5
    assert seen == [(i, threading.current_thread().name) for i in range(5)]
    assert ctx.counters.received == 5 and ctx.counters.rejected == 0


def test_garbage_wrong_type_and_lying_keys_are_rejected(tmp_path):
    bus, seen = FakeBus(), []
    ctx = ctx_with(bus, tmp_path)
    ctx.subscribe(Progress, seen.append)
    good = Progress(robot="k3", node="x", seq=1)
    payload, encoding = codec.encode(good)
    cb = bus.subs[0][1]
    cb(Received(good.key("s"), b"\x00garbage", encoding))
    scan = Scan(robot="k3", seq=0, t=0.0, ir=np.zeros(9), pose_true=np.zeros(3), pose_odom=np.zeros(3))
    cb(Received(good.key("s"), *codec.encode(scan)))  # a Scan where a Progress belongs
    cb(Received("irmap/s/k3/progress/other", payload, encoding))  # fields say node x
    cb(Received(good.key("s"), payload, encoding))
    ctx.poll()
    assert [m.seq for m in seen] == [1]
    assert ctx.counters.rejected == 3 and ctx.counters.received == 1


def test_max_pending_drops_and_counts_instead_of_queueing(tmp_path):
    bus, seen = FakeBus(), []
    ctx = ctx_with(bus, tmp_path)
    ctx.subscribe(Progress, seen.append, max_pending=3)
    for i in range(10):
        deliver(bus, Progress(robot="k3", node="x", seq=i))
    ctx.poll()
    assert [m.seq for m in seen] == [0, 1, 2] and ctx.counters.dropped == 7
    deliver(bus, Progress(robot="k3", node="x", seq=10))  # room again once dispatched
    ctx.poll()
    assert seen[-1].seq == 10


def test_a_handler_that_raises_is_counted_and_the_rest_still_run(tmp_path):
    bus, seen = FakeBus(), []
    ctx = ctx_with(bus, tmp_path)

    def handler(m):
        if m.seq == 1:
            raise RuntimeError("boom")
        seen.append(m.seq)

    ctx.subscribe(Progress, handler)
    for i in range(3):
        deliver(bus, Progress(robot="k3", node="x", seq=i))
    ctx.poll()
    assert seen == [0, 2] and ctx.counters.rejected == 1


def test_poll_returns_even_when_messages_keep_arriving(tmp_path):
    """A stream that outpaces its handler must not keep poll (and so spin) from returning."""
    bus = FakeBus()
    ctx = ctx_with(bus, tmp_path)
    msg = Progress(robot="k3", node="x", seq=0)

    def handler(m):  # every message handled brings two more
        deliver(bus, msg)
        deliver(bus, msg)

    ctx.subscribe(Progress, handler)
    deliver(bus, msg)
    assert ctx.poll() == 1  # only what was queued when it started
    assert ctx.poll() == 2


def test_liveliness_changes_run_in_the_node_thread(tmp_path):
    bus, seen = FakeBus(), []
    ctx = ctx_with(bus, tmp_path)
    ctx.watch("irmap/s/@node/*", lambda key, alive: seen.append((key, alive)))
    [(pattern, cb)] = bus.watches
    cb("irmap/s/@node/grid", True)
    assert seen == []
    ctx.poll()
    assert seen == [("irmap/s/@node/grid", True)]


def _scan(seq: int) -> Scan:
    return Scan(robot="k3", seq=seq, t=seq * 0.016, ir=np.full(9, float(seq), np.float32), pose_true=np.zeros(3),
                pose_odom=np.zeros(3))


def test_batched_publishes_go_out_as_one_sample_before_the_next_other_message(tmp_path):
    """publish(batch=True) holds a stream's messages; a Progress sends them first, as one irmap.Batch whose
    items are the messages as they would travel alone."""
    bus = FakeBus()
    ctx = ctx_with(bus, tmp_path)
    for seq in range(3):
        ctx.publish(_scan(seq), batch=True)
    assert bus.published == []
    ctx.publish(Progress(robot="k3", node="n", seq=2))
    (key, payload, encoding), (pkey, _, _) = bus.published
    assert key == "irmap/s/k3/scan" and encoding == codec.BATCH_ENCODING and pkey == "irmap/s/k3/progress/n"
    assert [m.seq for m in codec.decode_all(payload, encoding)] == [0, 1, 2]
    cls, items = codec.decode_batch(payload)
    assert cls is Scan and items[1] == codec.encode(_scan(1))[0]
    assert ctx.counters.published == 4
    assert [seq for seq, _, _ in ctx.replay.get(key, 0)] == [0, 1, 2]  # each kept for replay on its own


def test_a_batch_is_cut_at_batch_max_and_a_lone_message_travels_as_itself(tmp_path):
    bus = FakeBus()
    ctx = ctx_with(bus, tmp_path)
    ctx.batch_max = 2
    for seq in range(3):
        ctx.publish(_scan(seq), batch=True)
    ctx.flush_batches()
    encodings = [e for _, _, e in bus.published]
    assert encodings == [codec.BATCH_ENCODING, codec.encoding_of(Scan)]
    assert [m.seq for _, p, e in bus.published for m in codec.decode_all(p, e)] == [0, 1, 2]


def test_a_replay_answers_only_what_was_sent_never_a_message_still_held_in_a_batch(tmp_path):
    """A held message is in the ring already; served from it and then sent live, it would reach the asker
    twice (a grid's idle fetch during a restarted learner's catch-up counted 16 duplicates)."""
    bus = FakeBus()
    ctx = ctx_with(bus, tmp_path)
    req = codec.encode(ReplayRequest(stream="k3/scan", from_seq=0))[0]
    rkey = ReplayRequest.key_pattern("s", stream="k3/scan")

    def replayed() -> list[int]:
        return [m.seq for r in bus.query(rkey, req) for m in codec.decode_all(r.payload, r.encoding)]

    ctx.publish(_scan(0))
    for seq in (1, 2):
        ctx.publish(_scan(seq), batch=True)
    assert replayed() == [0]
    ctx.flush_batches()
    assert replayed() == [0, 1, 2]
    ctx.publish(_scan(3), batch=True)
    assert replayed() == [0, 1, 2]


def test_a_reactive_node_sends_what_it_held_once_its_inbox_is_empty(tmp_path):
    bus = FakeBus()
    ctx = ctx_with(bus, tmp_path)
    ctx.publish(_scan(0), batch=True)
    ctx.poll()
    assert len(bus.published) == 1
    ctx.batch_until_flush = True  # a source (the simulator) decides itself
    ctx.publish(_scan(1), batch=True)
    ctx.poll()
    assert len(bus.published) == 1
    ctx.flush_batches()
    assert len(bus.published) == 2


def test_a_batch_is_received_item_by_item_and_a_bad_item_costs_only_itself(tmp_path):
    bus, seen, groups = FakeBus(), [], []
    ctx = ctx_with(bus, tmp_path)
    ctx.subscribe(Scan, seen.append)
    ctx.subscribe(Scan, lambda m: None, many=groups.append)
    cb_one, cb_many = bus.subs[0][1], bus.subs[1][1]
    items = [codec.encode(_scan(s))[0] for s in range(4)]
    items[1] = b"\x00garbage"
    other = Scan(robot="k4", seq=2, t=0.0, ir=np.zeros(9), pose_true=np.zeros(3), pose_odom=np.zeros(3))
    items[2] = codec.encode(other)[0]  # a k4 scan in a batch published on k3's key: a lying sender
    payload, encoding = codec.encode_batch(Scan, items)
    for cb in (cb_one, cb_many):
        cb(Received("irmap/s/k3/scan", payload, encoding))
    ctx.poll()
    assert [m.seq for m in seen] == [0, 3]
    assert [[m.seq for m in g] for g in groups] == [[0, 3]]  # together, to the handler of many
    assert ctx.counters.rejected == 4 and ctx.counters.received == 4
    # an envelope that is not sound is one rejection
    for bad in (b"\x00", codec.encode_batch(Progress, [codec.encode(Progress(robot="k3", node="x", seq=0))[0]])[0],
                codec.encode_batch(Scan, [])[0]):
        cb_one(Received("irmap/s/k3/scan", bad, codec.BATCH_ENCODING))
    ctx.poll()
    assert ctx.counters.rejected == 7 and [m.seq for m in seen] == [0, 3]


def test_an_ordered_stream_hands_a_batch_to_its_handler_of_many_in_order(tmp_path):
    bus, got = FakeBus(), []
    ctx = ctx_with(bus, tmp_path)
    ctx.subscribe_stream(Scan, lambda m: got.append([m.seq]), "irmap/s/k3/scan",
                         many=lambda ms: got.append([m.seq for m in ms]))
    ctx.poll()  # the start-up replay query (nothing held by anyone)
    cb = bus.subs[0][1]
    later = codec.encode_batch(Scan, [codec.encode(_scan(s))[0] for s in (2, 3)])
    cb(Received("irmap/s/k3/scan", *later))  # ahead of a gap: waits for 0 and 1
    cb(Received("irmap/s/k3/scan", *codec.encode_batch(Scan, [codec.encode(_scan(s))[0] for s in (0, 1)])))
    cb(Received("irmap/s/k3/scan", *codec.encode(_scan(4))))
    ctx.poll()
    assert got == [[0, 1, 2, 3], [4]]


def test_a_batch_larger_than_max_pending_is_queued_whole_when_there_is_room(tmp_path):
    bus, seen = FakeBus(), []
    ctx = ctx_with(bus, tmp_path)
    ctx.subscribe(Scan, seen.append, max_pending=4)
    cb = bus.subs[0][1]
    batch = codec.encode_batch(Scan, [codec.encode(_scan(s))[0] for s in range(6)])
    cb(Received("irmap/s/k3/scan", *batch))  # room: all six
    cb(Received("irmap/s/k3/scan", *batch))  # six waiting, over the bound: all six dropped
    ctx.poll()
    assert [m.seq for m in seen] == list(range(6)) and ctx.counters.dropped == 6
