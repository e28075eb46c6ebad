"""What the ZeroMQ transport adds to the bus contract (framework/bus_zmq.py): real proxies and clients on loopback,
PLAIN and CURVE.

A subscription is in force when ``subscribe`` returns; a killed process's tokens vanish at once; the proxy
lets in only the session's credentials and says so; CURVE is encrypted on the wire; malformed frames are dropped and counted, not fatal; key
expressions follow Zenoh's rules (checked against zenoh.KeyExpr itself).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import zenoh
import zmq
from conftest import wait_until
from hypothesis import given, settings
from hypothesis import strategies as st

from irmap.framework import keyexpr
from irmap.framework.bus import Bus, Credentials, resolve_listen
from irmap.framework.bus_zmq import CurveKeys, Security, zmq_endpoints
from irmap.framework.errors import BusError


def _proxy(encrypt: bool):
    creds = Credentials.fresh()
    endpoints = resolve_listen(["tcp/127.0.0.1:0"], "zeromq")
    router = Bus.router(endpoints, auth=creds, transport="zeromq", encrypt=encrypt)
    router.encrypt = encrypt
    return endpoints, creds, router


@pytest.fixture(params=[False, True], ids=["plain", "curve"])
def proxy(request):
    """A proxy of each mechanism: for what the mechanism changes (who gets in, the wire, a foreign client)."""
    p = _proxy(request.param)
    yield p
    p[2].close()


@pytest.fixture
def plain_proxy():
    """A PLAIN proxy: for what the mechanism does not change (test_bus.py runs the contract on CURVE too)."""
    p = _proxy(False)
    yield p
    p[2].close()


def client(proxy, **kw) -> Bus:
    endpoints, creds, router = proxy
    return Bus.client(endpoints, auth=kw.pop("auth", creds), transport="zeromq",
                      encrypt=kw.pop("encrypt", router.encrypt), **kw)


def _raw(proxy, kind: int, which: int) -> zmq.Socket:
    """A bare ZeroMQ socket with the session's credentials, on one of the proxy's three ports."""
    endpoints, creds, router = proxy
    sock = zmq.Context.instance().socket(kind)
    sock.linger = 0
    Security(creds, router.encrypt).client(sock)
    sock.connect(zmq_endpoints(endpoints[0])[which])
    return sock


def test_a_subscription_is_in_force_when_subscribe_returns(plain_proxy):
    with client(plain_proxy) as a, client(plain_proxy) as b:
        for i in range(20):  # no sleep anywhere: the first sample after subscribe() is never missed
            got = []
            b.subscribe(f"irmap/s/k3/probe{i}", lambda s, got=got: got.append(s.payload))
            a.publish(f"irmap/s/k3/probe{i}", b"first", "text/plain")
            assert wait_until(lambda got=got: got, 5, "the first sample") == [b"first"]


def test_a_killed_process_token_and_queryable_vanish_at_once(plain_proxy, tmp_path):
    endpoints, creds, router = plain_proxy
    events = []
    router.watch("irmap/s/@node/*", lambda k, up: events.append((k, up)))
    script = textwrap.dedent(f"""
        import time
        from irmap.framework.bus import Bus, Credentials
        bus = Bus.client({endpoints!r}, auth_from_env=True, transport="zeromq", encrypt={router.encrypt!r})
        bus.serve("irmap/s/slow", lambda k, p: time.sleep(60) or [])
        bus.declare_token("irmap/s/@node/victim")
        print("ready", flush=True)
        time.sleep(120)
    """)
    # the credentials in its environment, as the launcher hands them (never on a command line: ps shows those)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, **creds.env()})
    try:
        assert proc.stdout.readline().strip() == "ready"
        wait_until(lambda: ("irmap/s/@node/victim", True) in events, 10, "the token")
        with client(plain_proxy) as asker:
            os.kill(proc.pid, signal.SIGKILL)
            t0 = time.monotonic()
            wait_until(lambda: ("irmap/s/@node/victim", False) in events, 10, "the token gone")
            gone_after = time.monotonic() - t0
            assert router.alive("irmap/s/@node/*") == []
            # a query to the dead queryable ends when the proxy drops it, not at its 20 s timeout
            t0 = time.monotonic()
            assert asker.query("irmap/s/slow", timeout=20.0) == []
        assert gone_after < 5.0 and time.monotonic() - t0 < 10.0  # far below the 10 s lease and the 20 s timeout
    finally:
        proc.kill()
        proc.wait()


def test_only_the_sessions_credentials_get_in_and_refusals_are_counted(proxy, caplog):
    endpoints, creds, router = proxy
    with caplog.at_level(logging.WARNING):
        # each kind of refusal is counted: a wrong password, no credentials at all (PLAIN; CURVE's keys come from
        # them, so a CURVE client without them is not even made), the other mechanism
        with pytest.raises(BusError, match="the proxy did not answer within 1 s"):
            client(proxy, auth=Credentials(creds.user, creds.password + "x"), connect_timeout_ms=1000)
        n = wait_until(lambda: router.denied, 5, "the wrong password's refusal counted")
        with pytest.raises(BusError, match="cannot open the ZeroMQ session|cannot encrypt without credentials"):
            client(proxy, auth=None, connect_timeout_ms=1000)
        if not router.encrypt:
            n = wait_until(lambda: router.denied > n and router.denied, 5, "no credentials' refusal counted")
        with pytest.raises(BusError, match="cannot open the ZeroMQ session"):
            client(proxy, encrypt=not router.encrypt, connect_timeout_ms=1000)  # the other mechanism
        wait_until(lambda: router.denied > n, 5, "the other mechanism's refusal counted")
    assert "its handshake failed, not the session's credentials" in caplog.text
    assert creds.password not in caplog.text
    keys = CurveKeys.of(creds)
    assert keys.server_public != keys.client_public and "secret" not in repr(keys)


class Tap:
    """A TCP relay on loopback that keeps every byte a client sends to one of the proxy's ports."""

    def __init__(self, target_port: int):
        import socket
        import threading

        self.seen = bytearray()
        self._srv = socket.create_server(("127.0.0.1", 0))
        self.port = self._srv.getsockname()[1]

        def pump(src, dst, keep):
            try:
                while data := src.recv(65536):
                    if keep:
                        self.seen += data
                    dst.sendall(data)
            except OSError:
                pass

        def accept():
            try:
                while True:
                    c, _ = self._srv.accept()
                    u = socket.create_connection(("127.0.0.1", target_port))
                    threading.Thread(target=pump, args=(c, u, True), daemon=True).start()
                    threading.Thread(target=pump, args=(u, c, False), daemon=True).start()
            except OSError:
                pass

        threading.Thread(target=accept, daemon=True).start()

    def close(self):
        self._srv.close()


