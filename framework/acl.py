"""Access control of a distributed session, deny by default: what each host may send, from the manifest.

The base host's router enforces Zenoh's ``access_control`` with these rules
(docs/distributed.md lists them). A host is known by its TLS certificate's
common name, its host name (``irmap certs init`` writes it), so the rules hold
only for links that are TLS with mutual authentication. What a host may *send*
(put, reply, declare a subscriber, a queryable or a liveliness token, query) is
restricted to its role's keys and its own nodes' names; what reaches it is not
(the router delivers to a host what it subscribed to, and it could subscribe only
to its role's keys). The base host, which runs the router, the grid, the logger
and the CLI's swaps and map queries, may send anything. What the router refuses
is counted by :class:`DenialAudit`, logged and written to ``metrics.json``
(``bus.denied``).
"""

from __future__ import annotations

import os
import re
import sys
import threading
from typing import Any, Callable

from irmap.framework.messages import ROOT

#: every message kind Zenoh 1.x access control knows
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query"]


#: the verbatim chunks irmap's keys use: ``**`` never matches one (Zenoh 1.x), so "everything" lists them
VERBATIM = ("@host", "@node", "@status", "@replay")


def every_key(session: str) -> list[str]:
    """Every key of a session: ``irmap/<session>/**`` and each verbatim-chunk subtree."""
    return [f"{ROOT}/{session}/**", *(f"{ROOT}/{session}/{v}/**" for v in VERBATIM)]


def _keys(session: str, *parts: str) -> list[str]:
    return [f"{ROOT}/{session}/{p}" for p in parts]


def host_rules(session: str, role: str, nodes: list[str], streams: list[str] = ()) -> dict[str, list[str]]:
    """message kind -> the key expressions a host of ``role`` running ``nodes`` may send it on; ``streams``:
    ``<robot>/<learner>`` of the learner streams its nodes publish under another name than their own (a
    learner's ``learner``, which nodes of several robots share: each may put its own robot's only)."""
    own = lambda *templates: [t.format(n=n) for t in templates for n in nodes]  # noqa: E731
    shared = ["{}/ism/{}".format(*st.split("/", 1)) for st in streams]
    patches = list(dict.fromkeys([*(f"*/ism/{n}" for n in nodes), *shared]))
    rules = {
        # every node: its status and progress, its liveliness token, watching the others', learning where
        # they are after a restart; every host's launcher the same, and asking what the base host speaks
        "put": _keys(session, *own("@status/{n}", "*/progress/{n}")),
        "liveliness_token": _keys(session, *own("@node/{n}")),
        "declare_liveliness_subscriber": _keys(session, "@node/*"),
        "liveliness_query": _keys(session, "@node/*"),
        "declare_subscriber": _keys(session, "*/progress/*"),
        "query": _keys(session, "@host/*", "*/description", "@replay/**"),
        "declare_queryable": [],
        "reply": [],
    }
    if role == "robot":  # the simulator or the robot's driver: its scans, run state and description
        rules["put"] += _keys(session, "*/scan", "*/run")
        served = _keys(session, "*/run", "*/description", "@replay/*/scan")
        rules["declare_queryable"] += served
        rules["reply"] += served
    elif role == "edge":  # the learners: the scans in, their own patches out, their swaps
        rules["declare_subscriber"] += _keys(session, "*/scan")
        rules["put"] += _keys(session, *patches)
        served = _keys(session, *(f"@replay/{p}" for p in patches), *own("*/swap/{n}/prepare", "*/swap/{n}/commit"))
        rules["declare_queryable"] += served
        rules["reply"] += served
    return {k: v for k, v in rules.items() if v}


