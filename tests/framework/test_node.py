"""NodeContext, the code around the bus: dispatch, drops, refusals (a stand-in bus records the callbacks)."""

from __future__ import annotations

import logging
import threading

import numpy as np
from fakebus import FakeBus, deliver

from irmap.framework import codec
from irmap.framework.bus import Received
from irmap.framework.messages import Progress, Scan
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
