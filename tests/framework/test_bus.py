"""The bus over real sessions on loopback, on both transports (Zenoh, ZeroMQ): exact counts, liveliness, queries."""

from __future__ import annotations

import threading
import time

import pytest

from irmap.framework.bus import TRANSPORTS, Bus, Credentials, resolve_listen


@pytest.fixture(params=[(t, False) for t in TRANSPORTS] + [("zeromq", True)],
                ids=lambda p: p[0] + ("-curve" if p[1] else ""))
def net(request):
    """A router (Zenoh) or proxy (ZeroMQ: PLAIN, or CURVE as off loopback) on fresh loopback ports, with fresh
    credentials; yields a client factory."""
    (transport, encrypt), creds = request.param, Credentials.fresh()
    endpoints = resolve_listen(["tcp/127.0.0.1:0"], transport)
    router = Bus.router(endpoints, auth=creds, transport=transport, encrypt=encrypt)

    def client() -> Bus:
        return Bus.client(endpoints, auth=creds, transport=transport, encrypt=encrypt)

    client.transport = transport
    yield client
    router.close()


def wait_until(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_every_published_sample_is_delivered_once_in_order(net):
    with net() as a, net() as b:
        got: list[bytes] = []
        b.subscribe("irmap/s1/k3/scan", lambda s: got.append(s.payload))
        time.sleep(0.3)  # subscription declared through the router
        for i in range(2000):
            a.publish("irmap/s1/k3/scan", i.to_bytes(4, "little"), "application/msgpack;irmap.Scan/1")
        assert wait_until(lambda: len(got) >= 2000)
        time.sleep(0.2)
        assert [int.from_bytes(p, "little") for p in got] == list(range(2000))


def test_sessions_do_not_hear_each_other(net):
    with net() as a, net() as b:
        got = []
        b.subscribe("irmap/one/**", lambda s: got.append(s.key))
        time.sleep(0.3)
        a.publish("irmap/two/k3/scan", b"x", "application/msgpack;irmap.Scan/1")
        a.publish("irmap/one/k3/scan", b"x", "application/msgpack;irmap.Scan/1")
        assert wait_until(lambda: got)
        time.sleep(0.2)
        assert got == ["irmap/one/k3/scan"]


def test_liveliness_tokens_appear_and_vanish(net):
    with net() as watcher:
        events = []
        watcher.watch("irmap/s/@node/*", lambda k, alive: events.append((k, alive)))
        node = net()
        node.declare_token("irmap/s/@node/grid")
        assert wait_until(lambda: ("irmap/s/@node/grid", True) in events)
        # the liveliness query agrees with the events; on a loaded machine one query came back empty (CI, two
        # test workers), so it is asked until it agrees
        assert wait_until(lambda: watcher.alive("irmap/s/@node/*") == ["irmap/s/@node/grid"])
        node.close()
        assert wait_until(lambda: ("irmap/s/@node/grid", False) in events)
        assert wait_until(lambda: watcher.alive("irmap/s/@node/*") == [])


def test_queries_get_answers_and_errors(net):
    with net() as server, net() as client:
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


def test_verbatim_chunks_are_matched_only_by_name_and_wildcards_by_zenohs_rules(net):
    with net() as a, net() as b:
        got = []
        b.subscribe("irmap/s/**", lambda s: got.append(s.key))
        b.subscribe("irmap/s/@status/*", lambda s: got.append("status:" + s.key))
        time.sleep(0.3)
        for key in ("irmap/s/k3/scan", "irmap/s/@status/grid", "irmap/s/k3/ism/nn", "irmap/t/k3/scan"):
            a.publish(key, b"x", "text/plain")
        assert wait_until(lambda: len(got) >= 3)
        time.sleep(0.2)
        assert sorted(got) == ["irmap/s/k3/ism/nn", "irmap/s/k3/scan", "status:irmap/s/@status/grid"]


def test_a_query_reaches_every_matching_queryable_and_each_reply_is_kept_when_asked(net):
    with net() as s1, net() as s2, net() as asker:
        s1.serve("irmap/s/k3/map/classic", lambda k, p: [("irmap/s/k3/map/classic", b"c", "text/plain")])
        s2.serve("irmap/s/k3/map/*", lambda k, p: [("irmap/s/k3/map/nn", b"n1", "text/plain"),
                                                   ("irmap/s/k3/map/nn", b"n2", "text/plain")])
        time.sleep(0.3)
        latest = asker.query("irmap/s/k3/map/*")
        assert sorted((r.key, r.payload) for r in latest) == [("irmap/s/k3/map/classic", b"c"),
                                                               ("irmap/s/k3/map/nn", b"n2")]
        every = asker.query("irmap/s/k3/map/nn", every_reply=True)
        assert [r.payload for r in every] == [b"n1", b"n2"]
        assert asker.query("irmap/s/k3/map/classic") and asker.query("irmap/s/nothing/here", timeout=1.0) == []
