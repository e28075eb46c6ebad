"""The bus over ZeroMQ (``bus: {transport: zeromq}``): the same five verbs as Zenoh's, through a proxy.

Topology (docs/protocol.md, section 1b): the launcher holds the *proxy*, three
sockets on three consecutive ports of each endpoint ``tcp/HOST:PORT`` it listens on:

* ``PORT``: an XSUB socket, to which every process's PUB connects;
* ``PORT + 1``: an XPUB socket, to which every process's SUB connects;
* ``PORT + 2``: a ROUTER socket, to which every process's DEALER connects: queries
  and their replies, queryables, liveliness tokens and their watchers, and a
  heartbeat (the ROUTER/DEALER pattern).

Publications are frames ``[key, encoding, payload]``. The proxy's XSUB subscribes
to everything, so its XPUB does the filtering: a subscription is in force once the
proxy's XPUB has it, which a node checks before :meth:`ZmqBus.subscribe` returns
(it sends itself a probe through the proxy, on a prefix subscribed after the
subscription's own). A token declared after a subscription therefore still
means "subscribed", as on Zenoh. Every high-water mark is 0 (no limit): nothing
is dropped by ZeroMQ, and the protocol's own flow control (docs/protocol.md,
section 7) bounds what is in flight.

Security (:class:`Security`): a session whose endpoints are all loopback authenticates
with ZeroMQ's PLAIN mechanism (the session's user and password, as Zenoh's usrpwd on
``tcp/``: nothing leaves the machine). A session with an endpoint off loopback is
encrypted and authenticated with CURVE (ZeroMQ's RFC 26), every proxy socket a CURVE
server and every node's a client, with keys derived from the session's
:class:`~irmap.framework.bus.Credentials`, so the launcher hands them out exactly as for
Zenoh. Either way the proxy's ZAP handler lets in only the session's credentials.
Access control by key expression is Zenoh's and has no counterpart here (docs/interop.md).
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import queue
import secrets
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import zmq
import zmq.auth.thread
from zmq.utils import z85
from zmq.utils.monitor import recv_monitor_message

from irmap.framework import keyexpr
from irmap.framework.bus import Bus, Credentials, Received
from irmap.framework.errors import BusError, IrmapError

log = logging.getLogger(__name__)

#: how often a node pings the proxy (s); the proxy answers each ping
PING_S = 0.25
#: a client the proxy has heard nothing from for this long is gone, its connection open or not (a stopped
#: process): Zenoh's default lease (s)
LEASE_S = 10.0
#: a node that has heard no answer for this long takes the proxy for gone: its watchers see every token vanish (s);
#: a lease, as a Zenoh client's, so that a cut shorter than it (a robot's Wi-Fi) ends nothing
PROXY_LOST_S = LEASE_S
#: how often a probe is sent again while a subscription is being put in force (s)
PROBE_EVERY_S = 0.02
#: how long :meth:`ZmqBus.subscribe` waits for the proxy to put a subscription in force (s)
SUBSCRIBE_TIMEOUT_S = 10.0
#: the key prefix of a node's probes: a verbatim chunk, so that no subscriber's wildcard takes them
PROBE_PREFIX = "@zmq/"
#: the ports of one proxy endpoint, in order from its PORT: publications in, publications out, control
PORT_SPAN = 3
#: threads that answer the queries a node serves (a handler may ask a query of its own meanwhile)
QUERY_WORKERS = 4


def zmq_endpoints(endpoint: str) -> tuple[str, str, str]:
    """``tcp/HOST:PORT`` -> the ZeroMQ addresses of the proxy's XSUB, XPUB and ROUTER sockets."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or not host or not port.isdigit():
        raise BusError(f"{endpoint!r} is not a ZeroMQ endpoint of irmap's",
                       ["the zeromq transport takes tcp/HOST:PORT (PORT, PORT+1 and PORT+2 are its sockets)"])
    base = int(port)
    return tuple(f"tcp://{host}:{base + i}" for i in range(PORT_SPAN))  # type: ignore[return-value]


@dataclass(frozen=True)
class CurveKeys:
    """The CURVE key pairs (Z85) of one session, derived from its credentials: the proxy's and the nodes'."""

    server_public: bytes
    server_secret: bytes = field(repr=False)
    client_public: bytes = b""
    client_secret: bytes = field(default=b"", repr=False)

    @classmethod
    def of(cls, auth: Credentials) -> CurveKeys:
        def secret(role: str) -> bytes:
            seed = f"irmap zeromq curve\0{role}\0{auth.user}\0{auth.password}".encode()
            return z85.encode(hashlib.sha256(seed).digest())

        server, client = secret("proxy"), secret("node")
        return cls(zmq.curve_public(server), server, zmq.curve_public(client), client)


