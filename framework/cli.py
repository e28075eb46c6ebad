"""``irmap``: the command line.

Framework commands: ``check``, ``launch``, ``nodes``, ``echo``. Packages add
their own through the ``irmap.commands`` entry-point group: each entry point is a function
``register(subparsers)`` that adds a subparser whose ``func(args) -> int``
runs it. A user's mistake prints its message, never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import time
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np

from irmap.framework import codec
from irmap.framework.bus import Bus
from irmap.framework.errors import DecodeError, IrmapError
from irmap.framework.messages import ROOT, NodeStatus, liveliness_key, node_of, session_key

COMMANDS_GROUP = "irmap.commands"

EPILOG = """\
examples:
  irmap examples                    # the shipped sessions; `irmap launch demo` runs one from any folder
  irmap check deploy/demo.yaml
  irmap launch deploy/demo.yaml --out out/demo --set sim.duration_s=30
  irmap nodes                       # live nodes of the running session
  irmap echo k3/scan --count 3      # decoded messages (key relative to the session)
"""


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
        import json

        print(json.dumps({"manifest": str(args.manifest), "ok": True, "session": m.session,
                          "nodes": {n: {"kind": s.kind, "config": m.configs[n].model_dump(mode="json")}
                                    for n, s in m.nodes.items()}}, indent=2))
        return 0
    print(f"{args.manifest}: ok: session {m.session!r}, nodes: "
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
    m = load_manifest(manifest_path(args.manifest), overrides, args.only or [])
    # resolved: the registry then holds an absolute path that other launches can compare with theirs
    out = check_out_dir(args.out or Path("out") / m.session)
    return launch(m, out, args.only or [], args.log_level)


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
        import json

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
        import json

        print(json.dumps([{"name": n, "path": str(p), "about": a} for n, p, a in rows], indent=2))
        return 0
    for name, path, about in rows:
        print(f"{name:<10} {about}")
    print(f"\nrun one with: irmap launch NAME (the files are in {path.parent})")
    return 0


def _client(session: str | None) -> tuple[Bus, str, int]:
    from irmap.framework.sessions import find

    entry = find(session)
    # the session's router accepts only its credentials, kept in its registry entry
    return Bus.client(entry.endpoints, auth=entry.credentials), entry.session, entry.pid


def cmd_nodes(args: argparse.Namespace) -> int:
    bus, session, _ = _client(args.session)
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
        import json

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

    bus, session, launcher = _client(args.session)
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
                    print(f"session {session} has ended", file=sys.stderr)
                    break
                continue
            try:
                msg = codec.decode(sample.payload, sample.encoding)
            except DecodeError as exc:
                print(f"{sample.key}: undecodable: {exc}")
                continue
            fields = " ".join(f"{k}={_show(getattr(msg, k))}" for k in type(msg).model_fields)
            print(f"{sample.key} {type(msg).__name__} {fields}", flush=True)
            shown += 1
    return 0 if shown or args.count is None else 1


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("irmap")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="irmap",
        description="irmap: occupancy mapping with learned inverse sensor models for small robots "
                    "with noisy IR sensors, as independent processes on a Zenoh bus.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="show debug logs")
    parser.add_argument("--version", action="version", version=f"irmap {_version()}")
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
    p.add_argument("--session", help="override the session name (to run the same manifest twice at once)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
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

    p = sub.add_parser("nodes", help="list the live nodes of a running session with their counters")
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

    for ep in entry_points(group=COMMANDS_GROUP):
        try:
            ep.load()(sub)
        except Exception as exc:  # a broken plugin must not take the CLI down
            print(f"irmap: command plugin {ep.name!r} failed to load: {exc}", file=sys.stderr)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except IrmapError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
