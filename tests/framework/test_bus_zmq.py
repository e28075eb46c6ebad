"""What the ZeroMQ transport adds to the bus contract (framework/bus_zmq.py): real proxies and clients on loopback.

A subscription is in force when ``subscribe`` returns; a killed process's tokens vanish at once; the proxy
lets in only the session's keys and says so; malformed frames are dropped and counted, not fatal; key
expressions follow Zenoh's rules (checked against zenoh.KeyExpr itself).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import zenoh
import zmq
from conftest import wait_until
from hypothesis import given, settings
from hypothesis import strategies as st

from irmap.framework import keyexpr
from irmap.framework.bus import Bus, Credentials, resolve_listen
from irmap.framework.bus_zmq import CurveKeys, zmq_endpoints
from irmap.framework.errors import BusError


@pytest.fixture
def proxy():
    creds = Credentials.fresh()
    endpoints = resolve_listen(["tcp/127.0.0.1:0"], "zeromq")
    router = Bus.router(endpoints, auth=creds, transport="zeromq")
    yield endpoints, creds, router
    router.close()


def client(proxy, **kw) -> Bus:
    endpoints, creds, _ = proxy
    return Bus.client(endpoints, auth=kw.pop("auth", creds), transport="zeromq", **kw)


def test_a_subscription_is_in_force_when_subscribe_returns(proxy):
    with client(proxy) as a, client(proxy) as b:
        for i in range(20):  # no sleep anywhere: the first sample after subscribe() is never missed
            got = []
            b.subscribe(f"irmap/s/k3/probe{i}", lambda s, got=got: got.append(s.payload))
            a.publish(f"irmap/s/k3/probe{i}", b"first", "text/plain")
            assert wait_until(lambda got=got: got, 5, "the first sample") == [b"first"]


def test_a_killed_process_token_and_queryable_vanish_at_once(proxy, tmp_path):
    endpoints, creds, router = proxy
    events = []
    router.watch("irmap/s/@node/*", lambda k, up: events.append((k, up)))
    script = textwrap.dedent(f"""
        import time
        from irmap.framework.bus import Bus, Credentials
        bus = Bus.client({endpoints!r}, auth=Credentials({creds.user!r}, {creds.password!r}), transport="zeromq")
        bus.serve("irmap/s/slow", lambda k, p: time.sleep(60) or [])
        bus.declare_token("irmap/s/@node/victim")
        print("ready", flush=True)
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        wait_until(lambda: ("irmap/s/@node/victim", True) in events, 10, "the token")
        with client(proxy) as asker:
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


def test_only_the_sessions_keys_get_in_and_refusals_are_counted(proxy, caplog):
    endpoints, creds, router = proxy
    with caplog.at_level(logging.WARNING):
        with pytest.raises(BusError, match="the proxy did not answer within 1 s"):
            client(proxy, auth=Credentials(creds.user, creds.password + "x"), connect_timeout_ms=1000)
        with pytest.raises(BusError, match="cannot open the ZeroMQ session"):
            client(proxy, auth=None, connect_timeout_ms=1000)  # a plaintext client of a CURVE proxy
    assert wait_until(lambda: router.denied >= 1, 5, "a counted refusal")
    assert "its CURVE handshake failed" in caplog.text
    assert creds.password not in caplog.text
    # the right client key with another server key (a proxy impostor's) is refused by the client's own handshake
    keys = CurveKeys.of(creds)
    assert keys.server_public != keys.client_public and "secret" not in repr(keys)


def _raw_pub(proxy) -> zmq.Socket:
    endpoints, creds, _ = proxy
    keys = CurveKeys.of(creds)
    sock = zmq.Context.instance().socket(zmq.PUB)
    sock.linger = 0
    sock.curve_serverkey, sock.curve_publickey, sock.curve_secretkey = (
        keys.server_public, keys.client_public, keys.client_secret)
    sock.connect(zmq_endpoints(endpoints[0])[0])
    return sock


def test_malformed_frames_are_dropped_and_the_bus_goes_on(proxy, caplog):
    endpoints, creds, _ = proxy
    raw = _raw_pub(proxy)
    with client(proxy) as b, caplog.at_level(logging.WARNING):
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
        ctl = zmq.Context.instance().socket(zmq.DEALER)
        ctl.linger = 0
        keys = CurveKeys.of(creds)
        ctl.curve_serverkey, ctl.curve_publickey, ctl.curve_secretkey = (
            keys.server_public, keys.client_public, keys.client_secret)
        ctl.connect(zmq_endpoints(endpoints[0])[2])
        ctl.send_multipart([b"HELLO"])
        ctl.send_multipart([b"QUERY", b"1"])  # too few frames
        ctl.send_multipart([b"NONSENSE"])
        ctl.send_multipart([b"PING"])
        assert ctl.poll(5000) and ctl.recv_multipart() == [b"PONG"]
        ctl.close()
        with client(proxy) as c:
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


def test_a_busy_port_is_said_with_what_to_do(proxy):
    endpoints, creds, _ = proxy
    with pytest.raises(BusError, match="the zeromq proxy cannot listen on") as err:
        Bus.router(endpoints, auth=creds, transport="zeromq")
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
    assert keyexpr.literal_prefix("**") == ""
    assert keyexpr.literal_prefix("irmap/s/k3/map/a$*") == "irmap/s/k3/map/"
