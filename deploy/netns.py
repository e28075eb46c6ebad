"""Three hosts on one Linux machine: network namespaces joined by veth pairs, for a distributed session.

``python -m irmap.deploy.netns OUT`` (``make demo-distributed``) runs the demo
manifest as docs/distributed.md describes it on three machines: the simulator on
a robot host, the learners on an edge host, the router, the grid and the logger
on a base host, every link TLS with mutual authentication. The hosts are network
namespaces made here (root and ``ip netns`` needed) and removed however the run
ends. The test of the distributed session (tests/deploy/test_distributed.py)
uses the same :class:`Hosts`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

#: base's address on each link and the host's: 10.231.1.0/30 joins base and robot, 10.231.2.0/30 base and edge
LINKS = {"robot": ("10.231.1.1", "10.231.1.2"), "edge": ("10.231.2.1", "10.231.2.2")}
PORT = 7447
#: which host runs a node of each kind (docs/distributed.md, roles)
HOST_OF_KIND = {"sim": "robot", "classic": "edge", "onnx_learner": "edge", "grid": "base", "rerun": "base"}


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


class Hosts:
    """A context manager: namespaces ``base``, ``robot`` and ``edge``, base linked to each other one.

    ``Hosts.available()`` says why not, where they cannot be made. Leaving the block deletes the
    namespaces (and so their veth links), whatever happened inside it."""

    def __init__(self, tag: str | None = None):
        tag = tag or f"irm{os.getpid() % 100000}"
        self.tag = tag
        self.ns = {h: f"{tag}{h[0]}" for h in ("base", "robot", "edge")}

    @staticmethod
    def available() -> str | None:
        """None when namespaces can be made here, else why not."""
        if os.geteuid() != 0:
            return "network namespaces need root"
        try:
            _ip("netns", "list")
        except (OSError, subprocess.CalledProcessError) as exc:
            return f"no usable ip netns ({exc})"
        return None

    def __enter__(self) -> Hosts:
        try:
            for n in self.ns.values():
                _ip("netns", "add", n)
                _ip("-n", n, "link", "set", "lo", "up")
            for h, (base_ip, host_ip) in LINKS.items():
                a, b = f"{self.tag}{h[0]}0", f"{self.tag}{h[0]}1"
                _ip("link", "add", a, "type", "veth", "peer", "name", b)
                _ip("link", "set", a, "netns", self.ns["base"])
                _ip("link", "set", b, "netns", self.ns[h])
                _ip("-n", self.ns["base"], "addr", "add", f"{base_ip}/30", "dev", a)
                _ip("-n", self.ns[h], "addr", "add", f"{host_ip}/30", "dev", b)
                _ip("-n", self.ns["base"], "link", "set", a, "up")
                _ip("-n", self.ns[h], "link", "set", b, "up")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        for n in self.ns.values():
            _ip("netns", "del", n, check=False)

    def prefix(self, host: str) -> list[str]:
        """The command prefix that runs a command on ``host``."""
        return ["ip", "netns", "exec", self.ns[host]]


def relay(listen_port: int, target: tuple[str, int], delay_s: float) -> None:
    """A TCP relay that holds every chunk ``delay_s`` before passing it on, both ways, in order: the
    delay of a slow link where the kernel has no ``netem``. Runs until killed (``python -m
    irmap.deploy.netns --relay PORT HOST:PORT DELAY``, on the host whose link it slows)."""
    import asyncio

    async def pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        queue: asyncio.Queue = asyncio.Queue()

        async def send() -> None:
            while True:
                due, data = await queue.get()
                if data is None:
                    break
                wait = due - asyncio.get_running_loop().time()
                if wait > 0:
                    await asyncio.sleep(wait)
                writer.write(data)
                await writer.drain()
            writer.close()

        task = asyncio.create_task(send())
        try:
            while data := await reader.read(65536):
                await queue.put((asyncio.get_running_loop().time() + delay_s, data))
        finally:
            await queue.put((0.0, None))
            await task

    async def handle(r1: asyncio.StreamReader, w1: asyncio.StreamWriter) -> None:
        try:
            r2, w2 = await asyncio.open_connection(*target)
        except OSError:  # the far end is not up yet: the dialling side tries again
            w1.close()
            return
        await asyncio.gather(pipe(r1, w2), pipe(r2, w1), return_exceptions=True)

    async def serve() -> None:
        server = await asyncio.start_server(handle, "127.0.0.1", listen_port)
        async with server:
            await server.serve_forever()

    asyncio.run(serve())


def certificates(out: Path):
    """The session CA, each host's certificate (naming its link addresses) and the bus credentials."""
    from irmap.framework.tls import init_certs

    return init_certs(out, ["base", "robot", "edge"],
                      names={"base": [b for b, _ in LINKS.values()], "robot": [LINKS["robot"][1]],
                             "edge": [LINKS["edge"][1]]})