def access_control(session: str, hosts: dict[str, str], nodes_of: dict[str, list[str]],
                   streams_of: dict[str, list[str]] | None = None) -> dict[str, Any]:
    """Zenoh's ``access_control`` block: ``hosts`` maps a host name to its role, ``nodes_of`` to its nodes,
    ``streams_of`` to the learner streams its nodes name otherwise than themselves."""
    rules: list[dict[str, Any]] = [
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": ALL_MESSAGES,
         "key_exprs": every_key(session)}]
    subjects, policies = [], []
    for host, role in hosts.items():
        ids = []
        if role == "base":
            rules.append({"id": f"{host}-all", "permission": "allow", "flows": ["ingress"], "messages": ALL_MESSAGES,
                          "key_exprs": every_key(session)})
            ids.append(f"{host}-all")
        else:
            streams = (streams_of or {}).get(host, [])
            for message, keys in host_rules(session, role, nodes_of.get(host, []), streams).items():
                rid = f"{host}-{message}"
                rules.append({"id": rid, "permission": "allow", "flows": ["ingress"], "messages": [message],
                              "key_exprs": keys})
                ids.append(rid)
        subjects.append({"id": host, "cert_common_names": [host]})
        policies.append({"id": host, "rules": ["deliver", *ids], "subjects": [host]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


#: Zenoh's access-control decisions, which it logs at trace level (zenoh 1.x:
#: ``zenoh/src/net/routing/interceptor/access_control.rs``); nothing else is turned on
ACL_LOG_FILTER = "zenoh::net::routing::interceptor::access_control=trace"
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")  # the log's colours
#: where a Zenoh log record starts: its (coloured) timestamp, "2026-12-21T14:34:36.670322Z"
_RECORD = re.compile(rb"(?:\x1b\[[0-9;]*m)*\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d")
#: "<zid> on Interface(lo)+CertCommonName(robot)+... is ..." (the decisions made when a key is first seen)
_SUBJECT = re.compile(r"([0-9a-f]{6,}) on \S*CertCommonName\(([^)]*)\)")
#: one message refused: "Using cached result: <zid> is unauthorized to Put (ingress) on <key>"
_DENIED = re.compile(r"Using cached result: ([0-9a-f]{6,}) is unauthorized to (.+?) \(ingress\) on (\S+)")


class DenialAudit:
    """Counts what the router's access control refused, per host, message and key, from Zenoh's log.

    Zenoh 1.x offers no count of refused messages to Python (its ``stats``
    feature is not in the wheel), but it logs every decision at trace level
    to the process's standard output (zenoh-python's ``init_log_from_env_or``):
    one line per message, naming the peer, and, when the peer's key is first
    seen, its certificate's common name (the host). The audit turns on that
    one log target (unless ``RUST_LOG`` says otherwise), takes file
    descriptor 1 through a pipe, counts the refusals, writes
    ``first(host, message, key)`` (a line) to the real standard output at the
    first of each kind, drops the other decisions, and passes every other
    line on. :meth:`stop` gives file descriptor 1 back.
    """

    #: where zenoh-python writes its log
    FD = 1
    #: how long :meth:`stop` waits for the pump to read what was written before it (it lags under load)
    STOP_TIMEOUT_S = 60.0

    def __init__(self, first: Callable[[str, str, str], str] | None = None):
        self.first = first
        self._hosts: dict[str, str] = {}  # zid -> host (certificate common name)
        self._counts: dict[str, dict[str, int]] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._saved: int | None = None
        self._stdout_mode: tuple | None = None

    def start(self) -> DenialAudit:
        import zenoh

        read, write = os.pipe()
        # one write a line from Python too (PYTHONUNBUFFERED makes print write its newline apart), so that a
        # Zenoh record does not land inside one of them
        self._stdout_mode = None
        if hasattr(sys.stdout, "reconfigure"):
            self._stdout_mode = (sys.stdout, {"line_buffering": sys.stdout.line_buffering,
                                              "write_through": sys.stdout.write_through})
            sys.stdout.reconfigure(line_buffering=True, write_through=False)
        self._saved = os.dup(self.FD)
        out = os.dup(self._saved)  # the pump's own: stop() closes _saved
        sys.stdout.flush()
        os.dup2(write, self.FD)
        os.close(write)
        self._thread = threading.Thread(target=self._pump, args=(read, out), name="acl audit", daemon=True)
        self._thread.start()
        zenoh.init_log_from_env_or(ACL_LOG_FILTER)  # once per process; a later call changes nothing
        return self

    def _pump(self, read: int, out_fd: int) -> None:
        # buffered: Zenoh writes a line per decision, allowed ones too, and a reader of a byte per system
        # call would fill the pipe and stall the router's threads on their log
        with os.fdopen(read, "rb") as pipe, os.fdopen(out_fd, "wb", buffering=0) as out:
            alive = True  # a closed standard output (irmap launch ... | head) must not stop the counting

            def write(data: bytes) -> None:
                nonlocal alive
                if alive:
                    try:
                        out.write(data)
                    except OSError:
                        alive = False

            carry = b""  # another writer's text that a Zenoh record cut into, waiting for the rest of its line
            for raw in pipe:
                at = raw.find(b"interceptor::access_control")
                if at < 0:
                    write(carry + raw)
                    carry = b""
                    continue
                # a record can land inside another writer's line (an unbuffered print writes its newline apart):
                # the text before the record's start is that writer's, passed on with the rest of its line
                starts = [m.start() for m in _RECORD.finditer(raw, 0, at)]
                if starts and starts[-1] > 0:
                    carry += raw[:starts[-1]]
                    raw = raw[starts[-1]:]
                said = self._note(_ANSI.sub(b"", raw).decode("utf-8", "replace"))
                if said:  # to the real standard output: a write into the pipe could wait for this very thread
                    write(said.encode() + b"\n")
            write(carry)  # a cut-into line whose rest never came

    def _note(self, line: str) -> str | None:
        subject = _SUBJECT.search(line)
        if subject:
            self._hosts[subject.group(1)] = subject.group(2)
        denied = _DENIED.search(line)
        if not denied:
            return None
        zid, message, key = denied.groups()
        host = self._hosts.get(zid, zid)
        what = f"{message.lower().replace(' ', '_').replace('/', '_')} {key}"
        with self._lock:
            per_host = self._counts.setdefault(host, {})
            per_host[what] = per_host.get(what, 0) + 1
            first = per_host[what] == 1
        return self.first(host, message, key) if first and self.first else None

    def counts(self) -> dict[str, dict[str, int]]:
        """host -> ``"<message> <key>"`` -> messages refused."""
        with self._lock:
            return {h: dict(c) for h, c in self._counts.items()}

    def stop(self, timeout: float | None = None) -> None:
        """Gives file descriptor 1 back once the pump has read, counted and passed on all written before.

        The pump may lag behind the writers on a loaded machine; what it has not read yet when the
        process ends is lost, counts and passed-on lines alike. So this waits for it, up to ``timeout``
        seconds, and says on standard error when that was not enough.
        """
        if self._saved is None:
            return
        sys.stdout.flush()
        os.dup2(self._saved, self.FD)  # the pipe's last write end closes: the pump reads to its end
        os.close(self._saved)
        self._saved = None
        if self._stdout_mode is not None:  # the stream it reconfigured, whatever sys.stdout is now
            stream, mode = self._stdout_mode
            stream.reconfigure(**mode)
            self._stdout_mode = None
        if self._thread is not None:
            timeout = self.STOP_TIMEOUT_S if timeout is None else timeout
            self._thread.join(timeout=timeout)
            if self._thread.is_alive():
                print(f"irmap: the access-control audit had not read all of Zenoh's log after {timeout:g} s; "
                      "its counts of refused messages may be short", file=sys.stderr, flush=True)
