"""The bus: irmap's small interface over Zenoh, or over ZeroMQ (framework/bus_zmq.py).

Nodes never see Zenoh or ZeroMQ types: they publish and subscribe messages through
:class:`framework.node.NodeContext`, which uses this module. :class:`Bus` is the
interface, five verbs (publish, subscribe, query, serve queries, liveliness);
:class:`ZenohBus` implements it on Zenoh, ``ZmqBus`` on ZeroMQ, and a session
picks one (``bus.transport``).

Topology: the launcher holds one Zenoh *router* session listening on loopback
(a free port unless the manifest says otherwise); every node process opens
one *client* session to it. Multicast scouting is always off, so two sessions
on one machine never find each other; their key expressions differ too
(``irmap/<session>/...``).

Authentication: a router opened with :class:`Credentials` accepts only
transports that present them (Zenoh's ``transport/auth/usrpwd``); the launcher
makes fresh ones per session (docs/protocol.md, "Authentication").
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import socket
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from irmap.framework.errors import BusError, IrmapError
from irmap.framework.tls import TlsFiles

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


def free_ports(host: str, span: int) -> int:
    """The first of ``span`` consecutive TCP ports that are free right now on ``host`` (the ZeroMQ proxy's)."""
    for _ in range(200):
        first = free_port(host)
        if first + span > 65536:
            continue
        socks = []
        try:
            for p in range(first + 1, first + span):
                family, kind, _, _, addr = socket.getaddrinfo(host, p, type=socket.SOCK_STREAM)[0]
                s = socket.socket(family, kind)
                socks.append(s)
                s.bind(addr)
            return first
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise BusError(f"cannot find {span} consecutive free ports on {host!r}", ["give the port in bus.listen"])


def resolve_listen(endpoints: list[str], transport: str = "zenoh") -> list[str]:
    """Replace a ``:0`` port by a concrete free port, so it can be told to children; on ``zeromq``, the
    first of the proxy's consecutive free ports."""
    span = 1
    if transport == "zeromq":
        from irmap.framework.bus_zmq import PORT_SPAN as span
    out = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if port == "0":
            h = host.strip("[]") or LOOPBACK
            ep = f"{proto}/{host}:{free_port(h) if span == 1 else free_ports(h, span)}"
        out.append(ep)
    return out


#: the environment variable in which the launcher hands a node its session's credentials (``user:password``)
AUTH_ENV = "IRMAP_BUS_AUTH"


@dataclass(frozen=True)
class Credentials:
    """A session's Zenoh user-password pair. ``repr`` leaves the password out, so a log line never shows it."""

    user: str
    password: str = field(repr=False)

    def __post_init__(self) -> None:
        # The router's dictionary file has one ``user:password`` per line.
        for what, value in (("user", self.user), ("password", self.password)):
            if not isinstance(value, str) or not value or "\n" in value or (what == "user" and ":" in value):
                raise BusError(f"unusable bus credentials: bad {what}",
                               ["a user is one line without ':', a password one line; stop the session and start it again"])

    @classmethod
    def fresh(cls) -> Credentials:
        """New credentials for one session: 256 random bits of password."""
        return cls(f"irmap-{secrets.token_hex(4)}", secrets.token_urlsafe(32))

    @classmethod
    def from_dict(cls, d: object) -> Credentials:
        if not isinstance(d, dict) or set(d) != {"user", "password"}:
            raise BusError("unusable bus credentials", ['expected {"user": ..., "password": ...}'])
        return cls(d["user"], d["password"])

    def to_dict(self) -> dict[str, str]:
        return {"user": self.user, "password": self.password}

    def env(self) -> dict[str, str]:
        """What to add to a child's environment (and to nothing else) so that it joins as this user."""
        return {AUTH_ENV: f"{self.user}:{self.password}"}

    @classmethod
    def take_from_env(cls) -> Credentials | None:
        """The credentials the launcher put in this process's environment, removed from it, so that
        a process this one starts (a viewer, a tool) does not inherit them; None when there are none."""
        value = os.environ.pop(AUTH_ENV, None)
        if not value:
            return None
        user, _, password = value.partition(":")
        return cls(user, password)


#: how long a client keeps trying its router before it gives up (ms)
CONNECT_TIMEOUT_MS = 10_000


def _config(mode: str, listen: list[str], connect: list[str], config_file: Path | None,
            auth: Credentials | None = None, dictionary: Path | None = None, tls: TlsFiles | None = None,
            acl: dict | None = None, connect_timeout_ms: int = CONNECT_TIMEOUT_MS) -> zenoh.Config:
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
            conf.insert_json5("connect/timeout_ms", str(int(connect_timeout_ms)))
        # Lossless scan streams: a slow subscriber makes the publisher wait
        # (flow control bounds how far ahead the simulator runs).
    except Exception as exc:  # zenoh raises its own ZError
        raise BusError("cannot build the Zenoh configuration", [str(exc)]) from None
    try:
        # user/password: what this session presents when it connects (a client to
        # its router, a router to the routers of bus.connect); the dictionary:
        # whom a router accepts. These overwrite any of bus.zenoh_config.
        if auth is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(auth.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(auth.password))
        if dictionary is not None:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary)))
    except Exception:  # its message could quote the password: say only where
        raise BusError("cannot set transport/auth/usrpwd in the Zenoh configuration",
                       ["is bus.zenoh_config a Zenoh 1.x configuration?"]) from None
    if tls is not None:  # every tls/ link: this host's certificate, and only the session CA's peers
        tls.insert_into(conf)
    if acl is not None:  # framework/acl.py: deny by default, each host its role's keys
        try:
            conf.insert_json5("access_control", json.dumps(acl))
        except Exception as exc:
            raise BusError("cannot set access_control in the Zenoh configuration", [str(exc)]) from None
    return conf