class Security:
    """How a session's ZeroMQ links authenticate: none (no credentials), PLAIN (the credentials, in the clear,
    as Zenoh's usrpwd on tcp/: a session whose every endpoint is loopback), or CURVE (keys derived from the
    credentials: encrypted and authenticated, a session with an endpoint off loopback)."""

    def __init__(self, auth: Credentials | None, encrypt: bool):
        if auth is None and encrypt:
            raise BusError("the zeromq transport cannot encrypt without credentials",
                           ["CURVE's keys come from the session's credentials: give them (the launcher does)"])
        self.auth = auth
        self.mechanism = "none" if auth is None else "curve" if encrypt else "plain"
        self.keys = CurveKeys.of(auth) if self.mechanism == "curve" else None

    def server(self, sock: zmq.Socket) -> None:
        if self.mechanism == "curve":
            sock.curve_secretkey = self.keys.server_secret
            sock.curve_publickey = self.keys.server_public
            sock.curve_server = True
        elif self.mechanism == "plain":
            sock.plain_server = True

    def client(self, sock: zmq.Socket) -> None:
        if self.mechanism == "curve":
            sock.curve_serverkey = self.keys.server_public
            sock.curve_publickey = self.keys.client_public
            sock.curve_secretkey = self.keys.client_secret
        elif self.mechanism == "plain":
            sock.plain_username = self.auth.user.encode()
            sock.plain_password = self.auth.password.encode()

    def authenticator(self, ctx: zmq.Context) -> zmq.auth.thread.ThreadAuthenticator | None:
        """The proxy's ZAP handler: only the session's node key (CURVE) or user and password (PLAIN)."""
        if self.mechanism == "none":
            return None
        auth = zmq.auth.thread.ThreadAuthenticator(ctx, log=logging.getLogger(__name__ + ".zap"))
        auth.start()
        auth.log.setLevel(logging.WARNING)  # it logs every connection it lets in at DEBUG
        if self.mechanism == "curve":
            auth.configure_curve_callback("*", credentials_provider=_OnlySessionKey(self.keys.client_public))
        else:
            auth.configure_plain("*", {self.auth.user: self.auth.password})
        return auth


def _prepare(sock: zmq.Socket, ipv6: bool) -> zmq.Socket:
    sock.linger = 0
    sock.sndhwm = 0
    sock.rcvhwm = 0
    # ZMTP heartbeats: a connection silent for a lease (a cut link, a peer gone without a FIN) is closed and
    # made again, instead of holding what is sent to it for as long as TCP retries
    sock.heartbeat_ivl = int(PING_S * 4 * 1000)
    sock.heartbeat_timeout = int(LEASE_S * 1000)
    if ipv6:
        sock.ipv6 = True
    return sock


def _drain(sock: zmq.Socket, handle: Callable[[list[bytes]], None], what: str, most: int = 10_000) -> None:
    """Hand what ``sock`` holds now (``most`` messages at most) to ``handle``; one that fails costs only itself."""
    for _ in range(most):
        try:
            frames = sock.recv_multipart(zmq.NOBLOCK)
        except zmq.Again:
            return
        try:
            handle(frames)
        except Exception:  # a bad message (a key of a thousand chunks, too few frames) costs only itself
            log.warning("zeromq bus dropped %s", what, exc_info=True)


class _Handle:
    """What subscribe/serve/declare_token/watch return: ``undeclare()`` ends it."""

    def __init__(self, undo: Callable[[], None]):
        self._undo, self._done = undo, False

    def undeclare(self) -> None:
        if not self._done:
            self._done = True
            self._undo()


class _OnlySessionKey:
    """The proxy's ZAP credentials provider for CURVE: the session's node key, nothing else."""

    def __init__(self, client_public: bytes):
        self.client_public = client_public

    def callback(self, _domain: str, key: bytes) -> bool:
        return key == self.client_public


# -- the proxy ------------------------------------------------------------------------------------------------------
@dataclass
class _Client:
    serves: Counter = field(default_factory=Counter)
    tokens: Counter = field(default_factory=Counter)
    watches: dict[bytes, str] = field(default_factory=dict)


@dataclass
class _Query:
    asker: bytes
    qid: bytes
    remaining: set[tuple[bytes, str]]
    deadline: float


