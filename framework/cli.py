"""``irmap``: the command line (docs/cli.md).

Framework commands: ``check``, ``launch``, ``examples``, ``kinds``, ``nodes``,
``echo``, ``completion``. Packages add their own through the ``irmap.commands``
entry-point group: each entry point is a function ``register(subparsers)`` that
adds a subparser whose ``func(args) -> int`` runs it.

The conventions every command keeps, whoever registered it: results on stdout,
errors on stderr as ``error: ...`` (an :class:`IrmapError` never shows a
traceback); the exit status is an :class:`ExitCode`, the error's own when one
stops the command; every subcommand takes ``--quiet`` (added here, after the
plugins registered theirs: :func:`irmap.framework.progress.add_quiet`);
progress bars only on a terminal (:mod:`irmap.framework.progress`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import sys
import time
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from irmap.framework import codec, installed_version, progress
from irmap.framework.bus import Bus
from irmap.framework.errors import BusError, DecodeError, ExitCode, IrmapError, LaunchError
from irmap.framework.messages import ROOT, NodeStatus, liveliness_key, node_of, session_key

if TYPE_CHECKING:
    from irmap.framework.sessions import SessionEntry

COMMANDS_GROUP = "irmap.commands"

EPILOG = f"""\
examples:
  irmap examples                    # the shipped sessions; `irmap launch demo` runs one from any folder
  irmap check deploy/demo.yaml
  irmap launch deploy/demo.yaml --out out/demo --set sim.duration_s=30
  irmap nodes                       # live nodes of the running session
  irmap echo k3/scan --count 3      # decoded messages (key relative to the session)
  irmap completion bash             # the shell completion script (docs/cli.md says how to install it)