def test_a_curve_session_is_encrypted_on_the_wire_and_a_plain_one_is_not(proxy):
    endpoints, creds, router = proxy
    tap = Tap(int(zmq_endpoints(endpoints[0])[0].rsplit(":", 1)[1]))
    pub = zmq.Context.instance().socket(zmq.PUB)  # the publications' port, through the tap
    pub.linger = 0
    Security(creds, router.encrypt).client(pub)
    pub.connect(f"tcp://127.0.0.1:{tap.port}")
    secret = b"occupancy grid payload 0123456789"
    with client(proxy) as sub:
        got = []
        sub.subscribe("irmap/s/k3/scan", lambda s: got.append(s.payload))
        deadline = time.monotonic() + 10
        while not got:
            assert time.monotonic() < deadline, "nothing came through the tap"
            pub.send_multipart([b"irmap/s/k3/scan", b"text/plain", secret])
            time.sleep(0.05)
    pub.close()
    tap.close()
    assert got[0] == secret
    if router.encrypt:
        assert secret not in tap.seen and b"irmap/s/k3/scan" not in tap.seen and creds.password.encode() not in tap.seen
    else:  # PLAIN: authenticated, not encrypted, as Zenoh's usrpwd on tcp/ (loopback only)
        assert secret in tap.seen