class ZmqProxy:
    """The launcher's proxy: XSUB -> XPUB in ZeroMQ's own proxy loop (C), and the control ROUTER in a thread."""

    def __init__(self, endpoints: list[str], security: Security):
        self.endpoints = list(endpoints)
        self._ctx = zmq.Context()
        self._auth = security.authenticator(self._ctx)
        addresses = [zmq_endpoints(ep) for ep in endpoints]  # per endpoint: (XSUB, XPUB, ROUTER)
        ipv6 = any(a.startswith("tcp://[") for trio in addresses for a in trio)
        self._xsub = _prepare(self._ctx.socket(zmq.XSUB), ipv6)
        self._xpub = _prepare(self._ctx.socket(zmq.XPUB), ipv6)
        self._router = _prepare(self._ctx.socket(zmq.ROUTER), ipv6)
        self._router.router_handover = True  # a client that reconnects (a cut link) takes its name back at once
        # which client a closed connection was: ZeroMQ's ROUTER_NOTIFY is a draft API that the wheels lack,
        # so the proxy keeps each client's file descriptor (SRCFD) and watches the ROUTER's disconnections
        # and counts the connections whose CURVE handshake failed (not the session's keys)
        self._monitor = self._router.get_monitor_socket(
            zmq.EVENT_DISCONNECTED | zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
            | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)
        self.denied = 0
        self._steer = self._ctx.socket(zmq.PAIR)
        self._steer.bind(f"inproc://irmap-proxy-steer-{id(self)}")
        steered = self._ctx.socket(zmq.PAIR)
        steered.connect(f"inproc://irmap-proxy-steer-{id(self)}")
        self._wake = self._ctx.socket(zmq.PAIR)
        self._wake.bind(f"inproc://irmap-proxy-wake-{id(self)}")
        self._woken = self._ctx.socket(zmq.PAIR)
        self._woken.connect(f"inproc://irmap-proxy-wake-{id(self)}")
        try:
            for sock in (self._xsub, self._xpub, self._router):
                security.server(sock)
            for trio in addresses:  # every endpoint's three addresses: a host reached on several links
                for sock, address in zip((self._xsub, self._xpub, self._router), trio):
                    sock.bind(address)
        except zmq.ZMQError as exc:
            self._close_sockets(steered)
            raise BusError(f"the zeromq proxy cannot listen on {', '.join(endpoints)}", [
                f"{exc} (it needs ports PORT, PORT+1 and PORT+2)", "give bus.listen a free port, or :0"]) from None
        self._xsub.send(b"\x01")  # every publication reaches the proxy; its XPUB filters for the subscribers
        self._clients: dict[bytes, _Client] = {}
        self._fd_of: dict[bytes, int] = {}
        self._ident_at: dict[int, bytes] = {}
        self._stale_fds: Counter = Counter()  # disconnections already acted on (the descriptor was reused first)
        self._alive: Counter = Counter()
        self._rereg_sent: set[bytes] = set()
        self._queries: dict[bytes, _Query] = {}
        self._qids = itertools.count(1)
        self._stop = False
        self._fwd = threading.Thread(target=self._forward, args=(steered,), name="zmq proxy", daemon=True)
        self._fwd.start()
        self._ctl_thread = threading.Thread(target=self._control_loop, name="zmq proxy control", daemon=True)
        self._ctl_thread.start()

    def _forward(self, steered: zmq.Socket) -> None:
        try:
            zmq.proxy_steerable(self._xsub, self._xpub, None, steered)
        except zmq.ZMQError:
            log.debug("zeromq proxy loop ended", exc_info=True)
        finally:
            steered.close(linger=0)

    # the control thread owns the ROUTER: everything below runs in it
    def _send(self, ident: bytes, *frames: bytes) -> None:
        try:
            self._router.send_multipart([ident, *frames])
        except zmq.ZMQError:
            log.debug("zeromq proxy: cannot send to a client", exc_info=True)

    def _control_loop(self) -> None:
        while not self._stop:
            try:
                self._control_until_stopped()
                return
            except Exception:  # the proxy outlives any one bug: the session depends on it
                log.exception("zeromq proxy: the control loop failed; it goes on")

    def _control_until_stopped(self) -> None:
        poller = zmq.Poller()
        for s in (self._router, self._woken, self._monitor):
            poller.register(s, zmq.POLLIN)
        last_seen: dict[bytes, float] = {}
        while not self._stop:
            now = time.monotonic()
            timeout = min([q.deadline for q in self._queries.values()], default=now + 0.5) - now
            events = dict(poller.poll(max(0, int(timeout * 1000)) + 1))
            if self._woken in events:
                break
            if self._monitor in events:  # first: a closed connection is acted on before its descriptor's next owner
                while True:
                    try:
                        event = recv_monitor_message(self._monitor, zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    if event["event"] == zmq.EVENT_DISCONNECTED:
                        self._disconnected(int(event["value"]))
                    else:
                        self.denied += 1
                        if self.denied in (1, 10, 100) or self.denied % 1000 == 0:
                            log.warning("zeromq proxy refused a connection: its handshake failed, not the "
                                        "session's credentials (%d refused)", self.denied)
            if self._router in events:
                for _ in range(1000):
                    try:
                        frames = self._router.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    ident = frames[0].bytes
                    try:
                        if self._on_message(frames[0].get(zmq.SRCFD), [f.bytes for f in frames]):
                            last_seen[ident] = time.monotonic()
                    except Exception:  # a malformed control message costs only itself
                        log.warning("zeromq proxy dropped a malformed control message from %r", ident, exc_info=True)
            now = time.monotonic()
            for pqid, q in list(self._queries.items()):
                if q.deadline <= now:
                    self._finish(pqid)
            for ident, seen in list(last_seen.items()):
                if now - seen > LEASE_S:
                    del last_seen[ident]
                    if ident in self._clients:
                        log.warning("zeromq proxy: client %r silent for %g s: dropped", ident, LEASE_S)
                        self._drop(ident)

    def _on_message(self, fd: int, frames: list[bytes]) -> bool:
        """One control message, read from descriptor ``fd``; whether its sender is a client the proxy holds."""
        ident, verb = frames[0], frames[1] if len(frames) > 1 else b""
        known = ident in self._clients or verb == b"HELLO"
        if known:  # a dropped client's last messages must not claim its descriptor's next owner
            self._connected(ident, fd)
        self._on_control(frames)
        return known

    def _connected(self, ident: bytes, fd: int) -> None:
        if self._fd_of.get(ident) == fd:
            return
        prev = self._ident_at.get(fd)
        if prev is not None and prev != ident:  # its descriptor was closed and reused before we heard
            self._drop(prev)
            self._stale_fds[fd] += 1
        old_fd = self._fd_of.get(ident)
        if old_fd is not None and self._ident_at.get(old_fd) == ident:
            del self._ident_at[old_fd]
        self._fd_of[ident] = fd
        self._ident_at[fd] = ident

    def _disconnected(self, fd: int) -> None:
        if self._stale_fds[fd] > 0:
            self._stale_fds[fd] -= 1
            return
        ident = self._ident_at.pop(fd, None)
        if ident is not None:
            self._fd_of.pop(ident, None)
            self._drop(ident)

    def _on_control(self, frames: list[bytes]) -> None:
        ident, verb, args = frames[0], frames[1], frames[2:]
        if verb == b"HELLO":
            self._rereg_sent.discard(ident)
            if ident in self._clients:  # a client declaring everything again: its old state goes first
                self._drop(ident)
            self._clients[ident] = _Client()
            return
        client = self._clients.get(ident)
        if client is None:  # not (or no longer) known: it must say HELLO and all it had declared again
            if ident not in self._rereg_sent:  # once: its HELLO answers every message it sent meanwhile
                self._rereg_sent.add(ident)
                self._send(ident, b"REREG")
            if verb == b"SYNC":  # what it waits for comes after its declarations, which it now sends again
                self._send(ident, b"F", args[0])
            return
        if verb == b"PING":
            self._send(ident, b"PONG")
        elif verb == b"BYE":
            self._drop(ident)
        elif verb == b"SERVE":
            client.serves[args[0].decode()] += 1
        elif verb == b"UNSERVE":
            pattern = args[0].decode()
            client.serves[pattern] -= 1
            if client.serves[pattern] <= 0:
                del client.serves[pattern]
        elif verb == b"TOKEN":
            key = args[0].decode()
            client.tokens[key] += 1
            self._token(key, +1)
        elif verb == b"UNTOKEN":
            key = args[0].decode()
            if client.tokens[key] > 0:
                client.tokens[key] -= 1
                self._token(key, -1)
        elif verb == b"WATCH":
            wid, pattern = args[0], args[1].decode()
            client.watches[wid] = pattern
            for key in sorted(self._alive):  # history: the tokens alive now, first
                if keyexpr.intersects(pattern, key):
                    self._send(ident, b"LIVE", wid, key.encode(), b"1")
        elif verb == b"UNWATCH":
            client.watches.pop(args[0], None)
        elif verb == b"SYNC":  # everything this client said before is in force
            self._send(ident, b"F", args[0])
        elif verb == b"ALIVE":
            qid, pattern = args[0], args[1].decode()
            keys = [k.encode() for k in sorted(self._alive) if keyexpr.intersects(pattern, k)]
            self._send(ident, b"ALIVE_R", qid, *keys)
        elif verb == b"QUERY":
            self._query(ident, *args)
        elif verb in (b"R", b"E"):
            q = self._queries.get(args[0])
            if q is not None:
                self._send(q.asker, verb, q.qid, *args[1:])
        elif verb == b"F":
            q = self._queries.get(args[0])
            if q is not None:
                q.remaining.discard((ident, args[1].decode()))
                if not q.remaining:
                    self._finish(args[0])
        else:
            log.warning("zeromq proxy: unknown control verb %r", verb[:32])

    def _query(self, asker: bytes, qid: bytes, key_b: bytes, payload: bytes, timeout_ms: bytes) -> None:
        key = key_b.decode()
        targets = {(ident, pattern) for ident, c in self._clients.items() for pattern in c.serves
                   if keyexpr.intersects(pattern, key)}
        if not targets:
            self._send(asker, b"F", qid)
            return
        pqid = str(next(self._qids)).encode()
        self._queries[pqid] = _Query(asker, qid, targets, time.monotonic() + int(timeout_ms) / 1000)
        for ident, pattern in sorted(targets):
            self._send(ident, b"Q", pqid, pattern.encode(), key_b, payload)

    def _finish(self, pqid: bytes) -> None:
        q = self._queries.pop(pqid, None)
        if q is not None:
            self._send(q.asker, b"F", q.qid)

    def _token(self, key: str, delta: int) -> None:
        before = self._alive[key]
        after = before + delta
        self._alive[key] = after
        if after <= 0:
            del self._alive[key]
        if (before > 0) != (after > 0):  # the first token on the key, or the last gone: watchers are told
            flag = b"1" if delta > 0 else b"0"
            for ident, c in list(self._clients.items()):
                for wid, pattern in c.watches.items():
                    if keyexpr.intersects(pattern, key):
                        self._send(ident, b"LIVE", wid, key.encode(), flag)

    def _drop(self, ident: bytes) -> None:
        client = self._clients.pop(ident, None)
        if client is None:
            return
        for key, n in client.tokens.items():
            for _ in range(n):
                self._token(key, -1)
        for pqid, q in list(self._queries.items()):
            if q.asker == ident:
                del self._queries[pqid]
                continue
            q.remaining = {t for t in q.remaining if t[0] != ident}
            if not q.remaining:
                self._finish(pqid)

    def close(self) -> None:
        if self._stop:
            return
        self._stop = True
        try:
            self._wake.send(b"x")
            self._steer.send(b"TERMINATE")
        except zmq.ZMQError:
            pass
        self._ctl_thread.join(timeout=5)
        self._fwd.join(timeout=5)
        self._close_sockets()

    def _close_sockets(self, *more: zmq.Socket) -> None:
        for s in (self._xsub, self._xpub, self._monitor, self._router, self._steer, self._wake, self._woken, *more):
            s.close(linger=0)
        if self._auth is not None:
            self._auth.stop()
        self._ctx.term()


# -- a node's side --------------------------------------------------------------------------------------------------
@dataclass
class _Pending:
    key: str
    replies: list[Received] = field(default_factory=list)
    keys: list[str] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)


