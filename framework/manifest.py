"""The session manifest: one YAML file that names the session, its bus and its nodes.

::

    session: demo
    bus: {listen: [tcp/127.0.0.1:0], connect: [], zenoh_config: null}
    nodes:
      sim:
        kind: sim
        ends_session: true
        restart: {policy: on-failure}
        config: {world: worlds/demo.yaml, duration_s: 60}   # relative to the manifest's folder

Validation is two-staged, both with file:line errors: the manifest's own
structure, then each node's ``config`` against its kind's ``Config``. Nothing
is started until both pass. ``--set NODE.KEY=VALUE`` overrides land in the
same document before validation and are named as such in errors.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic
from pydantic import BaseModel, ConfigDict, Field

from irmap.framework.errors import ManifestError, PluginError
from irmap.framework.messages import Name
from irmap.framework.paths import InFile
from irmap.framework.plugins import load_kind
from irmap.framework.yamlconf import apply_override, load_yaml, problems_from, validate



#: Endpoint hosts that are this machine only: a plaintext link to one of them never leaves it.
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]", "::1")


def _private_key(path: Path) -> Path:
    from irmap.framework.tls import check_private

    try:
        check_private(path)
    except ManifestError as exc:
        raise ValueError(f"{exc.headline}: {'; '.join(exc.problems)}") from None
    return path


class TlsSpec(BaseModel):
    """This host's TLS files, made by ``irmap certs init`` (framework/tls.py): every ``tls/`` link of the
    session verifies both ends against ``ca``."""

    model_config = ConfigDict(extra="forbid")

    #: the session CA's certificate (``ca.pem``)
    ca: Annotated[pydantic.FilePath, InFile]
    #: this host's certificate (``<host>.pem``)
    cert: Annotated[pydantic.FilePath, InFile]
    #: this host's private key (``<host>.key``): readable by its owner only, or it is refused
    key: Annotated[pydantic.FilePath, InFile, pydantic.AfterValidator(_private_key)]


def _endpoint_host(ep: str) -> str:
    """The host of ``proto/HOST:PORT[#options]`` (``[::1]`` with its brackets)."""
    return ep.split("/", 1)[1].rsplit(":", 1)[0].split("#")[0]


def _check_endpoints(endpoints: list[str], tls: TlsSpec | None, allow_plaintext: bool, tls_field: str) -> None:
    """No plaintext endpoint off loopback unless allowed; a tls/ endpoint only with TLS files."""
    plain = [ep for ep in endpoints if ep.split("/", 1)[0] in ("tcp", "udp", "ws")
             and _endpoint_host(ep) not in LOOPBACK_HOSTS]
    if plain and not allow_plaintext:
        raise ValueError(f"plaintext endpoint(s) off loopback: {', '.join(plain)}: use tls/ with {tls_field} "
                         f"(irmap certs init), or set bus.allow_plaintext: true to accept that anyone on "
                         f"that network reads and can forge the session's traffic")
    secure = [ep for ep in endpoints if ep.split("/", 1)[0] in ("tls", "quic")]
    if secure and tls is None:
        raise ValueError(f"{', '.join(secure)}: a tls/ endpoint needs {tls_field} (the session CA, this host's "
                         f"certificate and key: irmap certs init DIR --host NAME)")


def _check_zeromq(endpoints: list[str], where: str) -> None:
    """The zeromq transport's endpoints: ``tcp/HOST:PORT`` (its sockets are PORT, PORT+1, PORT+2)."""
    bad = [ep for ep in endpoints if not re.match(r"^tcp/.+:\d+$", ep)]
    if bad or not endpoints:
        raise ValueError(f"{where}: the zeromq transport takes tcp/HOST:PORT endpoints (it uses PORT, PORT+1 and "
                         f"PORT+2; :0 picks three free ones), not {', '.join(bad) or 'none'}")


def _endpoint_list(eps: list[str]) -> list[str]:
    for ep in eps:
        if not re.match(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/.+", ep):
            raise ValueError(f"{ep!r} is not a Zenoh endpoint (e.g. tcp/127.0.0.1:7447)")
    return eps


Endpoints = Annotated[list[str], pydantic.AfterValidator(_endpoint_list)]


class HostSpec(BaseModel):
    """One machine of a distributed session (docs/distributed.md): ``irmap launch MANIFEST --host NAME``
    starts its nodes there."""

    model_config = ConfigDict(extra="forbid")

    #: base: the router that carries the session (and, by convention, the grid and the logger);
    #: robot: the simulator or the robot's driver; edge: the learners
    role: Literal["base", "robot", "edge"]
    #: base only: where its router listens (``:0`` picks a free port)
    listen: Endpoints = Field(default_factory=list)
    #: the base router's endpoints as this host reaches them (default: the base host's ``listen``)
    connect: Endpoints = Field(default_factory=list)
    #: this host's TLS files (irmap certs init), for its tls/ endpoints
    tls: TlsSpec | None = None


class BusSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    #: the bus: ``zenoh`` (a router in the launcher), or ``zeromq`` (a proxy in the launcher, three
    #: consecutive ports of each ``listen`` endpoint; PLAIN on loopback, CURVE-encrypted off it; docs/interop.md)
    transport: Literal["zenoh", "zeromq"] = "zenoh"
    #: where the launcher's router listens; a ``:0`` port means "pick a free one"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    #: other routers to join (a session spanning machines)
    connect: list[str] = Field(default_factory=list)
    #: a Zenoh configuration file (json5) to start from
    zenoh_config: Annotated[pydantic.FilePath, InFile] | None = None
    #: TLS with mutual authentication for the ``tls/`` endpoints (docs/protocol.md, "TLS")
    tls: TlsSpec | None = None
    #: allow a plaintext endpoint (tcp, udp, ws) off loopback: anyone on that network then reads the
    #: session's traffic and may impersonate its hosts' addresses; say so explicitly, or use tls/
    allow_plaintext: bool = False
    #: the session's bus credentials, a file made by ``irmap certs init`` (0600): every host presents them,
    #: so a restarted host is let back in; without it each launch makes fresh ones (one machine only)
    credentials: Annotated[pydantic.FilePath, InFile, pydantic.AfterValidator(_private_key)] | None = None

    @pydantic.field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, eps: list[str]) -> list[str]:
        return _endpoint_list(eps)

    @pydantic.model_validator(mode="after")
    def _secure(self) -> BusSpec:
        if self.transport == "zeromq":
            _check_zeromq(self.listen, "bus.listen")
            zenoh_only = [name for name in ("connect", "zenoh_config", "tls") if getattr(self, name)]
            if zenoh_only:
                raise ValueError(f"bus.{', bus.'.join(zenoh_only)}: Zenoh's, not the zeromq transport's "
                                 f"(docs/interop.md, ZeroMQ): drop them, or use transport: zenoh")
            return self  # off loopback every zeromq link is CURVE-encrypted (Manifest.encrypted): no plaintext to refuse
        _check_endpoints([*self.listen, *self.connect], self.tls, self.allow_plaintext, "bus.tls")
        return self

    def tls_files(self):
        """This host's :class:`~irmap.framework.tls.TlsFiles`, or None without bus.tls."""
        from irmap.framework.tls import TlsFiles

        return None if self.tls is None else TlsFiles(self.tls.ca, self.tls.cert, self.tls.key)


class RestartSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    policy: Literal["never", "on-failure", "always"] = "never"
    #: at most this many restarts within ``window_s`` seconds, then the node has failed
    max_restarts: Annotated[int, Field(ge=0)] = 3
    window_s: Annotated[float, Field(gt=0)] = 60.0
    #: first backoff; doubles after each restart within the window
    backoff_s: Annotated[float, Field(ge=0)] = 0.5


class NodeSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: Name
    #: the session ends (successfully) when this node exits with code 0
    ends_session: bool = False
    restart: RestartSpec = Field(default_factory=RestartSpec)
    #: seconds between SIGTERM and SIGKILL when stopping this node
    grace_s: Annotated[float, Field(gt=0, le=3600)] = 10.0
    #: a node with input waiting and no handler returning for this long (or whose process stopped
    #: answering, SIGSTOP) is hung: killed and restarted by its policy (not during a swap, nor a setup
    #: shorter than the launcher's ALIVE_TIMEOUT_S plus this)
    hang_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 5.0
    #: the host it runs on, in a distributed session (``hosts``)
    host: Name | None = None
    config: dict[str, Any] = Field(default_factory=dict)


class Manifest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    session: Name
    bus: BusSpec = Field(default_factory=BusSpec)
    #: the machines of a distributed session; absent: one machine
    hosts: dict[Name, HostSpec] = Field(default_factory=dict)
    nodes: Annotated[dict[Name, NodeSpec], Field(min_length=1)]

    @pydantic.model_validator(mode="after")
    def _topology(self) -> Manifest:
        if not self.hosts:
            unplaced = [n for n, s in self.nodes.items() if s.host is not None]
            if unplaced:
                raise ValueError(f"nodes {', '.join(unplaced)} name a host, but the manifest lists no hosts")
            return self
        bases = [h for h, s in self.hosts.items() if s.role == "base"]
        if len(bases) != 1:
            raise ValueError(f"a distributed session has exactly one host of role base (its router), not "
                             f"{len(bases)}: {', '.join(bases) or 'none'}")
        base = self.hosts[bases[0]]
        if not base.listen:
            raise ValueError(f"hosts.{bases[0]}.listen: the base host's router must listen somewhere the others reach")
        for name, h in self.hosts.items():
            if h.role != "base" and h.listen:
                raise ValueError(f"hosts.{name}.listen: only the base host listens (the others are its clients)")
            eps = h.listen if h.role == "base" else (h.connect or base.listen)
            if self.bus.transport == "zeromq":
                if h.tls is not None:
                    raise ValueError(f"hosts.{name}.tls: Zenoh's; the zeromq transport encrypts with CURVE")
                _check_zeromq(eps, f"hosts.{name}.{'listen' if h.role == 'base' else 'connect'}")
                continue
            _check_endpoints(eps, h.tls, self.bus.allow_plaintext, f"hosts.{name}.tls")
        bad = {n: s.host for n, s in self.nodes.items() if s.host not in self.hosts}
        if bad:
            raise ValueError("every node runs on a host of the manifest: " + ", ".join(
                f"nodes.{n}.host is {h!r}" if h else f"nodes.{n} names no host" for n, h in bad.items())
                + f" (hosts: {', '.join(self.hosts)})")
        if self.bus.credentials is None:
            raise ValueError("a distributed session needs bus.credentials (irmap certs init writes "
                             "session.credentials): every host must present the same ones")
        return self

    def encrypted(self) -> bool:
        """Whether the bus encrypts on its own: ZeroMQ's CURVE, for a zeromq session with an endpoint off
        loopback (a Zenoh session encrypts exactly its tls/ links, which the manifest names)."""
        if self.bus.transport != "zeromq":
            return False
        eps = [*self.bus.listen, *(ep for h in self.hosts.values() for ep in (*h.listen, *h.connect))]
        return any(_endpoint_host(ep) not in LOOPBACK_HOSTS for ep in eps)

    def base_host(self) -> str | None:
        return next((h for h, s in self.hosts.items() if s.role == "base"), None)
    # filled by load_manifest, not part of the YAML
    _configs: dict[str, BaseModel] = pydantic.PrivateAttr(default_factory=dict)
    _file: str = pydantic.PrivateAttr(default="")

    @property
    def configs(self) -> dict[str, BaseModel]:
        """Each node's config, validated against its kind's ``Config``."""
        return self._configs

    @property
    def file(self) -> str:
        return self._file


def parse_set(item: str) -> tuple[tuple[str, ...], str]:
    """``NODE.KEY=VALUE`` -> (("nodes", NODE, "config", KEY...), VALUE); ``bus.X`` / ``session`` too."""
    path, eq, value = item.partition("=")
    parts = tuple(p for p in path.strip().split("."))
    if not eq or not all(parts) or not parts:
        raise ManifestError(f"--set {item}: expected NODE.KEY=VALUE (e.g. --set sim.duration_s=30)")
    if parts[0] in ("session", "bus"):
        return parts, value
    if len(parts) < 2:
        raise ManifestError(f"--set {item}: expected NODE.KEY=VALUE (e.g. --set sim.duration_s=30)")
    # NODE.restart.policy / NODE.grace_s address the node spec; NODE.config.KEY
    # (for a config key that shares a spec key's name) and anything else its config
    if parts[1] == "config" and len(parts) > 2:
        return ("nodes", parts[0]) + parts[1:], value
    if parts[1] in ("restart", "grace_s", "hang_timeout_s", "ends_session", "kind"):
        return ("nodes",) + parts, value
    return ("nodes", parts[0], "config") + parts[1:], value


def _override_paths_from_cwd(data: dict, loc: tuple) -> None:
    """A ``--set`` value naming a file that exists from the current folder is that file (typed in a shell)."""
    cur = data
    for key in loc[:-1]:
        cur = cur.get(key) if isinstance(cur, dict) else None
    value = cur.get(loc[-1]) if isinstance(cur, dict) else None
    if isinstance(value, str) and value and not Path(value).is_absolute() and Path(value).exists():
        cur[loc[-1]] = str(Path(value).resolve())


def load_manifest(path: str | Path, overrides: list[str] = (), only: list[str] = (), host: str | None = None
                  ) -> Manifest:
    """Load, override and validate a manifest and every node config in it (``host``: check it is one)."""
    data, smap = load_yaml(path)
    if not isinstance(data, dict):
        raise ManifestError(f"{path}: invalid", [f"{smap.where(())} (top level): the manifest must be a mapping"])
    for item in overrides:
        loc, value = parse_set(item)
        if loc[0] == "nodes" and loc[1] not in (data.get("nodes") or {}):
            known = ", ".join(data.get("nodes") or {}) or "(none)"
            raise ManifestError(f"--set {item}: no node named {loc[1]!r}", [f"nodes in {path}: {known}"])
        apply_override(data, smap, loc, value, f"--set {item}")
        _override_paths_from_cwd(data, loc)
    # relative paths in the manifest resolve from its folder, wherever the command runs
    context = {"base_dir": Path(path).resolve().parent}
    manifest = validate(Manifest, data, smap, what=f"{path}: invalid manifest", context=context)
    if host is not None:
        if host not in manifest.hosts:
            raise ManifestError(f"--host {host}: no such host in {path}",
                                [f"hosts: {', '.join(manifest.hosts) or '(none: a one-machine session)'}"])
        only = [n for n, s in manifest.nodes.items() if s.host == host]
    unknown_only = [n for n in only if n not in manifest.nodes]
    if unknown_only:
        raise ManifestError(f"--only: no node named {', '.join(unknown_only)}", [f"nodes: {', '.join(manifest.nodes)}"])
    problems: list[str] = []
    for name, spec in manifest.nodes.items():
        loc = ("nodes", name)
        try:
            node_cls = load_kind(spec.kind)
        except PluginError as exc:
            problems.append(f"{smap.where(loc + ('kind',))} nodes.{name}.kind: {exc.headline}")
            problems.extend(f"  {p}" for p in exc.problems)
            continue
        try:
            manifest.configs[name] = node_cls.Config.model_validate(spec.config, context=context)
        except pydantic.ValidationError as exc:
            problems.extend(problems_from(exc, node_cls.Config, smap, loc + ("config",)))
    if problems:
        raise ManifestError(f"{path}: invalid manifest", problems)
    manifest._file = str(path)
    return manifest