def distribute(manifest: dict, certs: Path, base_dir: Path, transport: str = "zenoh") -> dict:
    """A one-host manifest turned into a three-host one: hosts, TLS (Zenoh) or CURVE (ZeroMQ, whose keys come
    from the credentials), credentials, each node on its kind's host.

    Relative paths in node configs are made absolute from ``base_dir`` (the manifest's folder)."""
    from irmap.framework.tls import CREDENTIALS_FILE

    def tls(h: str) -> dict:
        return {"tls": {"ca": str(certs / "ca.pem"), "cert": str(certs / f"{h}.pem"), "key": str(certs / f"{h}.key")}} \
            if transport == "zenoh" else {}

    proto = "tls" if transport == "zenoh" else "tcp"
    out = json.loads(json.dumps(manifest))
    out["bus"] = {"credentials": str(certs / CREDENTIALS_FILE), "transport": transport}
    out["hosts"] = {
        "base": {"role": "base", "listen": [f"{proto}/{b}:{PORT}" for b, _ in LINKS.values()], **tls("base")},
        "robot": {"role": "robot", "connect": [f"{proto}/{LINKS['robot'][0]}:{PORT}"], **tls("robot")},
        "edge": {"role": "edge", "connect": [f"{proto}/{LINKS['edge'][0]}:{PORT}"], **tls("edge")},
    }
    for spec in out["nodes"].values():
        spec["host"] = HOST_OF_KIND.get(spec["kind"], "base")
        for k, v in list(spec.get("config", {}).items()):
            if isinstance(v, str) and (base_dir / v).exists() and not Path(v).is_absolute():
                spec["config"][k] = str((base_dir / v).resolve())
    return out


def launch_hosts(hosts: Hosts, manifest: Path, out: Path, order=("robot", "edge", "base"),
                 timeout: float = 600, extra: tuple[str, ...] = ()) -> dict[str, int]:
    """Start every host's launcher (robot and edge first: they wait for the base host), wait, return their codes.

    Host ``h`` writes ``out/h/`` and its launcher's log ``out/h.log``."""
    procs = {}
    try:
        for h in order:
            env = dict(os.environ, CI=os.environ.get("CI", "1"), IRMAP_STATE_DIR=str(out / f"state-{h}"))
            log = (out / f"{h}.log").open("w")
            procs[h] = subprocess.Popen([*hosts.prefix(h), sys.executable, "-m", "irmap.framework.cli", "launch",
                                         str(manifest), "--host", h, "--out", str(out / h), *extra],
                                        stdout=log, stderr=subprocess.STDOUT, env=env)
            time.sleep(1.0)
        deadline = time.monotonic() + timeout
        return {h: p.wait(timeout=max(1.0, deadline - time.monotonic())) for h, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()


def path_lines(*out_dirs: Path) -> list[str]:
    """With IRMAP_TRACE_EVERY set: one line per learner stream, where its scans' time went (framework/trace.py)."""
    from irmap.framework.trace import scan_path, trace_every

    if not trace_every():
        return []
    return [f"path {stream}: {p['scans']} scans, bus share {p['bus_share']}, median end-to-end "
            f"{p['median_ms']['e2e']} ms, compute {p['median_ms']['compute']} ms"
            for stream, p in scan_path(*out_dirs).items()]


def main(argv: list[str] | None = None) -> int:
    from irmap.framework.metrics import summary_line
    from irmap.framework.paths import manifest_path

    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--relay"]:  # --relay PORT HOST:PORT DELAY_S
        host, _, port = argv[2].rpartition(":")
        relay(int(argv[1]), (host, int(port)), float(argv[3]))
        return 0

    ap = argparse.ArgumentParser(prog="python -m irmap.deploy.netns", description=(
        "Run a shipped manifest (default: demo) over three hosts made as network namespaces on this machine "
        "(root needed), every link TLS with mutual authentication; each host writes OUT/<host>/, the base host "
        "the maps and the summary."))
    ap.add_argument("out", type=Path, help="output folder (made; holds the certificates, the manifest, each host)")
    ap.add_argument("--manifest", default="demo", help="a shipped manifest's name or a file (default demo)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.KEY=VALUE",
                    help="as irmap launch --set, on every host")
    ap.epilog = ("With IRMAP_TRACE_EVERY=N in the environment every host stamps each N-th scan along its path, "
                 "and a line per learner stream says where its time went (framework/trace.py).")
    args = ap.parse_args(argv)
    why = Hosts.available()
    if why:
        print(f"error: {why}: run it as root on Linux (docs/distributed.md shows three real machines)", file=sys.stderr)
        return 2
    src = manifest_path(args.manifest)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    certs = out / "certs"
    if not (certs / "ca.pem").exists():
        certificates(certs)
    path = out / "distributed.yaml"
    path.write_text(yaml.safe_dump(distribute(yaml.safe_load(src.read_text()), certs, src.parent.resolve())))
    extra = tuple(x for s in args.overrides for x in ("--set", s))
    with Hosts() as hosts:
        rcs = launch_hosts(hosts, path, out, extra=extra)
    print(f"hosts: {', '.join(f'{h} exit {rc}' for h, rc in rcs.items())}; logs in {out}/<host>.log")
    try:
        m = json.loads((out / "base" / "metrics.json").read_text())
        robot = json.loads((out / "robot" / "metrics.json").read_text())  # the simulator's count of its scans
        m.setdefault("scans_published", robot.get("scans_published"))
        print(summary_line(m))
        for line in path_lines(*(out / h for h in rcs)):
            print(line)
    except (OSError, ValueError):
        print(f"error: the base host wrote no metrics: see {out / 'base.log'}", file=sys.stderr)
        return 1
    return max(rcs.values())


if __name__ == "__main__":
    sys.exit(main())
