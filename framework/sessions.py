"""A small registry of the sessions running on this machine.

The launcher writes ``<state dir>/<session>.json`` (its router endpoints, pid,
output folder, and the session's bus credentials) before it touches anything
else, and removes it at exit, so that ``irmap nodes``, ``irmap echo``,
``irmap map`` and ``irmap swap`` find a running session, and may join its bus,
without being told its port or its password. The state dir is
``$IRMAP_STATE_DIR``, else ``$XDG_RUNTIME_DIR/irmap``, else
``~/.cache/irmap/sessions``. Entries whose launcher is gone are ignored and
cleaned up.

Whoever reads an entry can join that session's bus, so the state dir is
private (0700: created so, and made so when it is found open to others) and
each entry is a 0600 file. A launcher that joins another launcher's router
(``bus.connect``, ``--only``) takes that session's credentials from here and
registers as ``<session>@<pid>.json``.
"""

from __future__ import annotations

import json
import logging
import os
import stat
from dataclasses import asdict, dataclass, field
from pathlib import Path

from irmap.framework.bus import Credentials
from irmap.framework.errors import LaunchError

log = logging.getLogger(__name__)


def state_dir() -> Path:
    if os.environ.get("IRMAP_STATE_DIR"):
        return Path(os.environ["IRMAP_STATE_DIR"])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "irmap"
    return Path.home() / ".cache" / "irmap" / "sessions"


def _private_dir(create: bool) -> Path | None:
    """The state dir, made sure only its owner can enter it; None when it does not exist and ``create`` is False."""
    d = state_dir()
    todo = ["set IRMAP_STATE_DIR to a directory of your own"]
    try:
        if create:
            d.parent.mkdir(parents=True, exist_ok=True)
            try:
                d.mkdir(mode=0o700)
            except FileExistsError:
                pass
        st = d.stat()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise LaunchError(f"the session registry {d} cannot be used: {exc.strerror or exc}", todo) from None
    if not stat.S_ISDIR(st.st_mode):
        raise LaunchError(f"the session registry {d} is not a directory", ["remove it, or " + todo[0]])
    if st.st_uid != os.getuid():
        raise LaunchError(f"the session registry {d} belongs to uid {st.st_uid}, not to you (uid {os.getuid()}); "
                          f"it holds session credentials", todo)
    if st.st_mode & 0o077:
        try:
            os.chmod(d, 0o700)
        except OSError as exc:
            raise LaunchError(f"the session registry {d} is open to others (mode {stat.S_IMODE(st.st_mode):o}) "
                              f"and cannot be made private: {exc.strerror or exc}", [f"chmod 700 {d}, or " + todo[0]])
        log.warning("the session registry %s was open to others (mode %o); it holds session credentials: "
                    "made it 0700", d, stat.S_IMODE(st.st_mode))
    return d


@dataclass
class SessionEntry:
    session: str
    endpoints: list[str]
    pid: int
    out_dir: str
    manifest: str
    #: the session's bus credentials, ``{"user", "password"}`` (None: a session of an irmap without them)
    auth: dict[str, str] | None = field(default=None, repr=False)
    #: this launcher runs part of a session whose router another launcher opened (``bus.connect``)
    joined: bool = False
    #: the paths of the host's TLS files (``ca``, ``cert``, ``key``) when the router listens on tls/
    tls: dict[str, str] | None = None
    #: the session's bus transport (``bus.transport``): how a tool joins it
    transport: str = "zenoh"
    #: whether its ZeroMQ links are CURVE-encrypted (Manifest.encrypted)
    encrypt: bool = False

    @property
    def tls_files(self):
        from irmap.framework.tls import TlsFiles

        return TlsFiles.from_dict(self.tls) if self.tls else None

    @property
    def credentials(self) -> Credentials | None:
        return Credentials.from_dict(self.auth) if self.auth is not None else None

    @property
    def filename(self) -> str:
        return f"{self.session}@{self.pid}.json" if self.joined else f"{self.session}.json"