def test_malformed_frames_are_dropped_and_the_bus_goes_on(plain_proxy, caplog):
    endpoints, creds, _ = plain_proxy
    raw = _raw(plain_proxy, zmq.PUB, 0)
    with client(plain_proxy) as b, caplog.at_level(logging.WARNING):
        got = []
        b.subscribe("irmap/s/**", lambda s: got.append(s.payload))
        deadline = time.monotonic() + 10
        while b"good" not in got:  # until the raw PUB has the proxy's subscription
            assert time.monotonic() < deadline
            raw.send_multipart([b"irmap/s/k3/scan", b"x"])  # two frames, not three
            raw.send_multipart([b"irmap/s/\xff", b"x", b"bad key"])  # not UTF-8
            raw.send_multipart([b"irmap/s/k3/scan", b"text/plain", b"good"])
            time.sleep(0.05)
        # and the control socket: garbage to the proxy's ROUTER costs only itself
        ctl = _raw(plain_proxy, zmq.DEALER, 2)
        ctl.send_multipart([b"HELLO"])
        ctl.send_multipart([b"QUERY", b"1"])  # too few frames
        ctl.send_multipart([b"NONSENSE"])
        ctl.send_multipart([b"PING"])
        assert ctl.poll(5000) and ctl.recv_multipart() == [b"PONG"]
        ctl.close()
        with client(plain_proxy) as c:
            c.serve("irmap/s/q", lambda k, p: [(k, b"still answering", "text/plain")])
            assert [r.payload for r in b.query("irmap/s/q")] == [b"still answering"]
    raw.close()
    assert set(got) == {b"good"}
    assert "publication of 2 frames" in caplog.text and "not UTF-8" in caplog.text
    assert "malformed control message" in caplog.text and "unknown control verb" in caplog.text


def test_what_zeromq_has_not_is_refused_with_what_to_do():
    with pytest.raises(BusError, match="the zeromq transport has no bus.connect"):
        Bus.router(["tcp/127.0.0.1:0"], ["tcp/127.0.0.1:7447"], transport="zeromq")
    with pytest.raises(BusError, match="takes tcp/HOST:PORT"):
        Bus.client(["udp/127.0.0.1:7447"], transport="zeromq")
    with pytest.raises(BusError, match="unknown bus transport 'mqtt'"):
        Bus.client(["tcp/127.0.0.1:7447"], transport="mqtt")


def test_a_busy_port_is_said_with_what_to_do(plain_proxy):
    endpoints, creds, router = plain_proxy
    with pytest.raises(BusError, match="the zeromq proxy cannot listen on") as err:
        Bus.router(endpoints, auth=creds, transport="zeromq", encrypt=router.encrypt)
    assert "PORT+1 and PORT+2" in str(err.value)


chunk = st.sampled_from(["a", "b", "ab", "*", "**", "@x", "@y", "a$*", "$*b", "$*"])


@settings(max_examples=600, deadline=None)
@given(st.lists(chunk, min_size=1, max_size=5), st.lists(chunk, min_size=1, max_size=5))
def test_key_expressions_intersect_exactly_as_zenoh_says(a, b):
    ka, kb = "/".join(a), "/".join(b)
    try:
        want = zenoh.KeyExpr.autocanonize(ka).intersects(zenoh.KeyExpr.autocanonize(kb))
    except zenoh.ZError:  # not a key expression Zenoh accepts (e.g. "@x/**/@y" forms it refuses): nothing to compare
        return
    ca, cb = str(zenoh.KeyExpr.autocanonize(ka)), str(zenoh.KeyExpr.autocanonize(kb))
    if "$*" in ca and "$*" in cb and any("$*" in x and "$*" in y for x in ca.split("/") for y in cb.split("/")):
        return  # two sub-chunk wildcards in one chunk pair: irmap's keys never have them (docs/protocol.md, 2)
    assert keyexpr.intersects(ca, cb) == want, (ca, cb)


def test_a_subscription_prefix_is_the_literal_head():
    assert keyexpr.literal_prefix("irmap/s/k3/scan") == "irmap/s/k3/scan"
    assert keyexpr.literal_prefix("irmap/s/*/progress/*") == "irmap/s/"
    assert keyexpr.literal_prefix("irmap/s/**") == "irmap/s"  # it matches irmap/s itself
    assert keyexpr.literal_prefix("**") == ""
    assert keyexpr.literal_prefix("irmap/s/k3/map/a$*") == "irmap/s/k3/map/"


