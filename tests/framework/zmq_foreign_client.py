"""A ZeroMQ client of an irmap session written from docs/protocol.md section 1b alone: it imports nothing of irmap.

    python zmq_foreign_client.py ENDPOINT curve|plain KEY_PREFIX N

The session's credentials come in the environment (IRMAP_BUS_AUTH=user:password), as a node gets them. It
joins the proxy, proves its subscription in force with a probe, declares a liveliness token, watches the
tokens, receives N publications under KEY_PREFIX/**, asks one query, serves one, and prints what it saw
as one JSON line.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import sys
import time

import zmq
from zmq.utils import z85


def keys(user: str, password: str, role: str) -> tuple[bytes, bytes]:
    secret = z85.encode(hashlib.sha256(f"irmap zeromq curve\0{role}\0{user}\0{password}".encode()).digest())
    return zmq.curve_public(secret), secret


def main() -> None:
    endpoint, mechanism, prefix, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    user, _, password = os.environ.pop("IRMAP_BUS_AUTH").partition(":")
    host, _, port = endpoint.removeprefix("tcp/").rpartition(":")
    ctx = zmq.Context()
    socks = {kind: ctx.socket(kind) for kind in (zmq.PUB, zmq.SUB, zmq.DEALER)}
    for i, (kind, s) in enumerate(socks.items()):
        s.linger = 0
        s.sndhwm = s.rcvhwm = 0
        if mechanism == "curve":
            s.curve_serverkey = keys(user, password, "proxy")[0]
            s.curve_publickey, s.curve_secretkey = keys(user, password, "node")
        else:
            s.plain_username, s.plain_password = user.encode(), password.encode()
        if kind == zmq.DEALER:
            s.routing_id = secrets.token_hex(8).encode()
        s.connect(f"tcp://{host}:{int(port) + i}")
    pub, sub, ctl = socks[zmq.PUB], socks[zmq.SUB], socks[zmq.DEALER]
    me = ctl.routing_id.decode()
    ctl.send_multipart([b"HELLO"])

    def probe(k: int) -> None:  # section 1b: a subscription is in force once a probe has come back
        key = f"@zmq/{me}/{k}".encode()
        sub.subscribe(key)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            pub.send_multipart([key, b"", b""])
            if sub.poll(20) and sub.recv_multipart()[0] == key:
                sub.unsubscribe(key)
                return
        raise SystemExit("no probe came back")

    probe(0)  # our PUB has the proxy's subscription
    sub.subscribe(prefix.encode())  # the literal prefix of PREFIX/**: PREFIX itself
    probe(1)
    ctl.send_multipart([b"TOKEN", f"{prefix}/@node/foreign".encode()])
    ctl.send_multipart([b"WATCH", b"w1", f"{prefix}/@node/*".encode()])
    ctl.send_multipart([b"SERVE", f"{prefix}/foreign/answer".encode()])
    ctl.send_multipart([b"SYNC", b"s1"])
    print(json.dumps({"ready": True}), flush=True)  # the test publishes now

    got, live, replies, answered = [], [], [], 0
    asked = False
    deadline = time.monotonic() + 30
    poller = zmq.Poller()
    poller.register(sub, zmq.POLLIN)
    poller.register(ctl, zmq.POLLIN)
    while time.monotonic() < deadline and not (len(got) >= n and replies and replies[-1] == "F" and answered):
        for s, _ in poller.poll(100):
            frames = s.recv_multipart()
            if s is sub:
                key, encoding, payload = frames
                if not key.startswith(b"@zmq/"):
                    got.append([key.decode(), encoding.decode(), payload.hex()])
                continue
            verb = frames[0]
            if verb == b"LIVE":
                live.append([frames[2].decode(), frames[3].decode()])
            elif verb == b"F" and frames[1] == b"s1" and not asked:
                asked = True
                ctl.send_multipart([b"QUERY", b"q1", f"{prefix}/served".encode(), b"hello", b"5000"])
            elif verb in (b"R", b"E", b"F") and frames[1] == b"q1":
                replies.append(verb.decode() if verb == b"F" else [verb.decode(), *(f.decode() for f in frames[2:])])
            elif verb == b"Q":
                fwd, pattern, key, payload = frames[1:]
                ctl.send_multipart([b"R", fwd, key, b"text/plain", b"foreign:" + payload])
                ctl.send_multipart([b"F", fwd, pattern])
                answered += 1
    ctl.send_multipart([b"BYE"])
    print(json.dumps({"got": got, "live": live, "replies": replies, "answered": answered}), flush=True)
    time.sleep(0.2)
    for s in socks.values():
        s.close()
    ctx.term()


if __name__ == "__main__":
    main()