def pid_alive(pid: int) -> bool:
    """Whether ``pid`` runs; a zombie (dead, not yet reaped: an orphan in a container whose init
    does not reap) counts as dead."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def running() -> list[SessionEntry]:
    """Live entries, each session's first launcher before those that joined it."""
    out = []
    d = _private_dir(create=False)
    for f in sorted(d.glob("*.json")) if d is not None else []:
        try:
            entry = SessionEntry(**json.loads(f.read_text()))
        except (OSError, ValueError, TypeError):
            continue
        if pid_alive(entry.pid):
            out.append(entry)
        elif reap(entry):
            f.unlink(missing_ok=True)
    return sorted(out, key=lambda e: (e.session, e.joined))


def reap(entry: SessionEntry) -> bool:
    """The launcher of ``entry`` is gone (SIGKILL): merge what its nodes wrote into ``metrics.json``.

    Its nodes stop by themselves when their launcher dies, each writing its
    part of the metrics. While one of them still runs (its heartbeat's pid is
    alive), the entry is kept for a later call; once all are gone the parts
    are merged (unless the launcher merged them itself) and the entry can go.
    """
    from irmap.framework.metrics import merge_metrics
    from irmap.framework.statefile import read_json

    out = Path(entry.out_dir)
    run = out / ".run"
    for hb in run.glob("*.hb.json") if run.is_dir() else []:
        beat = read_json(hb)
        if isinstance(beat, dict) and isinstance(beat.get("pid"), int) and pid_alive(beat["pid"]):
            return False
    parts = list((out / "metrics").glob("*.json")) if (out / "metrics").is_dir() else []
    merged = out / "metrics.json"
    newest = max((p.stat().st_mtime for p in parts), default=None)
    if newest is not None and (not merged.exists() or merged.stat().st_mtime < newest):
        try:
            merge_metrics(out, entry.session, extra={"launcher": {"pid": entry.pid, "killed": True}})
        except OSError:
            pass
    return True


def register(entry: SessionEntry) -> Path:
    """Write ``entry`` (0600); a session that does not join another launcher's is refused if its name is taken."""
    if not entry.joined:
        for other in running():
            if other.session == entry.session and other.pid != entry.pid:
                raise LaunchError(
                    f"a session named {entry.session!r} is already running (launcher pid {other.pid})",
                    ["stop it, or give this one another name with --session NAME"],
                )
    d = _private_dir(create=True)
    path = d / entry.filename
    tmp = d / f".{entry.filename}.{os.getpid()}.tmp"
    # O_EXCL and 0600 from the start: the credentials are never readable by others, not even for an instant
    tmp.unlink(missing_ok=True)  # left by a launcher of this pid that was killed while writing
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(asdict(entry)))
    tmp.replace(path)
    return path


def credentials_for(session: str, connect: list[str]) -> tuple[Credentials, bool]:
    """The credentials a launcher gives its router and its nodes, and whether it joins another launcher's session.

    Without ``bus.connect`` it starts a session: fresh credentials. With it, it joins the router of
    another launcher of the same session on this machine, which accepts only that session's
    credentials: they are taken from its registry entry.
    """
    if not connect:
        return Credentials.fresh(), False
    live = running()
    for e in live:
        if e.session == session and not e.joined and e.credentials is not None:
            return e.credentials, True
    raise LaunchError(
        f"bus.connect joins another router, but no session named {session!r} is registered on this machine "
        f"({state_dir()}) to take its credentials from",
        ["start the session's first part on this machine first, with the same registry (IRMAP_STATE_DIR), "
         "e.g. irmap launch MANIFEST --only NODE",
         "a router on another machine cannot be joined yet: its credentials are not shared between machines "
         "(docs/architecture.md, Session registry)",
         f"running here: {', '.join(sorted({e.session for e in live})) or '(none)'}"],
    )


def find(name: str | None) -> SessionEntry:
    """The session called ``name``, or the only one running (its first launcher's entry)."""
    live: dict[str, SessionEntry] = {}
    for e in running():
        live.setdefault(e.session, e)
    if name is not None:
        if name in live:
            return live[name]
        raise LaunchError(f"no running session named {name!r}", [f"running: {', '.join(live) or '(none)'}"])
    if not live:
        raise LaunchError("no irmap session is running on this machine", ["start one with: irmap launch MANIFEST"])
    if len(live) > 1:
        raise LaunchError("several sessions are running; choose one with --session NAME",
                          [f"running: {', '.join(live)}"])
    return next(iter(live.values()))