@dataclass
class Received:
    """One sample as the bus hands it over: plain Python values only."""

    key: str
    payload: bytes
    encoding: str


#: the buses a session may run on (``bus.transport``): Zenoh (this module) and ZeroMQ (framework/bus_zmq.py)
TRANSPORTS = ("zenoh", "zeromq")


class Bus:
    """A process's single connection to the bus: publish, subscribe, query, serve queries, liveliness.

    :meth:`router` and :meth:`client` open one on the session's transport: a :class:`ZenohBus`, or a
    :class:`~irmap.framework.bus_zmq.ZmqBus`. Both deliver every sample to every matching subscriber,
    in order, and run callbacks on threads of their own.
    """

    transport = ""
    label = ""

    @staticmethod
    def router(listen: list[str], connect: list[str] = (), config_file: Path | None = None,
               auth: Credentials | None = None, tls: TlsFiles | None = None, acl: dict | None = None,
               *, transport: str = "zenoh", encrypt: bool = False) -> Bus:
        """The session's router (Zenoh) or proxy (ZeroMQ), and this process's connection to it; ``encrypt``:
        ZeroMQ's CURVE (a session with an endpoint off loopback; Zenoh encrypts with tls/ endpoints)."""
        if transport == "zeromq":
            from irmap.framework.bus_zmq import ZmqBus

            extra = [what for what, v in (("bus.connect", connect), ("bus.zenoh_config", config_file),
                                          ("bus.tls", tls), ("access control", acl)) if v]
            if extra:
                raise BusError(f"the zeromq transport has no {', '.join(extra)}",
                               ["they are Zenoh's (docs/interop.md, ZeroMQ): use transport zenoh, or drop them"])
            return ZmqBus.open_router(list(listen), auth, encrypt)
        _transport(transport)
        return ZenohBus.open_router(listen, connect, config_file, auth, tls, acl)

    @staticmethod
    def client(connect: list[str], config_file: Path | None = None, auth: Credentials | None = None,
               *, auth_from_env: bool = False, tls: TlsFiles | None = None,
               connect_timeout_ms: int = CONNECT_TIMEOUT_MS, transport: str = "zenoh", encrypt: bool = False) -> Bus:
        """A client of ``connect``, presenting ``auth`` (or, with ``auth_from_env``, what the launcher
        put in this process's environment: see :meth:`Credentials.take_from_env`) and, on ``tls/``
        links, ``tls``'s certificate; it gives up (BusError) when no router has taken it within
        ``connect_timeout_ms``."""
        if auth_from_env:
            auth = Credentials.take_from_env()
        hints = ["is the session still running? Its router accepts only clients with the session's "
                 "credentials (docs/protocol.md, Authentication)" + ("" if auth else ": none were given")]
        if transport == "zeromq":
            from irmap.framework.bus_zmq import ZmqBus

            return ZmqBus.open_client(list(connect), auth, encrypt, hints, connect_timeout_ms)
        _transport(transport)
        if any(ep.startswith("tls/") for ep in connect):
            hints.append("its tls/ links accept only a certificate of the session CA (bus.tls, irmap certs init)"
                         + ("" if tls else ": none was given"))
        return ZenohBus(_config("client", [], list(connect), config_file, auth, tls=tls,
                                connect_timeout_ms=connect_timeout_ms),
                        f"client of {', '.join(connect)}", hints)

    def publish(self, key: str, payload: bytes, encoding: str, *, lossless: bool = True) -> None:
        raise NotImplementedError

    def subscribe(self, key: str, callback: Callable[[Received], None]) -> object:
        raise NotImplementedError

    def serve(self, key: str, handler: Callable[[str, bytes], list[tuple[str, bytes, str]]]) -> object:
        raise NotImplementedError

    def query(self, key: str, payload: bytes | None = None, timeout: float = 5.0, *,
              every_reply: bool = False) -> list[Received]:
        raise NotImplementedError

    def declare_token(self, key: str) -> object:
        raise NotImplementedError

    def alive(self, pattern: str, timeout: float = 2.0) -> list[str]:
        raise NotImplementedError

    def watch(self, pattern: str, callback: Callable[[str, bool], None]) -> object:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _transport(name: str) -> None:
    if name not in TRANSPORTS:
        raise BusError(f"unknown bus transport {name!r}", [f"bus.transport is one of {', '.join(TRANSPORTS)}"])


