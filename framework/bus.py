"""The bus: irmap's small interface over Zenoh.

Nodes never see Zenoh types: they publish and subscribe messages through
:class:`framework.node.NodeContext`, which uses this module. A second
transport would implement the same five verbs (publish, subscribe, query,
serve queries, liveliness) and nothing else would change.

Topology: the launcher holds one Zenoh *router* session listening on loopback
(a free port unless the manifest says otherwise); every node process opens
one *client* session to it. Multicast scouting is always off, so two sessions
on one machine never find each other; their key expressions differ too
(``irmap/<session>/...``).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from framework.errors import BusError, IrmapError

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that is free right now on ``host`` (the kernel picks it); IPv4 or IPv6."""
    try:
        family, kind, _, _, addr = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0]
        with socket.socket(family, kind) as s:
            s.bind(addr)
            return s.getsockname()[1]
    except OSError as exc:
        raise BusError(f"cannot pick a free port on {host!r}", [str(exc), "give the port in bus.listen"]) from None


def resolve_listen(endpoints: list[str]) -> list[str]:
    """Replace a ``:0`` port by a concrete free port, so it can be told to children."""
    out = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if port == "0":
            ep = f"{proto}/{host}:{free_port(host.strip('[]') or LOOPBACK)}"
        out.append(ep)
    return out


def _config(mode: str, listen: list[str], connect: list[str], config_file: Path | None) -> zenoh.Config:
    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        if mode == "client":
            # A client keeps retrying its router instead of failing at once:
            # nodes may start a moment before the router accepts.
            conf.insert_json5("connect/timeout_ms", "10000")
        # Lossless scan streams: a slow subscriber makes the publisher wait
        # (flow control bounds how far ahead the simulator runs).
    except Exception as exc:  # zenoh raises its own ZError
        raise BusError("cannot build the Zenoh configuration", [str(exc)]) from None
    return conf


@dataclass
class Received:
    """One sample as the bus hands it over: plain Python values only."""

    key: str
    payload: bytes
    encoding: str


class Bus:
    """One Zenoh session: the process's single connection to the bus."""

    def __init__(self, conf: zenoh.Config, label: str):
        try:
            self._session = zenoh.open(conf)
        except Exception as exc:
            raise BusError(f"cannot open the Zenoh session ({label})", [str(exc)]) from None
        self.label = label
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._keep: list[object] = []
        self._lock = threading.Lock()
        self._closed = False

    @classmethod
    def router(cls, listen: list[str], connect: list[str] = (), config_file: Path | None = None) -> Bus:
        return cls(_config("router", list(listen), list(connect), config_file), f"router on {', '.join(listen)}")

    @classmethod
    def client(cls, connect: list[str], config_file: Path | None = None) -> Bus:
        return cls(_config("client", [], list(connect), config_file), f"client of {', '.join(connect)}")

    def _call(self, what: str, key: str, fn, *args, **kwargs):
        """Zenoh errors (a malformed key expression, a closed session) as BusError."""
        try:
            return fn(*args, **kwargs)
        except Exception as exc:
            if type(exc).__name__ != "ZError":
                raise
            raise BusError(f"{what} {key!r} failed", [str(exc), "key expressions look like irmap/<session>/k3/scan"]) from None

    # -- publish / subscribe -------------------------------------------------
    def publish(self, key: str, payload: bytes, encoding: str, *, lossless: bool = True) -> None:
        """Put one sample. ``lossless`` blocks on congestion instead of dropping."""
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                cc = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
                pub = self._call("publishing on", key, self._session.declare_publisher, key, congestion_control=cc)
                self._publishers[key] = pub
        pub.put(payload, encoding=encoding)

    def subscribe(self, key: str, callback: Callable[[Received], None]) -> object:
        """Call ``callback`` (on a bus thread) for every sample under ``key``."""

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            callback(Received(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)))

        sub = self._call("subscribing to", key, self._session.declare_subscriber, key, on_sample)
        self._keep.append(sub)
        return sub

    # -- queries -------------------------------------------------------------
    def serve(self, key: str, handler: Callable[[str, bytes], list[tuple[str, bytes, str]]]) -> object:
        """Answer queries on ``key``; ``handler(key, payload) -> [(reply key, reply, encoding), ...]``.

        One query may get several replies (a wildcard query for every map);
        each reply key must be concrete and match the query's.
        """

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                for reply_key, reply, encoding in handler(str(query.key_expr), payload):
                    query.reply(reply_key, reply, encoding=encoding)
            except IrmapError as exc:  # a refusal the asker caused (a model that does not fit): one line
                log.warning("query on %s refused: %s", key, str(exc).splitlines()[0])
                query.reply_err(str(exc).encode())
            except Exception as exc:  # a handler's bug must not kill the node
                log.exception("query handler for %s failed", key)
                query.reply_err(str(exc).encode())
            finally:
                # Finalise now: the querier waits for the query to be dropped,
                # and a logged traceback would keep it alive until the timeout.
                query.drop()

        q = self._call("serving", key, self._session.declare_queryable, key, on_query)
        self._keep.append(q)
        return q

    def query(self, key: str, payload: bytes | None = None, timeout: float = 5.0) -> list[Received]:
        """Ask every queryable under ``key``; errors come back as ``encoding='error'``."""
        out = []
        for reply in self._call("querying", key, self._session.get, key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                s = reply.ok
                out.append(Received(str(s.key_expr), s.payload.to_bytes(), str(s.encoding)))
            else:
                out.append(Received(key, reply.err.payload.to_bytes(), "error"))
        return out

    # -- liveliness ----------------------------------------------------------
    def declare_token(self, key: str) -> object:
        token = self._call("declaring a token on", key, self._session.liveliness().declare_token, key)
        self._keep.append(token)
        return token

    def alive(self, pattern: str, timeout: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens alive under ``pattern`` right now."""
        replies = self._call("asking liveliness of", pattern, self._session.liveliness().get, pattern, timeout=timeout)
        return sorted(str(r.ok.key_expr) for r in replies if r.ok)

    def watch(self, pattern: str, callback: Callable[[str, bool], None]) -> object:
        """``callback(key, alive)`` for tokens appearing and vanishing (current ones first)."""

        def on_change(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self._call("watching", pattern, self._session.liveliness().declare_subscriber, pattern, on_change,
                         history=True)
        self._keep.append(sub)
        return sub

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        # Undeclare explicitly: zenoh-python runs Python callbacks on threads of
        # its own that end only when their subscriber is dropped, and a session
        # whose router has gone may not drop them, leaving the process unable
        # to exit.
        for handle in reversed(self._keep):
            try:
                handle.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._keep.clear()
        try:
            self._session.close()
        except Exception:  # closing twice or during interpreter exit
            log.debug("closing the Zenoh session failed", exc_info=True)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
