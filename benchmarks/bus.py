"""``irmap bench bus``: the bus transports side by side, Zenoh (framework/bus.py) and ZeroMQ (framework/bus_zmq.py),
the latter with each of its two security mechanisms.

    irmap bench bus                                 # three columns, 3 rounds in turns, then the demo on two
    irmap bench bus --messages 2000 --repeats 1     # shorter
    irmap bench bus --no-session --json             # the bus alone, as JSON

Three columns, each set up as a session sets its bus up, with fresh credentials
(``Credentials.fresh()``):

* ``zenoh``: Zenoh with usrpwd;
* ``zeromq``: ZeroMQ with PLAIN (``encrypt=False``: the session's user and password,
  not encrypted), what a zeromq session uses when every endpoint is loopback, as
  Zenoh's usrpwd on ``tcp/``;
* ``zeromq+curve``: ZeroMQ with CURVE (``encrypt=True``: encrypted and authenticated,
  keys derived from the credentials), what a zeromq session uses as soon as an
  endpoint is off loopback.

Each has a router (Zenoh) or proxy (ZeroMQ) in a process of its own, as the
launcher holds it, listening on loopback (``resolve_listen(["tcp/127.0.0.1:0"],
transport)``), and two clients of it, as nodes are: this process (the publisher,
the pinger, the querier) and a peer process (the subscriber, the echo, the
queryable), so that the two ends share no GIL. All three columns' processes are
up for the whole run, and the measures run in turns: ``--repeats`` rounds, and in
each round every measure on each column in turn, the order rotating from round
to round, so that a change of load on a shared machine falls on all alike. The
measures:

* **throughput**: ``--messages`` publications, back to back, on one key,
  to the peer's subscriber; timed from the first publish to the peer's word
  (on its stdout pipe, not the bus) that the last has arrived. The peer
  checks that every one arrived, once and in order (a payload's first 8
  bytes carry its number); a run that lost or reordered one is reported
  and exits 1.
* **round trip**: ``--pings`` times, publish one message, the peer's
  subscriber publishes it back on another key, and this process's
  subscriber callback receives it: median and 99th percentile.
* **query round trip**: ``--queries`` times ``bus.query`` to the peer's
  ``bus.serve`` handler, which answers with the query's 8 bytes.

Payloads are the sizes of a real scan and a real patch: a ``Scan`` (nine IR
readings, two poses) and an ``IsmPatch`` of every cell in range of one pose
at the paper's resolution (what a learner sends, ``onnx_learner``), each
encoded by ``framework.codec.encode``; the peer does not decode them (the
codec is not the bus). ``--session`` (on by default) also launches the demo
for ``--session-duration`` simulated seconds, as ``irmap bench session``
launches it, once a round on each of the two real session configurations of
this machine: zenoh, and zeromq on loopback, which is PLAIN (its manifest's
``encrypted()`` is checked to be false). A session on CURVE has an endpoint off
loopback, which one machine does not have: ``zeromq+curve`` has no demo.

This process is pinned to one CPU and the peers to another, when there are
two; the routers are left free, as ``irmap bench grid`` does.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from irmap.framework.bench import Benchmark, BenchError, Results, pin_one_cpu, progress_bar
from irmap.framework.errors import BusError, ExitCode

#: the columns, in this order: the first is the reference of the ratios
COLUMNS = ("zenoh", "zeromq", "zeromq+curve")
#: per column, its transport (``bus.transport``), whether it encrypts (``encrypt``, ZeroMQ's CURVE) and the
#: mechanism of its credentials
TRANSPORT = {"zenoh": "zenoh", "zeromq": "zeromq", "zeromq+curve": "zeromq"}
ENCRYPT = {"zenoh": False, "zeromq": False, "zeromq+curve": True}
CREDENTIALS = {"zenoh": "usrpwd", "zeromq": "PLAIN", "zeromq+curve": "CURVE"}
#: the columns the demo runs on: the two session configurations of one machine (on loopback zeromq is PLAIN)
SESSION_COLUMNS = ("zenoh", "zeromq")
#: the ratios of each row, (numerator, denominator): the table shows the first two, the summary all three
RATIOS = (("zeromq", "zenoh"), ("zeromq+curve", "zenoh"), ("zeromq+curve", "zeromq"))
SIZES = ("scan", "patch")
#: the pose whose cells in range make the patch (the middle of the demo arena, any heading gives about as many)
PATCH_POSE = (1.0, 1.0, 0.3)
#: publications, pings and queries of the warm-up of each column (not timed; checked like the rest)
WARMUP = {"messages": 200, "pings": 20, "queries": 10}
#: how long one ping or query may take before it counts as lost (s)
ROUND_TRIP_TIMEOUT_S = 5.0
#: rows of the table: (id, label, unit, which way is better)
ROWS = [
    *((f"throughput_{s}", f"throughput, {s} (msg/s)", "msg/s", "higher") for s in SIZES),
    *((f"round_trip_{s}_{q}", f"round trip, {s}, {q} (us)", "us", "lower") for s in SIZES for q in ("median", "p99")),
    ("query_median", "query round trip, median (us)", "us", "lower"),
    ("query_p99", "query round trip, p99 (us)", "us", "lower"),
]
SESSION_ROWS = [
    ("session_speed", "demo session: speed (sim s / run wall s)", "x", "higher"),
    ("session_run_wall_s", "demo session: run wall (s)", "s", "lower"),
    ("session_wall_s", "demo session: whole launch (s)", "s", "lower"),
    ("session_bus_share", "demo session: bus share of a scan's path", "", "lower"),
]


# -- the payloads -----------------------------------------------------------------------------------------------------
def payloads() -> dict[str, dict[str, Any]]:
    """Per size, a real message encoded by ``framework.codec.encode``: its bytes, its encoding and what it is."""
    import numpy as np

    from irmap.framework import codec
    from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
    from irmap.framework.messages import IsmPatch, Scan
    from irmap.learners_onnx.features import cells_in_range

    scan = Scan(robot="k3", seq=0, t=0.016, ir=np.linspace(0.02, 0.3, 9).astype(np.float32),
                pose_true=np.array([1.0, 1.0, 0.3]), pose_odom=np.array([1.01, 0.99, 0.31]))
    cells = cells_in_range(np.array(PATCH_POSE), PAPER_RESOLUTION)
    patch = IsmPatch(robot="k3", seq=0, learner="nn", model_hash="0123456789abcdef", resolution=PAPER_RESOLUTION,
                     cells=cells, logodds=np.linspace(-2, 2, len(cells)).astype(np.float32))
    out = {}
    for name, msg, what in (("scan", scan, "a Scan: 9 IR readings, the true and the odometry pose"),
                            ("patch", patch, f"an IsmPatch of {len(cells)} cells: every cell in range of one pose "
                                             f"at {PAPER_RESOLUTION} m, as a learner sends it")):
        body, encoding = codec.encode(msg)
        out[name] = {"body": body, "bytes": len(body), "encoding": encoding, "what": what}
    out["patch"]["cells"] = len(cells)
    return out


def numbered(body: bytes, seq: int) -> bytes:
    """``body`` of the same size with ``seq`` in its first 8 bytes (the peer checks the order by them)."""
    return seq.to_bytes(8, "little") + body[8:]


def seq_of(payload: bytes) -> int:
    return int.from_bytes(payload[:8], "little")


# -- the other processes ----------------------------------------------------------------------------------------------
def child_main() -> None:
    """A router or a peer, in a process of its own (``python -c``; argv: role transport encrypt endpoint prefix
    cpu; encrypt is 0 or 1).

    Its credentials come in the environment, as the launcher hands them to nodes. It speaks JSON lines: it says
    ``ready`` on stdout, then takes commands on stdin (a peer: ``tput``, ``stats``) and ends when stdin closes.
    """
    from irmap.framework.bus import Bus, Credentials

    role, transport, encrypt, endpoint, prefix, cpu = sys.argv[1:7]
    encrypt = encrypt == "1"
    if cpu != "-":
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setaffinity(0, {int(cpu)})
    auth = Credentials.take_from_env()
    out_lock = threading.Lock()

    def say(**obj: Any) -> None:
        with out_lock:
            sys.stdout.write(json.dumps(obj) + "\n")
            sys.stdout.flush()

    if role == "router":
        bus = Bus.router([endpoint], auth=auth, transport=transport, encrypt=encrypt)
        say(op="ready")
        sys.stdin.read()
        bus.close()
        return
    bus = Bus.client([endpoint], auth=auth, transport=transport, encrypt=encrypt)
    lock = threading.Lock()
    state = {"target": 0, "count": 0, "expected": 0, "disorder": 0, "first_bad": None}

    def counts() -> dict[str, Any]:
        return {k: state[k] for k in ("count", "disorder", "first_bad")}

    def on_tput(sample) -> None:
        seq = seq_of(sample.payload)
        with lock:
            if seq != state["expected"]:
                state["disorder"] += 1
                if state["first_bad"] is None:
                    state["first_bad"] = [state["expected"], seq]
            state["expected"] = seq + 1
            state["count"] += 1
            done = state["count"] == state["target"]
            got = counts()
        if done:
            say(op="tput_done", **got)

    def on_ping(sample) -> None:
        bus.publish(sample.key.replace("/ping/", "/pong/", 1), sample.payload, sample.encoding)

    bus.subscribe(f"{prefix}/tput/*", on_tput)
    bus.subscribe(f"{prefix}/ping/*", on_ping)
    bus.serve(f"{prefix}/query", lambda key, payload: [(key, payload, "application/octet-stream")])
    say(op="ready")
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["op"] == "tput":
            with lock:
                state.update(target=cmd["n"], count=0, expected=0, disorder=0, first_bad=None)
            say(op="tput_ready")
        elif cmd["op"] == "stats":
            with lock:
                got = counts()
            say(op="stats", **got)
    bus.close()


class Child:
    """A router or peer process, and the JSON lines it says, each stamped with when this process read it."""

    def __init__(self, role: str, column: str, endpoint: str, prefix: str, cpu: int | None, env: dict[str, str],
                 log: Path):
        self.role, self.column, self.log = role, column, log
        with open(log, "w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", "from irmap.benchmarks.bus import child_main; child_main()", role,
                 TRANSPORT[column], str(int(ENCRYPT[column])), endpoint, prefix, "-" if cpu is None else str(cpu)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True, bufsize=1, env=env)
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, name=f"bench bus {column} {role}", daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put((time.perf_counter(), json.loads(line)))
        self.lines.put((time.perf_counter(), None))

    def send(self, **cmd: Any) -> None:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()

    def expect(self, op: str, timeout: float) -> tuple[float, dict] | None:
        """The next line saying ``op`` (others are dropped) and when it was read; None after ``timeout``."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                when, msg = self.lines.get(timeout=left)
            except queue.Empty:
                return None
            if msg is None:
                raise self.broken(f"ended (exit {self.proc.wait()})")
            if msg.get("op") == op:
                return when, msg
        return None

    def broken(self, what: str) -> BusError:
        """The run cannot go on: this process ``what`` (exit 1, with the end of its log)."""
        return BusError(f"bench bus: the {self.column} {self.role} process {what}",
                        self.log.read_text(errors="replace").strip().splitlines()[-15:], exit_code=ExitCode.FAILURE)

    def close(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


# -- one column -------------------------------------------------------------------------------------------------------
class Side:
    """One column's router and peer processes, and this process's client of the router: its transport, with its
    security mechanism (``ENCRYPT``)."""

    def __init__(self, column: str, workdir: Path, peer_cpu: int | None):
        from irmap.framework.bus import Bus, Credentials, resolve_listen

        self.column, transport, encrypt = column, TRANSPORT[column], ENCRYPT[column]
        name = column.replace("+", "-")  # in key expressions and file names
        self.prefix = f"irmap/bench-bus-{os.getpid()}/{name}"
        auth = Credentials.fresh()
        self.endpoint = resolve_listen(["tcp/127.0.0.1:0"], transport)[0]
        env = dict(os.environ, **auth.env())
        self.children: list[Child] = []
        self.bus = None
        try:
            for role, cpu in (("router", None), ("peer", peer_cpu)):
                child = Child(role, column, self.endpoint, self.prefix, cpu, env, workdir / f"{name}-{role}.log")
                self.children.append(child)
                if child.expect("ready", 60) is None:
                    raise child.broken("did not start within 60 s")
            self.router, self.peer = self.children
            self.bus = Bus.client([self.endpoint], auth=auth, transport=transport, encrypt=encrypt)
            self._pong = threading.Event()
            self._want, self._got = -1, 0
            self.bus.subscribe(f"{self.prefix}/pong/*", self._on_pong)
            self._seq = 1 << 40  # pings and queries: numbers of their own
            self.sent = {"messages": 0, "pings": 0, "queries": 0}
            self.delivered = {"messages": 0, "pings": 0, "queries": 0}
            self.disorder, self.first_bad = 0, None
            self._connect()
        except BaseException:
            self.close()
            raise

    def _on_pong(self, sample) -> None:
        if seq_of(sample.payload) == self._want:
            self._got = time.perf_counter_ns()
            self._pong.set()

    def _connect(self) -> None:
        """Ping until the peer answers: every subscription along the way is in force (Zenoh's propagate)."""
        body = bytes(16)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            self._seq += 1
            self._want = self._seq
            self._pong.clear()
            self.bus.publish(f"{self.prefix}/ping/scan", numbered(body, self._seq), "application/octet-stream")
            if self._pong.wait(0.1):
                return
        raise self.peer.broken("did not answer a ping within 30 s")

    def throughput(self, body: bytes, encoding: str, size: str, n: int) -> dict[str, Any]:
        self.peer.send(op="tput", n=n)
        if self.peer.expect("tput_ready", 30) is None:
            raise self.peer.broken("did not answer on its stdin within 30 s")
        key, publish = f"{self.prefix}/tput/{size}", self.bus.publish
        t0 = time.perf_counter()
        for seq in range(n):
            publish(key, numbered(body, seq), encoding)
        t_pub = time.perf_counter()
        done = self.peer.expect("tput_done", 10 + 0.002 * n)
        if done is None:  # lost some: what did it get?
            self.peer.send(op="stats")
            got = self.peer.expect("stats", 30)
            counts = got[1] if got else {"count": 0, "disorder": 0, "first_bad": None}
            wall = None
        else:
            t1, counts = done
            wall = t1 - t0
        self.sent["messages"] += n
        self.delivered["messages"] += counts["count"]
        self.disorder += counts["disorder"]
        self.first_bad = self.first_bad or counts["first_bad"]
        return {"messages": n, "delivered": counts["count"], "out_of_order": counts["disorder"], "wall_s": wall,
                "publish_s": t_pub - t0, "msgs_per_s": n / wall if wall else None}

    def round_trips(self, body: bytes, encoding: str, size: str, n: int) -> list[float]:
        """Microseconds from publish to this process's callback receiving the echo, per ping answered."""
        key, out = f"{self.prefix}/ping/{size}", []
        for _ in range(n):
            self._seq += 1
            payload = numbered(body, self._seq)
            self._want = self._seq
            self._pong.clear()
            t0 = time.perf_counter_ns()
            self.bus.publish(key, payload, encoding)
            if self._pong.wait(ROUND_TRIP_TIMEOUT_S):
                out.append((self._got - t0) / 1000)
        self.sent["pings"] += n
        self.delivered["pings"] += len(out)
        return out

    def queries(self, n: int) -> list[float]:
        """Microseconds of each ``bus.query`` that the peer's handler answered with the query's bytes."""
        key, out = f"{self.prefix}/query", []
        for _ in range(n):
            self._seq += 1
            q = self._seq.to_bytes(8, "little")
            t0 = time.perf_counter_ns()
            replies = self.bus.query(key, q, timeout=ROUND_TRIP_TIMEOUT_S)
            t1 = time.perf_counter_ns()
            if len(replies) == 1 and replies[0].encoding != "error" and replies[0].payload == q:
                out.append((t1 - t0) / 1000)
        self.sent["queries"] += n
        self.delivered["queries"] += len(out)
        return out

    def close(self) -> None:
        if self.bus is not None:
            with contextlib.suppress(Exception):
                self.bus.close()
        for child in reversed(self.children):  # the peer first, then its router
            child.close()


# -- the demo on each session configuration -------------------------------------------------------------------------
@contextlib.contextmanager
def unpinned(cpus: set[int] | None):
    """While in it, this process (and what it starts) may use ``cpus``: a session's processes share them all."""
    mine = os.sched_getaffinity(0) if cpus else None
    if cpus:
        os.sched_setaffinity(0, cpus)
    try:
        yield
    finally:
        if mine:
            os.sched_setaffinity(0, mine)


def run_demo(spec: dict, transport: str, folder: Path) -> dict[str, Any]:
    """The demo launched on ``transport`` as ``irmap bench session`` launches it; its figures, the transport its
    metrics say it ran on and whether its manifest encrypts (``Manifest.encrypted``: CURVE, for zeromq)."""
    from irmap.benchmarks.session import run_session
    from irmap.framework.manifest import load_manifest

    spec = json.loads(json.dumps(spec))
    spec.setdefault("bus", {})["transport"] = transport
    run = run_session("demo", spec, folder)
    metrics = json.loads((folder / "demo" / "metrics.json").read_text())
    encrypted = load_manifest(folder / "demo.yaml").encrypted()  # the file run_session launched
    return {"transport": (metrics.get("bus") or {}).get("transport"), "encrypted": encrypted, "speed": run["speed"],
            "run_wall_s": run["run_wall_s"], "wall_s": run["wall_s"], "simulated_s": run["simulated_s"],
            "scans": run["scans"], "bus_share": run["bus_share"], "median_e2e_ms": run["median_e2e_ms"],
            "cpu_s": run["cpu_s"], "launcher_cpu_s": run["launcher_cpu_s"]}


# -- the benchmark ----------------------------------------------------------------------------------------------------
def _pct(xs: list[float], q: float) -> float | None:
    import numpy as np

    return float(np.percentile(xs, q)) if xs else None


def _median(xs: list[float]) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def _rotated(xs: tuple[str, ...], r: int) -> tuple[str, ...]:
    return xs[r % len(xs):] + xs[:r % len(xs)]


def cmd_bench_bus(args: argparse.Namespace) -> Results:
    if min(args.messages, args.pings, args.queries, args.repeats) < 1 or not args.session_duration > 0:
        raise BenchError("bench bus: --messages, --pings, --queries and --repeats must be >= 1, "
                         "--session-duration > 0",
                         [f"got --messages {args.messages}, --pings {args.pings}, --queries {args.queries}, "
                          f"--repeats {args.repeats}, --session-duration {args.session_duration:g}"])
    sizes = payloads()
    all_cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    cpus = sorted(all_cpus) if all_cpus else []
    peer_cpu = (cpus[1] if len(cpus) > 1 else cpus[0]) if args.pin and cpus else None
    demo_spec = None
    if args.session:
        from irmap.benchmarks.session import manifest
        from irmap.benchmarks.sim import resolve_world

        demo_spec = manifest("demo", resolve_world("demo").resolve(), args.session_duration, 1)
    steps = args.repeats * (len(COLUMNS) * (len(SIZES) * 2 + 1) + len(SESSION_COLUMNS) * bool(args.session))
    runs: dict[str, dict[str, Any]] = {c: {"throughput": {s: [] for s in SIZES},
                                           "round_trip_us": {s: [] for s in SIZES}, "query_us": [], "sessions": []}
                                       for c in COLUMNS}
    with tempfile.TemporaryDirectory(prefix="irmap-bench-bus-") as tmp, contextlib.ExitStack() as stack:
        sides = {}
        for c in COLUMNS:  # started before this process is pinned: the routers are free, the peers pin themselves
            sides[c] = Side(c, Path(tmp), peer_cpu)
            stack.callback(sides[c].close)
        pinned = pin_one_cpu() if args.pin else None
        if pinned is not None and all_cpus:
            stack.callback(os.sched_setaffinity, 0, all_cpus)  # as it was, once done (a caller's process)
        for side in sides.values():  # warm-up, checked like the rest
            for s in SIZES:
                side.throughput(sizes[s]["body"], sizes[s]["encoding"], s, WARMUP["messages"])
                side.round_trips(sizes[s]["body"], sizes[s]["encoding"], s, WARMUP["pings"])
            side.queries(WARMUP["queries"])
        with progress_bar(steps, "bench bus", "measure", quiet=args.quiet) as bar:
            for r in range(args.repeats):
                order = _rotated(COLUMNS, r)
                for s in SIZES:
                    for c in order:
                        runs[c]["throughput"][s].append(
                            sides[c].throughput(sizes[s]["body"], sizes[s]["encoding"], s, args.messages))
                        bar.update(1)
                for s in SIZES:
                    for c in order:
                        runs[c]["round_trip_us"][s] += sides[c].round_trips(sizes[s]["body"], sizes[s]["encoding"],
                                                                            s, args.pings)
                        bar.update(1)
                for c in order:
                    runs[c]["query_us"] += sides[c].queries(args.queries)
                    bar.update(1)
                if demo_spec is not None:
                    with unpinned(all_cpus if pinned is not None else None):
                        for c in _rotated(SESSION_COLUMNS, r):
                            runs[c]["sessions"].append(run_demo(demo_spec, TRANSPORT[c], Path(tmp) / f"demo-{c}-{r}"))
                            bar.update(1)
        checks = {c: {"sent": dict(sides[c].sent), "delivered": dict(sides[c].delivered),
                      "out_of_order": sides[c].disorder, "first_out_of_order": sides[c].first_bad}
                  for c in COLUMNS}
    figures = summarize(args, sizes, runs, checks, pinned, peer_cpu, cpus)
    return Results(figures, table(figures), failure(figures))


def ratio_name(num: str, den: str) -> str:
    return f"{num}/{den}"


def _ratio(num: float | None, den: float | None) -> float | None:
    return num / den if den and num is not None else None


def summarize(args, sizes, runs, checks, pinned, peer_cpu, cpus) -> dict[str, Any]:
    """The JSON figures: per column its measures; per row the three columns and the ratios ``RATIOS``."""
    per: dict[str, dict[str, Any]] = {}
    for c in COLUMNS:
        r = runs[c]
        tp = {s: {"msgs_per_s": _median([x["msgs_per_s"] for x in r["throughput"][s]]),
                  "mb_per_s": None, "runs": r["throughput"][s]} for s in SIZES}
        for s in SIZES:
            if tp[s]["msgs_per_s"] is not None:
                tp[s]["mb_per_s"] = tp[s]["msgs_per_s"] * sizes[s]["bytes"] / 1e6
        rt = {s: {"median_us": _median(r["round_trip_us"][s]), "p99_us": _pct(r["round_trip_us"][s], 99),
                  "samples": len(r["round_trip_us"][s])} for s in SIZES}
        q = {"median_us": _median(r["query_us"]), "p99_us": _pct(r["query_us"], 99), "samples": len(r["query_us"])}
        values = {**{f"throughput_{s}": tp[s]["msgs_per_s"] for s in SIZES},
                  **{f"round_trip_{s}_{k}": rt[s][f"{k}_us"] for s in SIZES for k in ("median", "p99")},
                  "query_median": q["median_us"], "query_p99": q["p99_us"]}
        sess = None
        if r["sessions"]:
            ss = r["sessions"]
            sess = {"speed": _median([x["speed"] for x in ss]), "run_wall_s": _median([x["run_wall_s"] for x in ss]),
                    "wall_s": _median([x["wall_s"] for x in ss]), "bus_share": _median([x["bus_share"] for x in ss]),
                    "runs": ss}
            values.update(session_speed=sess["speed"], session_run_wall_s=sess["run_wall_s"],
                          session_wall_s=sess["wall_s"], session_bus_share=sess["bus_share"])
        per[c] = {"transport": TRANSPORT[c], "encrypt": ENCRYPT[c], "credentials": CREDENTIALS[c], "throughput": tp,
                  "round_trip": rt, "query": q, "session": sess, "check": checks[c], "values": values}
    rows = []
    for rid, label, unit, better in ROWS + (SESSION_ROWS if args.session else []):
        v = {c: per[c]["values"].get(rid) for c in COLUMNS}
        rows.append({"row": rid, "label": label, "unit": unit, "better": better, **v,
                     "ratios": {ratio_name(a, b): _ratio(v[a], v[b]) for a, b in RATIOS}})
    for c in COLUMNS:
        del per[c]["values"]
    f = {"columns": list(COLUMNS), "reference": "zenoh", "ratios": [ratio_name(a, b) for a, b in RATIOS],
         "session_columns": list(SESSION_COLUMNS), "repeats": args.repeats, "messages": args.messages,
         "pings": args.pings, "queries": args.queries, "warmup": dict(WARMUP),
         "sizes": {s: {k: v for k, v in sizes[s].items() if k != "body"} for s in SIZES},
         "endpoint": "tcp/127.0.0.1:0", "pinned_cpu": pinned, "peer_cpu": peer_cpu if pinned is not None else None,
         "cpus": os.cpu_count(), "session": {"manifest": "demo", "world": "demo", "seed": 1,
                                             "duration_s": args.session_duration} if args.session else None,
         "results": per, "rows": rows}
    f["summary"] = sentences(rows)
    return f


#: a ratio within this of 1 is "about even"
EVEN = 0.05
#: the rows the comparisons weigh: the bus alone, medians
BUS_ROWS = ("throughput_scan", "throughput_patch", "round_trip_scan_median", "round_trip_patch_median", "query_median")


def _gain(row: dict, ratio: str) -> float:
    """How many times better the numerator of ``ratio`` does than its denominator in ``row`` (> 1: the numerator;
    the ratio, or 1 / it for a time)."""
    x = row["ratios"][ratio]
    return x if row["better"] == "higher" else 1 / x


def _verdict(by: dict[str, dict], num: str, den: str, who: str, names: dict[str, str] | None = None) -> str:
    """Which of the columns ``num`` and ``den`` is faster in how many of the median measures (``who``: what they
    are; ``names``: what to call them, the column's name by default)."""
    gains = [_gain(by[k], ratio_name(num, den)) for k in BUS_ROWS]
    wins = {num: sum(g > 1 + EVEN for g in gains), den: sum(g < 1 / (1 + EVEN) for g in gains)}
    even = len(gains) - wins[num] - wins[den]
    n, other, name = len(gains), {num: den, den: num}, {num: num, den: den, **(names or {})}
    lead = max(wins, key=lambda t: (wins[t], t == den))
    if wins[lead] == n:
        verdict = f"{name[lead]} is faster in all {n} median measures"
    elif wins[num] == wins[den]:
        verdict = (f"neither {who} leads: each is faster in {wins[lead]} of the {n} median measures" if wins[lead]
                   else f"neither {who} leads")
    else:
        verdict = (f"{name[lead]} is faster in {wins[lead]} of the {n} median measures, {name[other[lead]]} in "
                   f"{wins[other[lead]]}")
    if even:
        verdict += f", {even} within {EVEN:.0%} (about even)"
    return verdict


def sentences(rows: list[dict]) -> list[str]:
    """Made from the rows' numbers: one sentence on the bus alone, zeromq (PLAIN) against zenoh; one on what CURVE
    costs, zeromq+curve against zeromq (and against zenoh); one on the demo (with --session)."""
    by = {r["row"]: r for r in rows}
    out = []

    def rs(ratio: str) -> dict[str, float] | None:
        got = {k: by[k]["ratios"][ratio] for k in BUS_ROWS}
        return None if any(v is None for v in got.values()) else got

    plain, curve, curve_z = rs("zeromq/zenoh"), rs("zeromq+curve/zeromq"), rs("zeromq+curve/zenoh")
    if plain is None:
        out.append("Some measures have no figure on zenoh or zeromq (a throughput run that lost messages has no "
                   "rate): no comparison of the transports.")
    else:
        out.append(f"On the bus alone {_verdict(by, 'zeromq', 'zenoh', 'transport')}: zeromq (PLAIN) delivers "
                   f"{plain['throughput_scan']:.2f}x zenoh's messages per second at a scan's size and "
                   f"{plain['throughput_patch']:.2f}x at a patch's, and its round trips take "
                   f"{plain['round_trip_scan_median']:.2f}x zenoh's time for a scan, "
                   f"{plain['round_trip_patch_median']:.2f}x for a patch and {plain['query_median']:.2f}x for a query.")
    if curve is None or curve_z is None:
        out.append("Some measures have no figure on zeromq or zeromq+curve (a throughput run that lost messages has "
                   "no rate): no comparison of CURVE with PLAIN.")
    else:
        mechanisms = {"zeromq": "PLAIN", "zeromq+curve": "CURVE"}
        out.append(f"What CURVE costs over PLAIN: {_verdict(by, 'zeromq+curve', 'zeromq', 'mechanism', mechanisms)}; "
                   f"zeromq+curve delivers {curve['throughput_scan']:.2f}x PLAIN's messages per second at a scan's "
                   f"size and {curve['throughput_patch']:.2f}x at a patch's, and its round trips take "
                   f"{curve['round_trip_scan_median']:.2f}x PLAIN's time for a scan, "
                   f"{curve['round_trip_patch_median']:.2f}x for a patch and {curve['query_median']:.2f}x for a query "
                   f"(against zenoh: {curve_z['throughput_scan']:.2f}x and {curve_z['throughput_patch']:.2f}x the "
                   f"messages per second, {curve_z['round_trip_scan_median']:.2f}x, "
                   f"{curve_z['round_trip_patch_median']:.2f}x and {curve_z['query_median']:.2f}x the round trips).")
    speed = by.get("session_speed")
    if speed is not None and speed["ratios"]["zeromq/zenoh"] is not None:
        g = speed["ratios"]["zeromq/zenoh"]
        how = ("about as fast as" if abs(g - 1) <= EVEN else "faster than" if g > 1 else "slower than")
        out.append(f"In the demo (zenoh and zeromq only: on loopback a zeromq session is PLAIN), zeromq's session ran "
                   f"{how} zenoh's: {g:.2f}x its speed (a bus share of a scan's path of "
                   f"{_cell(by['session_bus_share']['zeromq'], '')} against "
                   f"{_cell(by['session_bus_share']['zenoh'], '')}).")
    return out


def failure(f: dict) -> str | None:
    bad = []
    for c in f["columns"]:
        res = f["results"][c]
        ch = res["check"]
        lost = {k: ch["sent"][k] - ch["delivered"][k] for k in ch["sent"] if ch["delivered"][k] != ch["sent"][k]}
        if lost:
            bad.append(f"{c} lost " + ", ".join(f"{n} of {ch['sent'][k]} {k}" for k, n in lost.items()))
        if ch["out_of_order"]:
            bad.append(f"{c} delivered {ch['out_of_order']} message(s) out of order (first: expected "
                       f"{ch['first_out_of_order'][0]}, got {ch['first_out_of_order'][1]})")
        for run in (res["session"] or {}).get("runs", []):
            if run["transport"] != res["transport"]:
                bad.append(f"the demo meant for {c} ran on {run['transport']}")
            if run["encrypted"] != res["encrypt"]:
                bad.append(f"the demo meant for {c} was {'' if run['encrypted'] else 'not '}encrypted")
    return "; ".join(bad) or None


def _cell(v: float | None, unit: str) -> str:
    if v is None:
        return "-"
    if unit == "":
        return f"{v:.3f}"
    if unit in ("s", "x"):
        return f"{v:.2f}"
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}"