class ZmqBus(Bus):
    """One process's connection to a session's ZeroMQ proxy: a PUB, a SUB and a DEALER, and one I/O thread.

    Callbacks of subscriptions and watches run in one dispatcher thread, in the order
    received; query handlers run on a small pool, so that a handler may ask a query.
    """

    transport = "zeromq"

    def __init__(self, connect: list[str], security: Security, label: str, hints: list[str] = (),
                 connect_timeout_ms: int = 10_000, proxy: ZmqProxy | None = None):
        if not connect:
            raise BusError(f"cannot open the ZeroMQ session ({label})", ["no endpoint to connect to"])
        pub_in, pub_out, ctl = zmq_endpoints(connect[0])
        self.label = label
        self._proxy = proxy
        self._id = secrets.token_hex(8)
        self._ctx = zmq.Context()
        ipv6 = pub_in.startswith("tcp://[")
        self._pub = _prepare(self._ctx.socket(zmq.PUB), ipv6)
        self._sub = _prepare(self._ctx.socket(zmq.SUB), ipv6)
        self._ctl = _prepare(self._ctx.socket(zmq.DEALER), ipv6)
        self._ctl.routing_id = self._id.encode()
        self._ctl.immediate = True  # no queue for a proxy not yet connected: the io thread's backlog holds it
        for sock, address in ((self._pub, pub_in), (self._sub, pub_out), (self._ctl, ctl)):
            security.client(sock)
            sock.connect(address)
        self._pipe_in = self._ctx.socket(zmq.PULL)
        self._pipe_in.bind(f"inproc://irmap-bus-{self._id}")
        self._pipe_out = self._ctx.socket(zmq.PUSH)
        self._pipe_out.connect(f"inproc://irmap-bus-{self._id}")
        self._pub_lock = threading.Lock()
        self._pipe_lock = threading.Lock()
        self._lock = threading.Lock()
        self._subs: list[tuple[str, Callable[[Received], None]]] = []
        self._serves: dict[str, list[Callable]] = {}
        self._tokens: Counter = Counter()
        self._watches: dict[bytes, tuple[str, Callable[[str, bool], None], set[str]]] = {}
        self._pending: dict[bytes, _Pending] = {}
        self._probes: dict[str, threading.Event] = {}
        self._ids = itertools.count(1)
        self._closed = False
        self._last_pong = time.monotonic()
        self._proxy_lost = False
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._workers = ThreadPoolExecutor(QUERY_WORKERS, thread_name_prefix="zmq query")
        self._io = threading.Thread(target=self._io_loop, name="zmq bus", daemon=True)
        self._dispatcher = threading.Thread(target=self._dispatch_loop, name="zmq callbacks", daemon=True)
        self._io.start()
        self._dispatcher.start()
        # in force once a probe of ours came back through the proxy: our PUB has its subscription, it has ours
        if not self._probe(connect_timeout_ms / 1000):
            self.close()
            raise BusError(f"cannot open the ZeroMQ session ({label})",
                           [f"the proxy did not answer within {connect_timeout_ms / 1000:g} s", *hints])

    @classmethod
    def open_router(cls, listen: list[str], auth: Credentials | None, encrypt: bool) -> ZmqBus:
        if not listen:
            raise BusError("the zeromq proxy has no endpoint to listen on", ["give bus.listen one: tcp/127.0.0.1:0"])
        security = Security(auth, encrypt)
        proxy = ZmqProxy(listen, security)
        connect = [listen[0].replace("0.0.0.0", "127.0.0.1")]
        try:
            return cls(connect, security, f"zeromq proxy on {', '.join(listen)}", proxy=proxy)
        except BaseException:
            proxy.close()
            raise

    @classmethod
    def open_client(cls, connect: list[str], auth: Credentials | None, encrypt: bool, hints: list[str],
                    connect_timeout_ms: int) -> ZmqBus:
        return cls(list(connect), Security(auth, encrypt), f"zeromq client of {', '.join(connect)}", hints,
                   connect_timeout_ms)

    @property
    def denied(self) -> int:
        """Connections the proxy refused for a wrong key (0 unless this bus holds the proxy)."""
        return self._proxy.denied if self._proxy is not None else 0

    # -- plumbing -------------------------------------------------------------------------------------------------
    def _to_io(self, *frames: bytes) -> None:
        with self._pipe_lock:
            if not self._pipe_out.closed and (not self._closed or frames[0] == b"X"):
                self._pipe_out.send_multipart(list(frames))

    def _send_ctl(self, *frames: bytes) -> None:
        self._to_io(b"C", *frames)

    def _io_loop(self) -> None:
        poller = zmq.Poller()
        for s in (self._sub, self._ctl, self._pipe_in):
            poller.register(s, zmq.POLLIN)
        # A DEALER with no connected proxy (not yet, or its handshake refused) would block a send: what the
        # io thread says waits here, in order, until the proxy takes it; pings are not kept
        backlog: deque[list[bytes]] = deque([[b"HELLO"]])  # before anything else this process says

        def flush() -> None:
            while backlog:
                try:
                    self._ctl.send_multipart(backlog[0], zmq.NOBLOCK)
                except zmq.Again:
                    return
                backlog.popleft()

        flush()
        last_ping = time.monotonic()
        while True:
            events = dict(poller.poll(int(PING_S * 1000 / 2)))
            now = time.monotonic()
            flush()
            if now - last_ping >= PING_S:
                if not backlog:
                    try:
                        self._ctl.send_multipart([b"PING"], zmq.NOBLOCK)
                    except zmq.Again:
                        pass
                last_ping = now
            if not self._proxy_lost and now - self._last_pong > PROXY_LOST_S:
                self._lost_proxy()
            if self._pipe_in in events:
                while True:
                    try:
                        frames = self._pipe_in.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    op = frames[0]
                    if op == b"X":
                        return
                    if op == b"C":
                        backlog.append(frames[1:])
                        flush()
                    elif op == b"S":
                        self._sub.subscribe(frames[1])
                    elif op == b"U":
                        self._sub.unsubscribe(frames[1])
            if self._sub in events:
                _drain(self._sub, self._on_publication, "a publication it could not route")
            if self._ctl in events:
                _drain(self._ctl, self._on_control, "a malformed control message")

    def _on_publication(self, frames: list[bytes]) -> None:
        if len(frames) != 3:
            log.warning("zeromq bus dropped a publication of %d frames (expected key, encoding, payload)", len(frames))
            return
        try:
            key = frames[0].decode()
            encoding = frames[1].decode()
        except UnicodeDecodeError:
            log.warning("zeromq bus dropped a publication whose key or encoding is not UTF-8")
            return
        if key.startswith(PROBE_PREFIX):
            ev = self._probes.get(key)
            if ev is not None:
                ev.set()
            return
        with self._lock:
            subs = list(self._subs)
        sample = None
        for pattern, cb in subs:
            if keyexpr.intersects(pattern, key):
                sample = sample or Received(key, frames[2], encoding)
                self._inbox.put((cb, (sample,)))

    def _on_control(self, frames: list[bytes]) -> None:
        verb, args = frames[0], frames[1:]
        if verb == b"PONG":
            self._last_pong = time.monotonic()
            if self._proxy_lost:
                self._proxy_lost = False
                log.info("%s: the proxy answers again", self.label)
                with self._lock:
                    watches = [(wid, w[0]) for wid, w in self._watches.items()]
                for wid, pattern in watches:  # their history again: the tokens alive now come back
                    self._send_ctl(b"WATCH", wid, pattern.encode())
        elif verb == b"REREG":
            log.info("%s: the proxy no longer knew this process: declaring its queryables, tokens and watches again",
                     self.label)
            self._reregister()
        elif verb == b"Q":
            self._workers.submit(self._answer, args[0], args[1].decode(), args[2].decode(), args[3])
        elif verb in (b"R", b"E", b"F", b"ALIVE_R"):
            p = self._pending.get(args[0])
            if p is None:
                return
            if verb == b"R":
                p.replies.append(Received(args[1].decode(), args[3], args[2].decode()))
            elif verb == b"E":
                p.replies.append(Received(p.key, args[1], "error"))
            elif verb == b"ALIVE_R":
                p.keys = [k.decode() for k in args[1:]]
                p.done.set()
            else:
                p.done.set()
        elif verb == b"LIVE":
            w = self._watches.get(args[0])
            if w is None:
                return
            key, up = args[1].decode(), args[2] == b"1"
            (w[2].add if up else w[2].discard)(key)
            self._inbox.put((w[1], (key, up)))

    def _lost_proxy(self) -> None:
        self._proxy_lost = True
        log.warning("%s: no answer from the proxy for %g s: its tokens count as gone", self.label, PROXY_LOST_S)
        for _pattern, cb, alive in list(self._watches.values()):
            for key in sorted(alive):
                self._inbox.put((cb, (key, False)))
            alive.clear()

    def _reregister(self) -> None:
        with self._lock:
            serves = [p for p, hs in self._serves.items() for _ in hs]
            tokens = list(self._tokens.elements())
            watches = [(wid, w[0]) for wid, w in self._watches.items()]
        self._send_ctl(b"HELLO")
        for p in serves:
            self._send_ctl(b"SERVE", p.encode())
        for k in tokens:
            self._send_ctl(b"TOKEN", k.encode())
        for wid, p in watches:
            self._send_ctl(b"WATCH", wid, p.encode())

    def _ask(self, verb: bytes, key: str, timeout: float, *args: bytes) -> tuple[_Pending, bool]:
        """Send ``verb, qid, *args`` to the proxy and wait up to ``timeout`` for its answer to that qid (``F`` or
        ``ALIVE_R``): what came, and whether it ended."""
        qid = str(next(self._ids)).encode()
        p = self._pending[qid] = _Pending(key)
        self._send_ctl(verb, qid, *args)
        ok = p.done.wait(timeout)
        self._pending.pop(qid, None)
        return p, ok

    def _sync(self, what: str) -> None:
        """Return once the proxy has acted on everything this process told it before (one round trip)."""
        _, ok = self._ask(b"SYNC", what, SUBSCRIBE_TIMEOUT_S)
        if not ok and not self._closed:
            raise BusError(f"{what} failed", [f"the proxy did not confirm it within {SUBSCRIBE_TIMEOUT_S:g} s: "
                                              "is the session running?"])

    def _dispatch_loop(self) -> None:
        while True:
            item = self._inbox.get()
            if item is None:
                return
            cb, args = item
            try:
                cb(*args)
            except Exception:  # a callback's bug must not stop the others
                log.exception("bus callback failed")

    def _probe(self, timeout: float) -> bool:
        """Send ourselves probes through the proxy on a fresh prefix until one comes back (or ``timeout``)."""
        key = f"{PROBE_PREFIX}{self._id}/{next(self._ids)}"
        ev = self._probes[key] = threading.Event()
        self._to_io(b"S", key.encode())
        deadline = time.monotonic() + timeout
        try:
            while not self._closed:
                with self._pub_lock:
                    if self._closed:
                        return False
                    self._pub.send_multipart([key.encode(), b"", b""])
                if ev.wait(PROBE_EVERY_S):
                    return True
                if time.monotonic() > deadline:
                    return False
            return False
        finally:
            self._probes.pop(key, None)
            self._to_io(b"U", key.encode())

    # -- the five verbs -------------------------------------------------------------------------------------------
    def publish(self, key: str, payload: bytes, encoding: str, *, lossless: bool = True) -> None:
        """Put one sample (ZeroMQ's queues have no limit here: ``lossless`` or not, nothing is dropped)."""
        with self._pub_lock:
            if self._closed:
                raise BusError(f"publishing on {key!r} failed", ["the bus is closed"])
            self._pub.send_multipart([key.encode(), encoding.encode(), payload], copy=len(payload) < 65536)

    def subscribe(self, key: str, callback: Callable[[Received], None]) -> object:
        entry = (key, callback)
        with self._lock:
            self._subs.append(entry)
        prefix = keyexpr.literal_prefix(key).encode()
        self._to_io(b"S", prefix)

        def undo() -> None:
            with self._lock:
                if entry in self._subs:
                    self._subs.remove(entry)
            self._to_io(b"U", prefix)

        if not self._probe(SUBSCRIBE_TIMEOUT_S):
            undo()
            raise BusError(f"subscribing to {key!r} failed",
                           [f"the proxy did not confirm it within {SUBSCRIBE_TIMEOUT_S:g} s: is the session running?"])

        return _Handle(undo)

    def serve(self, key: str, handler: Callable[[str, bytes], list[tuple[str, bytes, str]]]) -> object:
        with self._lock:
            self._serves.setdefault(key, []).append(handler)
        self._send_ctl(b"SERVE", key.encode())
        self._sync(f"serving {key!r}")  # a query asked after this returns reaches the handler

        def undo() -> None:
            with self._lock:
                hs = self._serves.get(key, [])
                if handler in hs:
                    hs.remove(handler)
                if not hs:
                    self._serves.pop(key, None)
            self._send_ctl(b"UNSERVE", key.encode())

        return _Handle(undo)

    def _answer(self, fwd: bytes, pattern: str, key: str, payload: bytes) -> None:
        with self._lock:
            handlers = list(self._serves.get(pattern, []))
        try:
            for handler in handlers:
                try:
                    for reply_key, reply, encoding in handler(key, payload):
                        self._send_ctl(b"R", fwd, reply_key.encode(), encoding.encode(), reply)
                except IrmapError as exc:  # a refusal the asker caused: one line
                    log.warning("query on %s refused: %s", pattern, str(exc).splitlines()[0])
                    self._send_ctl(b"E", fwd, str(exc).encode())
                except Exception as exc:  # a handler's bug must not kill the node
                    log.exception("query handler for %s failed", pattern)
                    self._send_ctl(b"E", fwd, str(exc).encode())
        finally:
            self._send_ctl(b"F", fwd, pattern.encode())

    def query(self, key: str, payload: bytes | None = None, timeout: float = 5.0, *,
              every_reply: bool = False) -> list[Received]:
        """Ask every queryable under ``key``; without ``every_reply`` only the last reply per key is kept
        (Zenoh's default consolidation), in the order the keys first answered."""
        if self._closed:
            raise BusError(f"querying {key!r} failed", ["the bus is closed"])
        p, _ = self._ask(b"QUERY", key, timeout + 1.0, key.encode(), payload or b"", str(int(timeout * 1000)).encode())
        replies = list(p.replies)
        if every_reply:
            return replies
        last: dict[str, Received] = {}
        errors = []
        for r in replies:
            if r.encoding == "error":
                errors.append(r)
            else:
                last.pop(r.key, None)
                last[r.key] = r
        return [*last.values(), *errors]

    def declare_token(self, key: str) -> object:
        with self._lock:
            self._tokens[key] += 1
        self._send_ctl(b"TOKEN", key.encode())
        self._sync(f"declaring a token on {key!r}")

        def undo() -> None:
            with self._lock:
                self._tokens[key] -= 1
            self._send_ctl(b"UNTOKEN", key.encode())

        return _Handle(undo)

    def alive(self, pattern: str, timeout: float = 2.0) -> list[str]:
        p, _ = self._ask(b"ALIVE", pattern, timeout, pattern.encode())
        return sorted(p.keys)

    def watch(self, pattern: str, callback: Callable[[str, bool], None]) -> object:
        wid = str(next(self._ids)).encode()
        with self._lock:
            self._watches[wid] = (pattern, callback, set())
        self._send_ctl(b"WATCH", wid, pattern.encode())
        self._sync(f"watching {pattern!r}")  # the tokens alive now are queued for the callback first

        def undo() -> None:
            with self._lock:
                self._watches.pop(wid, None)
            self._send_ctl(b"UNWATCH", wid)

        return _Handle(undo)

    def close(self) -> None:
        if self._closed:
            return
        self._send_ctl(b"BYE")
        with self._pub_lock:
            self._closed = True
        self._to_io(b"X")
        for p in list(self._pending.values()):  # nobody waits for an answer that cannot come
            p.done.set()
        for ev in list(self._probes.values()):
            ev.set()
        self._io.join(timeout=5)
        self._inbox.put(None)
        if threading.current_thread() is not self._dispatcher:
            self._dispatcher.join(timeout=5)
        self._workers.shutdown(wait=False, cancel_futures=True)
        if self._io.is_alive():  # its sockets are still in use: leave them to the process's end, never crash
            log.warning("%s: the bus thread did not stop; its sockets are left open", self.label)
            return
        with self._pipe_lock, self._pub_lock:  # a worker still answering finds the bus closed, not a closed socket
            for s in (self._pub, self._sub, self._pipe_in, self._pipe_out):
                s.close(linger=0)
        self._ctl.close(linger=200)  # the BYE goes out: the proxy drops this process's tokens at once
        self._ctx.term()
        if self._proxy is not None:
            self._proxy.close()
