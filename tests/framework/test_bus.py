"""The bus over real Zenoh sessions on loopback: exact counts, liveliness, queries."""

from __future__ import annotations

import threading
import time

from irmap.framework.bus import Bus


def wait_until(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_every_published_sample_is_delivered_once_in_order(router):
    with Bus.client(router) as a, Bus.client(router) as b:
        got: list[bytes] = []
        b.subscribe("irmap/s1/k3/scan", lambda s: got.append(s.payload))
        time.sleep(0.3)  # subscription declared through the router
        for i in range(2000):
            a.publish("irmap/s1/k3/scan", i.to_bytes(4, "little"), "application/msgpack;irmap.Scan/1")
        assert wait_until(lambda: len(got) >= 2000)
        time.sleep(0.2)
        assert [int.from_bytes(p, "little") for p in got] == list(range(2000))


def test_sessions_do_not_hear_each_other(router):
    with Bus.client(router) as a, Bus.client(router) as b:
        got = []
        b.subscribe("irmap/one/**", lambda s: got.append(s.key))
        time.sleep(0.3)
        a.publish("irmap/two/k3/scan", b"x", "application/msgpack;irmap.Scan/1")
        a.publish("irmap/one/k3/scan", b"x", "application/msgpack;irmap.Scan/1")
        assert wait_until(lambda: got)
        time.sleep(0.2)
        assert got == ["irmap/one/k3/scan"]


def test_liveliness_tokens_appear_and_vanish(router):
    with Bus.client(router) as watcher:
        events = []
        watcher.watch("irmap/s/@node/*", lambda k, alive: events.append((k, alive)))
        node = Bus.client(router)
        node.declare_token("irmap/s/@node/grid")
        assert wait_until(lambda: ("irmap/s/@node/grid", True) in events)
        # the liveliness query agrees with the events; on a loaded machine one query came back empty (CI, two
        # test workers), so it is asked until it agrees
        assert wait_until(lambda: watcher.alive("irmap/s/@node/*") == ["irmap/s/@node/grid"])
        node.close()
        assert wait_until(lambda: ("irmap/s/@node/grid", False) in events)
        assert wait_until(lambda: watcher.alive("irmap/s/@node/*") == [])


def test_queries_get_answers_and_errors(router):
    with Bus.client(router) as server, Bus.client(router) as client:
        calls = threading.Event()

        def handler(key, payload):
            calls.set()
            if payload == b"boom":
                raise ValueError("refused: boom")
            return [(key, b"ok:" + payload, "text/plain")]

        server.serve("irmap/s/@node/nn/swap", handler)
        time.sleep(0.3)
        replies = client.query("irmap/s/@node/nn/swap", b"model.onnx")
        [reply] = replies
        assert reply.payload == b"ok:model.onnx"
        errs = client.query("irmap/s/@node/nn/swap", b"boom")
        [err] = errs  # one answer, and no timeout after it
        assert err.encoding == "error" and b"refused: boom" in err.payload
        assert calls.is_set()