def _ratio_cell(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


#: the table's ratio columns: the first two of ``RATIOS`` (the third is in the JSON and the summary)
TABLE_RATIOS = tuple(ratio_name(a, b) for a, b in RATIOS[:2])


def table(f: dict) -> list[str]:
    """The printed text of ``irmap bench bus``, from its figures."""
    pin = (f"this process pinned to CPU {f['pinned_cpu']}, the peers to CPU {f['peer_cpu']}, the routers free"
           if f["pinned_cpu"] is not None else "not pinned")
    creds = ", ".join(f"{c} {f['results'][c]['credentials']}" for c in f["columns"])
    lines = [f"irmap bench bus: {', '.join(f['columns'][:-1])} and {f['columns'][-1]} side by side on loopback, each "
             f"a router (proxy) process and two clients with fresh credentials ({creds}); {f['repeats']} round(s) in "
             f"turns; {pin}; {f['cpus']} CPUs"]
    lines += [f"  {s:<6} {f['sizes'][s]['bytes']:>6} B: {f['sizes'][s]['what']} (framework.codec.encode)"
              for s in SIZES]
    lines.append(f"  per round and column: {f['messages']} messages per size, {f['pings']} pings per size, "
                 f"{f['queries']} queries" + (f"; the demo for {f['session']['duration_s']:g} simulated s on "
                                               f"{' and '.join(f['session_columns'])}" if f["session"] else ""))
    width = max(len(r["label"]) for r in f["rows"])
    widths = {c: max(10, len(c)) for c in f["columns"]} | {q: len(q) for q in TABLE_RATIOS}
    lines.append(f"\n{'':<{width}}" + "".join(f"  {h:>{widths[h]}}" for h in (*f["columns"], *TABLE_RATIOS)))
    for r in f["rows"]:
        lines.append(f"{r['label']:<{width}}"
                     + "".join(f"  {_cell(r[c], r['unit']):>{widths[c]}}" for c in f["columns"])
                     + "".join(f"  {_ratio_cell(r['ratios'][q]):>{widths[q]}}" for q in TABLE_RATIOS))
    lines.append("throughput: the median of the rounds; round trips and queries: over every round's samples"
                 + ("; the demo: the median of its runs, on " + " and ".join(f["session_columns"]) + " only (the "
                    "sessions of one machine: on loopback zeromq is PLAIN, CURVE needs an endpoint off loopback)"
                    if f["session"] else ""))
    for c in f["columns"]:
        ch = f["results"][c]["check"]
        lines.append(f"{c}: delivered " + ", ".join(f"{ch['delivered'][k]} of {ch['sent'][k]} {k}" for k in ch["sent"])
                     + f" (warm-up included), {ch['out_of_order']} out of order")
    lines += [""] + f["summary"]
    return lines


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--messages", type=int, default=10000,
                   help="publications per size, round and column for the throughput (default 10000)")
    p.add_argument("--pings", type=int, default=1000, help="round trips per size, round and column (default 1000)")
    p.add_argument("--queries", type=int, default=1000, help="queries per round and column (default 1000)")
    p.add_argument("--repeats", type=int, default=3, help="rounds, the columns in turns in each (default 3)")
    p.add_argument("--session", action=argparse.BooleanOptionalAction, default=True,
                   help="also launch the demo on zenoh and on zeromq (PLAIN, as on loopback) once a round "
                        "(default: on)")
    p.add_argument("--session-duration", type=float, default=5.0,
                   help="simulated seconds of each demo launch (default 5)")
    p.add_argument("--no-pin", dest="pin", action="store_false",
                   help="do not pin this process and the peers to CPUs")


#: ``irmap bench bus`` (the ``irmap.benchmarks`` entry point ``bus``; framework/bench.py)
BENCHMARK = Benchmark(
    help="the bus transports side by side: zenoh, zeromq (PLAIN) and zeromq+curve (CURVE) throughput, round trips, "
         "queries, the demo",
    description="Measures Zenoh (usrpwd), ZeroMQ with PLAIN and ZeroMQ with CURVE, each with a router (proxy) "
                "process and credentials as a session has them, in turns: the throughput of one publisher to a "
                "subscriber in another process at a scan's and a patch's size, the round trip of a ping-pong at both "
                "sizes, the round trip of a query, and (--session) the demo's speed on zenoh and on zeromq (on "
                "loopback a session's zeromq is PLAIN); every row with its ratios zeromq / zenoh and "
                "zeromq+curve / zenoh. See benchmarks/README.md.",
    add_arguments=add_arguments, run=cmd_bench_bus)