def test_the_proxys_liveliness_counts_and_reregistration_add_up(plain_proxy):
    """The proxy's own bookkeeping, driven frame by frame: a key is gone only when its last token is; a client the
    proxy forgot gets one REREG however much it says, and declaring everything again counts each thing once; a
    dropped client's late messages do not take its descriptor's next owner."""
    router = plain_proxy[2]._proxy
    sent = []
    router._send = lambda ident, *frames: sent.append((ident, frames))
    ctl = router._on_control
    ctl([b"w", b"HELLO"])
    ctl([b"w", b"WATCH", b"1", b"k/*"])
    for who in (b"a", b"b"):
        ctl([who, b"HELLO"])
        ctl([who, b"TOKEN", b"k/x"])
    ctl([b"a", b"UNTOKEN", b"k/x"])
    live = [f for i, f in sent if i == b"w" and f[0] == b"LIVE"]
    assert live == [(b"LIVE", b"1", b"k/x", b"1")] and router._alive["k/x"] == 1  # b still holds it
    ctl([b"b", b"BYE"])
    assert [f for i, f in sent if i == b"w" and f[0] == b"LIVE"][-1] == (b"LIVE", b"1", b"k/x", b"0")
    sent.clear()
    for _ in range(3):  # a client the proxy no longer knows: one REREG, however much it says meanwhile
        ctl([b"c", b"PING"])
        ctl([b"c", b"TOKEN", b"k/y"])
    assert [f for i, f in sent if i == b"c"] == [(b"REREG",)]
    ctl([b"c", b"HELLO"])
    ctl([b"c", b"TOKEN", b"k/y"])
    ctl([b"c", b"UNTOKEN", b"k/y"])
    assert "k/y" not in router._alive
    # a descriptor: client d closes on fd 12, its last PING is read after the disconnection, e takes fd 12
    msg = router._on_message
    msg(12, [b"d", b"HELLO"])
    msg(12, [b"d", b"TOKEN", b"k/d"])
    router._disconnected(12)
    assert "k/d" not in router._alive and b"d" not in router._clients
    assert msg(12, [b"d", b"PING"]) is False  # late: answered REREG, and it claims no descriptor
    msg(12, [b"e", b"HELLO"])
    msg(12, [b"e", b"TOKEN", b"k/e"])
    router._disconnected(12)  # e killed: its token goes at once
    assert "k/e" not in router._alive and b"e" not in router._clients


def test_a_client_written_from_the_protocol_page_alone_joins_a_session(proxy):
    """tests/framework/zmq_foreign_client.py imports nothing of irmap: docs/protocol.md section 1b (the keys'
    derivation, the probe, the verbs) is enough to subscribe, declare and watch tokens, ask and answer queries."""
    endpoints, creds, router = proxy
    with client(proxy) as node:
        node.serve("irmap/s/served", lambda k, p: [(k, b"answer:" + p, "text/plain")])
        node.declare_token("irmap/s/@node/grid")
        foreign = subprocess.Popen(
            [sys.executable, str(Path(__file__).parent / "zmq_foreign_client.py"), endpoints[0],
             "curve" if router.encrypt else "plain", "irmap/s", "3"],
            stdout=subprocess.PIPE, text=True, env={**os.environ, **creds.env()})
        try:
            assert json.loads(foreign.stdout.readline()) == {"ready": True}
            events = []
            node.watch("irmap/s/@node/*", lambda k, up: events.append((k, up)))
            assert node.alive("irmap/s/@node/*") == ["irmap/s/@node/foreign", "irmap/s/@node/grid"]
            for i in range(3):
                node.publish(f"irmap/s/k3/item{i}", bytes([i]), "application/octet-stream")
            node.publish("irmap/t/k3/scan", b"other session", "text/plain")
            assert [r.payload for r in node.query("irmap/s/foreign/answer", b"ping")] == [b"foreign:ping"]
            seen = json.loads(foreign.stdout.readline())
            assert foreign.wait(timeout=30) == 0
        finally:
            foreign.kill()
        assert seen["got"] == [[f"irmap/s/k3/item{i}", "application/octet-stream", f"{i:02x}"] for i in range(3)]
        assert seen["replies"] == [["R", "irmap/s/served", "text/plain", "answer:hello"], "F"]
        assert ["irmap/s/@node/grid", "1"] in seen["live"] and seen["answered"] == 1
        assert wait_until(lambda: ("irmap/s/@node/foreign", False) in events, 5, "the foreign token gone at BYE")