class ZenohBus(Bus):
    """One Zenoh session: the process's single connection to the bus."""

    transport = "zenoh"

    def __init__(self, conf: zenoh.Config, label: str, hints: list[str] = ()):
        try:
            self._session = zenoh.open(conf)
        except Exception as exc:
            raise BusError(f"cannot open the Zenoh session ({label})", [str(exc), *hints]) from None
        self.label = label
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._keep: list[object] = []
        self._lock = threading.Lock()
        self._closed = False

    @classmethod
    def open_router(cls, listen: list[str], connect: list[str] = (), config_file: Path | None = None,
                    auth: Credentials | None = None, tls: TlsFiles | None = None, acl: dict | None = None) -> ZenohBus:
        """A router; with ``auth`` it accepts only sessions that present it, and presents it to ``connect``;
        with ``tls`` its ``tls/`` links verify both ends against the session CA (framework/tls.py)."""
        label = f"router on {', '.join(listen)}"
        if auth is None:
            return cls(_config("router", list(listen), list(connect), config_file, tls=tls, acl=acl), label)
        # Zenoh takes the accepted users from a file only. It reads it once, while
        # the session opens: the file lives in a private temporary folder (0700,
        # the file 0600) for that long, and never in the output folder.
        with tempfile.TemporaryDirectory(prefix="irmap-auth-") as tmp:
            dictionary = Path(tmp) / "usrpwd"
            fd = os.open(dictionary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(f"{auth.user}:{auth.password}\n")
            return cls(_config("router", list(listen), list(connect), config_file, auth, dictionary, tls, acl), label,
                       ["bus.connect: do those routers belong to this session, with its credentials?"]
                       if connect else [])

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
            # one publisher per key and congestion mode: a heartbeat's repeat must not block where the first did
            pub = self._publishers.get((key, lossless))
            if pub is None:
                cc = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
                pub = self._call("publishing on", key, self._session.declare_publisher, key, congestion_control=cc)
                self._publishers[(key, lossless)] = pub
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

    def query(self, key: str, payload: bytes | None = None, timeout: float = 5.0, *,
              every_reply: bool = False) -> list[Received]:
        """Ask every queryable under ``key``; errors come back as ``encoding='error'``.

        ``every_reply``: keep every reply, in the order received (a replay answers many on one
        key, which Zenoh's default consolidation would reduce to the latest).
        """
        out = []
        kw = {"consolidation": zenoh.ConsolidationMode.NONE} if every_reply else {}
        for reply in self._call("querying", key, self._session.get, key, payload=payload, timeout=timeout, **kw):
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