exit status (every command):
  {ExitCode.OK:<3d} ok
  {ExitCode.FAILURE:<3d} a failure while running (a node failed, a file could not be written)
  {ExitCode.USAGE:<3d} bad input or usage (a wrong option, a missing or invalid file, no such session)
  {ExitCode.LOST:<3d} data lost (scans lost; a swap's commit never answered: outcome not known)
  {ExitCode.REFUSED:<3d} refused by a peer (a learner the swap, the grid the request, the router the credentials)
  {ExitCode.INTERRUPTED:<3d} interrupted (Ctrl-C)

Results go to stdout, errors to stderr; every command takes --quiet; docs/cli.md has the whole reference.
"""

NODES_EPILOG = """\
--json prints one object:
  {"session": "demo", "nodes": [{"node": "grid", "kind": "grid", "pid": 4242, "uptime_s": 12.5,
    "received": 700, "rejected": 0, "published": 90, "extra": {...}}, ...]}
A node alive but with no status yet has only "node".

examples:
  irmap nodes
  irmap nodes --session demo --json
"""

COMPLETION_EPILOG = """\
install (once; a new shell then completes commands, options and files):
  bash  irmap completion bash > ~/.local/share/bash-completion/completions/irmap
        (needs the bash-completion package; or add  eval "$(irmap completion bash)"  to ~/.bashrc)
  zsh   irmap completion zsh > ~/.zfunc/_irmap
        and in ~/.zshrc, before compinit:  fpath=(~/.zfunc $fpath); autoload -Uz compinit; compinit
  tcsh  irmap completion tcsh > ~/.irmap.csh  and in ~/.tcshrc:  source ~/.irmap.csh
"""

#: the shells `irmap completion` writes a script for (those shtab supports)
SHELLS = ("bash", "zsh", "tcsh")


def _add_manifest_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("manifest", type=Path, help="the session's YAML manifest, e.g. deploy/demo.yaml, or the name "
                                                 "of a shipped one (irmap examples), e.g. demo")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.KEY=VALUE",
                   help="override a node's config value (repeatable), e.g. --set sim.duration_s=30")


def cmd_check(args: argparse.Namespace) -> int:
    from irmap.framework.manifest import load_manifest
    from irmap.framework.paths import manifest_path

    args.manifest = manifest_path(args.manifest)
    m = load_manifest(args.manifest, args.overrides)
    if args.json:
        print(json.dumps({"manifest": str(args.manifest), "ok": True, "session": m.session,
                          "bus": {"transport": m.bus.transport, "encrypted": m.encrypted()},
                          "nodes": {n: {"kind": s.kind, "config": m.configs[n].model_dump(mode="json")}
                                    for n, s in m.nodes.items()}}, indent=2))
        return 0
    bus = "" if m.bus.transport == "zenoh" else f" on zeromq ({'CURVE' if m.encrypted() else 'PLAIN'})"
    print(f"{args.manifest}: ok: session {m.session!r}{bus}, nodes: "
          + ", ".join(f"{n} ({s.kind})" for n, s in m.nodes.items()))
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    from irmap.framework.launcher import launch
    from irmap.framework.manifest import load_manifest
    from irmap.framework.outdir import check_out_dir
    from irmap.framework.paths import manifest_path

    overrides = list(args.overrides)
    if args.session:
        overrides.append(f"session={args.session}")
    m = load_manifest(manifest_path(args.manifest), overrides, args.only or [], host=args.host)
    # resolved: the registry then holds an absolute path that other launches can compare with theirs
    out = check_out_dir(args.out or Path("out") / m.session)
    if not args.quiet:
        return launch(m, out, args.only or [], args.log_level, host=args.host)
    # quiet: the session's log lines go nowhere (each node's log is still in DIR/logs), its summary is the result
    from irmap.framework.metrics import summary_line

    with progress.stdout_elsewhere(quiet=True):
        rc = launch(m, out, args.only or [], args.log_level, host=args.host)
    try:
        print(summary_line(json.loads((out / "metrics.json").read_text())))
    except (OSError, ValueError):
        pass  # no metrics: the error line below says so
    if rc == ExitCode.LOST:
        print(f"error: scans were lost (exit code {rc}); see {out / 'metrics.json'} and {out / 'logs'}",
              file=sys.stderr)
    elif rc != ExitCode.OK:
        print(f"error: the session failed (exit code {rc}); see {out / 'logs'}", file=sys.stderr)
    return rc


def cmd_kinds(args: argparse.Namespace) -> int:
    """Every installed node kind, where it comes from, and its config fields (name, type, default)."""
    from irmap.framework.errors import PluginError
    from irmap.framework.plugins import known_kinds, load_kind

    kinds = []
    for name, module in sorted(known_kinds().items()):
        entry = {"kind": name, "module": module.split(":", 1)[0]}
        try:
            cfg = load_kind(name).Config
        except PluginError as exc:  # a broken plugin is listed with its reason, the others go on
            entry["error"] = exc.headline
        else:
            doc = (cfg.__doc__ or "").strip()
            entry["fields"] = [{"name": f, "type": str(info.annotation).replace("typing.", ""),
                                "required": info.is_required(),
                                "default": None if info.is_required() else repr(info.get_default(call_default_factory=True))}
                               for f, info in cfg.model_fields.items()]
            if doc and doc != "Config":
                entry["about"] = doc.splitlines()[0]
        kinds.append(entry)
    if args.json:
        print(json.dumps(kinds, indent=2))
        return 0
    for k in kinds:
        print(f"{k['kind']}  ({k['module']})")
        if "error" in k:
            print(f"    cannot be loaded: {k['error']}")
            continue
        for f in k["fields"]:
            print(f"    {f['name']:<18} {'required' if f['required'] else '= ' + f['default']}")
    return 0


def cmd_examples(args: argparse.Namespace) -> int:
    from irmap.framework.paths import shipped_manifests

    rows = []
    for name, path in shipped_manifests().items():
        lines = [line[1:].strip() for line in path.read_text().splitlines() if line.startswith("#")]
        about = " ".join(lines).split(". ")[0].rstrip(".") if lines else ""
        rows.append((name, path, about if len(about) <= 100 else about[:99].rsplit(" ", 1)[0] + " ..."))
    if args.json:
        print(json.dumps([{"name": n, "path": str(p), "about": a} for n, p, a in rows], indent=2))
        return 0
    for name, path, about in rows:
        print(f"{name:<10} {about}")
    progress.info(f"\nrun one with: irmap launch NAME (the files are in {path.parent})", quiet=args.quiet)
    return 0


def session_client(name: str | None) -> tuple[Bus, SessionEntry]:
    """A bus client of the running session ``name`` (or of the only one) and its registry entry.

    The session's router accepts only its credentials, kept in its registry entry; one that does
    not let this client in while its launcher runs has refused them (:attr:`ExitCode.REFUSED`).
    """
    from irmap.framework.sessions import find, pid_alive

    entry = find(name)
    try:
        return Bus.client(entry.endpoints, auth=entry.credentials, tls=entry.tls_files, transport=entry.transport,
                          encrypt=entry.encrypt), entry
    except BusError as exc:
        if not pid_alive(entry.pid):
            raise LaunchError(f"session {entry.session!r} has ended",
                              ["start one with: irmap launch MANIFEST"]) from None
        raise BusError(f"the router of session {entry.session!r} (launcher pid {entry.pid}) did not let this client "
                       f"in: it admits only the session's credentials, and refused those of its registry entry",
                       [*exc.problems[:1], f"the entry is in {entry.filename} of the session registry "
                        f"(IRMAP_STATE_DIR): is it this session's, written by its launcher?"],
                       exit_code=ExitCode.REFUSED) from None


def cmd_nodes(args: argparse.Namespace) -> int:
    bus, entry = session_client(args.session)
    session = entry.session
    with bus:
        alive = [node_of(k) for k in bus.alive(liveliness_key(session), timeout=args.wait)]
        statuses: dict[str, NodeStatus] = {}

        def on_status(sample) -> None:
            try:
                msg = codec.decode(sample.payload, sample.encoding)
            except DecodeError:
                return
            if isinstance(msg, NodeStatus):
                statuses[msg.node] = msg

        bus.subscribe(NodeStatus.key_pattern(session), on_status)
        deadline = time.monotonic() + max(args.wait, 1.2)
        while time.monotonic() < deadline and not set(alive) <= set(statuses):
            time.sleep(0.05)
    if args.json:
        print(json.dumps({"session": session, "nodes": [
            {"node": name, **({k: getattr(s, k) for k in ("kind", "pid", "uptime_s", "received", "rejected",
                                                         "published", "extra")} if (s := statuses.get(name)) else {})}
            for name in alive]}, indent=2))
        return 0
    print(f"session {session}: {len(alive)} live node(s)")
    print(f"{'NODE':<12} {'KIND':<10} {'PID':>7} {'UPTIME':>8} {'RECEIVED':>9} {'REJECTED':>9} {'PUBLISHED':>10}  EXTRA")
    for name in alive:
        s = statuses.get(name)
        if s is None:
            print(f"{name:<12} {'?':<10} (no status yet)")
            continue
        extra = " ".join(f"{k}={v:g}" for k, v in sorted(s.extra.items()))
        print(f"{name:<12} {s.kind:<10} {s.pid:>7} {s.uptime_s:>7.1f}s {s.received:>9} {s.rejected:>9} {s.published:>10}  {extra}")
    return 0


def _show(value: object) -> str:
    if isinstance(value, np.ndarray):
        if value.size <= 12:
            return np.array2string(value.ravel() if value.ndim == 1 else value, precision=4, separator=",").replace("\n", "")
        return f"<{value.dtype.str}{list(value.shape)} min={value.min():.4g} max={value.max():.4g}>"
    return repr(value)


def cmd_echo(args: argparse.Namespace) -> int:
    from irmap.framework.sessions import pid_alive

    bus, entry = session_client(args.session)
    session, launcher = entry.session, entry.pid
    key = args.key if args.key.startswith(ROOT + "/") else session_key(session, args.key)
    inbox: queue.Queue = queue.Queue()  # not SimpleQueue: see framework.node
    with bus:
        bus.subscribe(key, inbox.put)
        shown = 0
        deadline = time.monotonic() + args.timeout if args.timeout else None
        while args.count is None or shown < args.count:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            try:
                sample = inbox.get(timeout=min(left, 0.5) if left is not None else 0.5)
            except queue.Empty:
                if not pid_alive(launcher):
                    progress.info(f"session {session} has ended", quiet=args.quiet)
                    break
                continue
            try:
                msgs = codec.decode_all(sample.payload, sample.encoding)  # a batch: each of its messages
            except DecodeError as exc:
                print(f"{sample.key}: undecodable: {exc}")
                continue
            for msg in msgs[:None if args.count is None else args.count - shown]:
                fields = " ".join(f"{k}={_show(getattr(msg, k))}" for k in type(msg).model_fields)
                print(f"{sample.key} {type(msg).__name__} {fields}", flush=True)
                shown += 1
    return 0 if shown or args.count is None else 1


def cmd_completion(args: argparse.Namespace) -> int:
    import shtab

    parser = build_parser()
    for leaf in progress.subcommand_parsers(parser):  # a path argument completes file names
        for action in leaf._actions:
            if action.type is Path and not hasattr(action, "complete"):
                action.complete = shtab.FILE
    print(shtab.complete(parser, shell=args.shell), end="")
    return 0


def cmd_certs_init(args: argparse.Namespace) -> int:
    from irmap.framework.tls import init_certs

    names: dict[str, list[str]] = {}
    hosts = []
    for item in args.host:
        host, _, addrs = item.partition("=")
        hosts.append(host)
        names[host] = [a for a in addrs.split(",") if a]
    made = init_certs(args.dir, hosts, names=names, days=args.days)
    if not args.quiet:
        print(f"{args.dir}: session CA ca.pem (its key ca.key stays here, 0600), the bus credentials "
              f"session.credentials (0600) and, per host, <host>.pem and <host>.key (0600): {', '.join(made)}")
        for host, f in made.items():
            print(f"  {host}: bus: {{tls: {{ca: {f.ca}, cert: {f.cert}, key: {f.key}}}}}")
    return 0


CERTS_EPILOG = """example: three hosts, the base one reached at 10.0.0.1 and base.lab
  irmap certs init certs --host base=10.0.0.1,base.lab --host edge=10.0.0.2 --host robot=10.0.0.3
then give each host ca.pem, its own .pem and .key (never ca.key) and name them in
its manifest: bus: {listen: [tls/0.0.0.0:7447], tls: {ca: ..., cert: ..., key: ...}}
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="irmap",
        description="irmap: occupancy mapping with learned inverse sensor models for small robots\n"
                    "with noisy IR sensors, as independent processes on a Zenoh bus.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="show debug logs")
    parser.add_argument("--version", action="version", version=f"irmap {installed_version('(not installed)')}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("check", help="validate a manifest without starting anything",
                       description="Validate a manifest and every node config in it. Errors name file:line and field.")
    _add_manifest_args(p)
    p.add_argument("--json", action="store_true",
                   help="print the validated manifest as JSON (every config with its defaults, paths absolute)")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("launch", help="run a session: every node as its own process",
                       description="Start the manifest's nodes as supervised processes on a fresh Zenoh router. "
                                   "Ends when the simulator's run is over, or on Ctrl-C.")
    _add_manifest_args(p)
    p.add_argument("--out", type=Path, help="output folder (default out/<session>)")
    p.add_argument("--only", nargs="+", metavar="NODE", help="start only these nodes (the rest run elsewhere)")
    p.add_argument("--host", metavar="NAME",
                   help="a distributed session's host (the manifest's hosts): start its nodes, and its router if it "
                        "is the base host; run it on each machine, in any order")
    p.add_argument("--session", help="override the session name (to run the same manifest twice at once)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="the nodes' log level (default INFO)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print only the session's summary line and errors (the nodes' logs are still in DIR/logs)")
    p.set_defaults(func=cmd_launch)

    p = sub.add_parser("examples", help="list the shipped session manifests (run one: irmap launch NAME)",
                       description="The manifests irmap ships (demo, compare, swap): give a name to check or launch. "
                                   "Paths inside a manifest are relative to its folder.")
    p.add_argument("--json", action="store_true", help="print JSON (name, path, about)")
    p.set_defaults(func=cmd_examples)

    p = sub.add_parser("kinds", help="list the installed node kinds and their config fields",
                       description="Every node kind found through the irmap.nodes entry points (this package's "
                                   "and any other installed package's), with the fields its config accepts.")
    p.add_argument("--json", action="store_true", help="print JSON (kind, module, fields: name, type, required, default)")
    p.set_defaults(func=cmd_kinds)

    p = sub.add_parser("nodes", help="list the live nodes of a running session with their counters",
                       description="Ask the running session which nodes are alive and show each one's last\n"
                                   "status: its kind, pid, uptime, messages received, rejected and published,\n"
                                   "and its own counters (extra).",
                       epilog=NODES_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--session", help="which session, when several run")
    p.add_argument("--wait", type=float, default=1.5, help="seconds to wait for answers (default 1.5)")
    p.add_argument("--json", action="store_true", help="print JSON (node, kind, pid, uptime_s, counters, extra) for scripts")
    p.set_defaults(func=cmd_nodes)

    p = sub.add_parser("echo", help="print decoded messages from a key expression",
                       description="Subscribe to KEY and print each decoded message. A KEY without the "
                                   "irmap/<session>/ prefix is taken relative to the session, e.g. k3/scan.")
    p.add_argument("key", help="key expression, e.g. k3/scan, k3/ism/*, irmap/demo/**")
    p.add_argument("--session", help="which session, when several run")
    p.add_argument("--count", "-n", type=int, help="stop after N messages")
    p.add_argument("--timeout", type=float, help="stop after S seconds")
    p.set_defaults(func=cmd_echo)

    p = sub.add_parser("completion", help="print the shell completion script (bash, zsh, tcsh)",
                       description="Print the script that makes SHELL complete irmap's commands, options and "
                                   "file names. Install it once as shown below.",
                       epilog=COMPLETION_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("shell", choices=SHELLS, help="the shell to write the script for")
    p.set_defaults(func=cmd_completion)

    p = sub.add_parser("certs", help="make the TLS certificates of a session's hosts",
                       description="TLS with mutual authentication for a session over several hosts: a session "
                                   "certificate authority and a key and certificate per host. A peer without a "
                                   "certificate the session CA signed is refused.")
    certs = p.add_subparsers(dest="certs_command", metavar="ACTION", required=True)
    c = certs.add_parser("init", help="a session CA and a key and certificate per host, in DIR",
                         description="Make DIR (0700) with ca.pem, ca.key and per host NAME.pem and NAME.key "
                                     "(keys 0600). A host's certificate names the host, localhost and the "
                                     "loopback addresses, and the addresses given after '='. Refuses a DIR "
                                     "that holds a CA already.",
                         epilog=CERTS_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("dir", type=Path, help="folder to write (made if missing)")
    c.add_argument("--host", action="append", required=True, metavar="NAME[=ADDR,...]",
                   help="a host of the session and the DNS names or IP addresses it is reached at (repeatable)")
    c.add_argument("--days", type=int, default=365, help="how long the certificates are valid (default 365)")
    c.set_defaults(func=cmd_certs_init)

    for ep in entry_points(group=COMMANDS_GROUP):
        try:
            ep.load()(sub)
        except Exception as exc:  # a broken plugin must not take the CLI down
            print(f"irmap: command plugin {ep.name!r} failed to load: {exc}", file=sys.stderr)
    progress.add_quiet(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return ExitCode.USAGE
    try:
        return int(args.func(args) or 0)
    except IrmapError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:  # whoever read stdout has gone (irmap kinds | head): nothing more to tell them
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so that the exit's flush does not fail
        return ExitCode.FAILURE
    except OSError as exc:  # a file that cannot be read or written mid-run: not a bug of ours, no traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        return ExitCode.FAILURE
    except KeyboardInterrupt:
        return ExitCode.INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
