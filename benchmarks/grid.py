"""``irmap bench grid``: patches the grid service integrates per second, for one learner stream on one core.

    irmap bench grid                              # 20000 patches of each kind, in process and through the bus
    irmap bench grid --patches 2000 --no-bus      # TiledGrid.integrate only
    irmap bench grid --learner nn_plus --window 32

The patches are the two kinds a grid is sent, made from the scans of one
simulated run of the wanderer in ``--world``: ``classic`` (the hand-written
model, ``plugins.classic`` with ``deploy/range_model.json``: the cells the nine
beams cross, a few dozen) and the learner's (``--learner``, default ``nn``,
as ``onnx_learner`` sends it: log-odds for every cell in range, several
hundred). Three ways of integrating them run in turns of ``--turn`` patches,
kind after kind and mode after mode (both orders rotating), so that a change
of load on a shared machine falls on all of them alike (the first turn is a
warm-up and not counted):

* **integrate**: :meth:`framework.mapping.occupancy.TiledGrid.integrate` in this
  process, what the grid does with a patch once it has it;
* **decode + integrate**: the same after :func:`framework.codec.decode_as` of
  the encoded message, what the grid's node thread and its bus thread do;
* **bus**: a real ``grid`` node (one stream, ``bench``, and the world, so that
  its 1 Hz snapshots and live fitness cost what they cost in a session),
  started by ``irmap launch`` on a manifest with that node only. This
  process is a Zenoh client of the launcher's router on loopback, publishes
  the patches, encoded before each turn, as fast as the simulator's flow
  control would (``docs/protocol.md``, section 7: at most ``--window``
  published and not yet reported in the grid's ``Progress``), and times each
  turn from its first publish to the ``Progress`` of its last patch. The
  pipeline's fill and drain at the ends of a turn count against it, so
  with turns of hundreds of patches this under-states the rate by well under
  1 %. The grid integrates every patch once: its ``scans_integrated`` is
  checked against the number sent.

This process is pinned to one CPU and the grid node's process (every thread)
to another, when there are two; the router (the launcher) is left free.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from irmap.framework.bench import Benchmark, BenchError, Results, pin_one_cpu, progress_bar
from irmap.framework.errors import LaunchError
from irmap.framework.node import BATCH_MAX
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import STEP_S
from irmap.framework.paths import shipped

#: the classic model's range model, as the shipped sessions serve it
RANGE_MODEL = shipped("range_model.json")
DEFAULT_WORLD = "test_unstructured"
#: the grid's one stream (the ``learner`` of every patch sent)
STREAM = "bench"
MODES = ("integrate", "decode + integrate", "bus")


def sim_default(field: str):
    """A default of the ``sim`` kind's config (its flow control: ``window``, ``stall_timeout_s``; docs/protocol.md,
    section 7), which this benchmark's publisher follows as the simulator does."""
    from irmap.sim_pybullet.node import Config  # its config only: it imports no PyBullet

    return Config.model_fields[field].default


def make_patches(ir: np.ndarray, pose: np.ndarray, learner: Path, resolution: float) -> dict[str, list]:
    """Per kind, one (cells int32[N, 2], logodds float32[N]) per scan: what classic and the learner send."""
    from irmap.learners_onnx.contract import load_model
    from irmap.learners_onnx.features import cells_in_range
    from irmap.plugins.classic import Config, build_ism
    from irmap.learners_onnx.ism import IsmParams, scan_logodds

    ism, _ = build_ism(Config(resolution=resolution, range_model=RANGE_MODEL if RANGE_MODEL.is_file() else None))
    m = load_model(learner, resolution=resolution)
    classic, learned = [], []
    for r, p in zip(ir, pose):
        classic.append(ism.patch(r, p))
        cells = cells_in_range(p, resolution)
        prob = m.predict(m.feature_set.compute(r, p, cells, resolution, m.feature_params))
        # every cell in range (no dead zone): the largest patch a learner sends
        learned.append((cells, scan_logodds(prob, m.class_prior, IsmParams())[0]))
    return {"classic": classic, learner.stem: learned}


def encode_block(patches: list, first_seq: int, resolution: float, robot: str) -> list[bytes]:
    from irmap.framework import codec
    from irmap.framework.messages import IsmPatch

    return [codec.encode(IsmPatch(robot=robot, seq=first_seq + k, learner=STREAM, model_hash="bench",
                                  resolution=resolution, cells=c, logodds=l))[0] for k, (c, l) in enumerate(patches)]


def grid_config(world: Path | None, resolution: float):
    """The config of the benchmark's grid node: the ``grid`` kind's own (one stream, the world), its defaults."""
    from irmap.plugins.grid import Config

    return Config(learners=[STREAM], world=None if world is None else Path(world).resolve(), resolution=resolution)


def grid_manifest(session: str, endpoint: str, config) -> dict:
    """The session the bus mode launches: one node of the ``grid`` kind with ``config``, on a router at ``endpoint``."""
    return {"session": session, "bus": {"listen": [endpoint]},
            "nodes": {"grid": {"kind": "grid", "config": config.model_dump(mode="json", exclude_defaults=True)}}}


class LaunchedGrid:
    """A session of one real ``grid`` node, started by ``irmap launch`` on a manifest written here; this process
    is a client of its router, and publishes to the grid as a learner would."""

    def __init__(self, world: Path, resolution: float, window: int, workdir: Path, cpus: set[int] | None,
                 batch: int = 1):
        import yaml

        from irmap.framework.bus import free_port

        self.session = f"bench-grid-{os.getpid()}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.window, self.batch, self.out = window, batch, workdir / "out"
        self.config = grid_config(world, resolution)
        self.stall_s = float(sim_default("stall_timeout_s"))
        manifest = workdir / "grid.yaml"
        manifest.write_text(yaml.safe_dump(grid_manifest(self.session, self.endpoint, self.config), sort_keys=False))
        self.log = workdir / "launch.log"
        # the launcher (the router) gets every CPU this process was given, not the one it is pinned to
        mine = os.sched_getaffinity(0) if cpus else None
        if cpus:
            os.sched_setaffinity(0, cpus)
        try:
            with open(self.log, "w") as log:
                self.proc = subprocess.Popen(
                    [sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(self.out),
                     "--log-level", "WARNING"], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        finally:
            if mine:
                os.sched_setaffinity(0, mine)
        self.acked, self.pid = -1, None
        self._cond = threading.Condition()
        self.bus = None

    def _fail(self, what: str) -> LaunchError:
        tail = self.log.read_text(errors="replace").strip().splitlines()[-15:]
        return LaunchError(f"bench grid: {what}", tail or ["(the launcher printed nothing)"])

    def _entry(self):
        from irmap.framework.sessions import find

        try:
            return find(self.session)
        except LaunchError:
            return None

    def connect(self, timeout: float) -> None:
        from irmap.framework import codec
        from irmap.framework.bus import Bus
        from irmap.framework.messages import IsmPatch, NodeStatus, Progress, liveliness_key

        def on_progress(sample) -> None:
            seq = codec.decode_as(Progress, sample.payload).seq
            with self._cond:
                self.acked = max(self.acked, seq)
                self._cond.notify_all()

        def on_status(sample) -> None:
            msg = codec.decode_as(NodeStatus, sample.payload)
            if msg.node == "grid":
                self.pid = msg.pid

        deadline = time.monotonic() + timeout
        # the launcher's router accepts only its session's credentials: from its registry entry
        while (entry := self._entry()) is None:
            if self.proc.poll() is not None:
                raise self._fail(f"the launcher exited with code {self.proc.returncode} before it registered")
            if time.monotonic() > deadline:
                raise self._fail(f"the launcher had not registered session {self.session!r} after {timeout:g} s")
            time.sleep(0.1)
        self.bus = Bus.client([self.endpoint], auth=entry.credentials)
        self.bus.subscribe(Progress.key_pattern(self.session, robot=self.config.robot, node="grid"), on_progress)
        self.bus.subscribe(NodeStatus.key_pattern(self.session, node="grid"), on_status)
        while self.pid is None or not self.bus.alive(liveliness_key(self.session, "grid"), timeout=0.5):
            if self.proc.poll() is not None:
                raise self._fail(f"the launcher exited with code {self.proc.returncode} before the grid was alive")
            if time.monotonic() > deadline:
                raise self._fail(f"the grid node was not alive after {timeout:g} s")
            time.sleep(0.1)
        self.key = IsmPatch.key_pattern(self.session, robot=self.config.robot, learner=STREAM)

    def pin(self, cpu: int) -> None:
        """Pin every thread of the grid node's process to ``cpu`` (threads started later inherit it)."""
        for tid in os.listdir(f"/proc/{self.pid}/task"):
            try:
                os.sched_setaffinity(int(tid), {cpu})
            except OSError:  # a thread that has just ended
                pass

    def cpu_s(self) -> np.ndarray:
        """CPU seconds (every thread, user and system) used so far by the grid node, the launcher (the
        router) and this process."""
        out = []
        for pid in (self.pid, self.proc.pid):
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            out.append((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"))
        return np.array([*out, time.process_time()])

    def send(self, payloads: list[bytes], first_seq: int) -> tuple[float, np.ndarray]:
        """Publish the block within the window: seconds from its first publish to its last patch's Progress,
        and the CPU seconds used meanwhile (:meth:`cpu_s`)."""
        from irmap.framework.codec import encode_batch, encoding_of
        from irmap.framework.messages import IsmPatch

        enc, last = encoding_of(IsmPatch), first_seq + len(payloads) - 1
        c0, t0 = self.cpu_s(), time.perf_counter()
        for k in range(0, len(payloads), self.batch):  # each batch once it fits in the window, as the simulator
            chunk = payloads[k:k + self.batch]
            self._wait(first_seq + k + len(chunk) - 1 - self.window)
            if len(chunk) == 1:
                self.bus.publish(self.key, chunk[0], enc)
            else:
                self.bus.publish(self.key, *encode_batch(IsmPatch, chunk))
        self._wait(last)
        return time.perf_counter() - t0, self.cpu_s() - c0

    def _wait(self, seq: int) -> None:
        with self._cond:
            while self.acked < seq:
                before = self.acked
                if not self._cond.wait(timeout=self.stall_s) and self.acked == before:
                    raise self._fail(f"no progress from the grid for {self.stall_s:g} s (acked {before}, "
                                     f"waiting for {seq})")

    def stop(self) -> dict:
        """Stop the session (SIGINT to the launcher, which stops the grid) and return the stream's metrics."""
        import json

        if self.bus is not None:
            self.bus.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        try:
            return json.loads((self.out / "metrics.json").read_text())["streams"][STREAM]
        except (OSError, ValueError, KeyError):
            return {}


def measure(patches: dict[str, list], n: int, turn: int, window: int, world: Path | None,
            resolution: float = PAPER_RESOLUTION, grid_cpu: int | None = None,
            cpus: set[int] | None = None, *, quiet: bool = False, batch: int = 1) -> tuple[dict, dict]:
    """Seconds and cells per (kind, mode), the modes in turns; and the grid node's stream metrics (bus only)."""
    from irmap.framework import codec
    from irmap.framework.messages import IsmPatch
    from irmap.framework.mapping.occupancy import TiledGrid

    kinds, modes = list(patches), [m for m in MODES if world is not None or m != "bus"]
    grids = {(k, m): TiledGrid(resolution) for k in kinds for m in modes}
    # seconds, patches, cells, CPU seconds of (grid, router, this process)
    acc = {(k, m): [0.0, 0, 0, np.zeros(3)] for k in kinds for m in modes}
    n_turns = 1 + -(-n // turn)  # the first is a warm-up
    with tempfile.TemporaryDirectory(prefix="irmap-bench-grid-") as tmp:
        node = LaunchedGrid(world, resolution, window, Path(tmp), cpus, batch) if "bus" in modes else None
        robot = (node.config if node is not None else grid_config(world, resolution)).robot
        try:
            if node is not None:
                node.connect(timeout=60.0)
                if grid_cpu is not None:
                    node.pin(grid_cpu)
            seq, used = 0, dict.fromkeys(kinds, 0)
            with progress_bar(n_turns * len(kinds), "grid", "turn", quiet=quiet) as bar:
                for t in range(n_turns):
                    for kind in kinds[t % len(kinds):] + kinds[:t % len(kinds)]:
                        size = turn if t == 0 else min(turn, n - (t - 1) * turn)
                        src = patches[kind]
                        block = [src[(used[kind] + k) % len(src)] for k in range(size)]
                        used[kind] += size
                        payloads = encode_block(block, seq, resolution, robot)
                        cells = sum(len(c) for c, _ in block)
                        for mode in modes[t % len(modes):] + modes[:t % len(modes)]:  # none always first
                            g = grids[kind, mode]
                            t0 = time.perf_counter()
                            if mode == "integrate":
                                for c, l in block:
                                    g.integrate(c, l)
                            elif mode == "decode + integrate":
                                for p in payloads:
                                    msg = codec.decode_as(IsmPatch, p)
                                    g.integrate(msg.cells, msg.logodds)
                            dt, cpu = (node.send(payloads, seq) if mode == "bus"
                                       else (time.perf_counter() - t0, np.zeros(3)))
                            if t:
                                a = acc[kind, mode]
                                a[0] += dt
                                a[1] += size
                                a[2] += cells
                                a[3] += cpu
                        seq += size
                        bar.update(1)
        finally:
            metrics = node.stop() if node is not None else {}
    if node is not None:
        metrics["sent"] = seq
    return acc, metrics


def summary(acc: dict, patches: dict[str, list]) -> list[dict]:
    """Per kind of patch, the figures of its row: rates per mode, and for the bus its ratio and CPU shares."""
    rows = []
    for kind in patches:
        modes = {m: {"patches_per_s": a[1] / a[0], "mcells_per_s": a[2] / a[0] / 1e6}
                 for m in MODES if (a := acc.get((kind, m)))}
        row = {"kind": kind, "cells_per_patch": float(np.median([len(c) for c, _ in patches[kind]])), "modes": modes}
        if "bus" in modes:
            s, _, _, cpu = acc[kind, "bus"]
            busy = cpu / s
            row["bus_over_integrate"] = modes["bus"]["patches_per_s"] / modes["integrate"]["patches_per_s"]
            row["cpu_busy"] = {"grid": float(busy[0]), "router": float(busy[1]), "this": float(busy[2])}
        rows.append(row)
    return rows


def table(rows: list[dict]) -> list[str]:
    """The printed table, one line per kind of patch."""
    modes = [m for m in MODES if m in rows[0]["modes"]]
    bus = "bus" in modes
    head1 = f"{'':<9} {'cells':>6}" + "".join(f"  {m:>22}" for m in modes)
    head1 += f"  {'bus /':>9}  {'CPU busy':>19}" if bus else ""
    head2 = f"{'patches':<9} {'/patch':>6}" + "".join(f"  {'patches/s':>10} {'Mcells/s':>11}" for _ in modes)
    head2 += f"  {'integrate':>9}  {'grid':>5} {'router':>6} {'this':>6}" if bus else ""
    lines = [head1, head2]
    for r in rows:
        line = f"{r['kind']:<9} {r['cells_per_patch']:>6.0f}" + "".join(
            f"  {r['modes'][m]['patches_per_s']:>10.0f} {r['modes'][m]['mcells_per_s']:>11.3f}" for m in modes)
        if bus:
            busy = r["cpu_busy"]
            line += (f"  {r['bus_over_integrate']:>9.2f}  {busy['grid']:>5.0%} {busy['router']:>6.0%} "
                     f"{busy['this']:>6.0%}")
        lines.append(line)
    return lines


def cmd_bench_grid(args: argparse.Namespace) -> Results:
    from irmap.benchmarks.learners import record_scans, resolve_models
    from irmap.benchmarks.sim import resolve_world
    from irmap.framework.mapping.world import load_world

    from irmap.sim_pybullet.node import scan_batch  # its config only: it imports no PyBullet

    if args.batch is None:  # as the simulator batches its scans with this window, and so a learner its patches
        args.batch = scan_batch(args.window)
    if args.patches < 1 or args.turn < 1 or args.window < 1 or args.batch < 1 or not args.duration > 0:
        raise BenchError("bench grid: --patches, --turn, --window, --batch and --duration must be > 0")
    if args.batch > args.window:
        raise BenchError(f"bench grid: --batch {args.batch} does not fit in --window {args.window}")
    (_, learner), = resolve_models([args.learner])
    world = resolve_world(args.world).resolve()
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    cpu = pin_one_cpu() if args.pin else None
    grid_cpu = max(allowed) if cpu is not None and allowed and len(allowed) > 1 else cpu
    ir, pose = record_scans(load_world(world), args.duration, args.seed, quiet=args.quiet)
    patches = make_patches(ir, pose, learner, PAPER_RESOLUTION)
    acc, metrics = measure(patches, args.patches, args.turn, args.window, None if args.no_bus else world,
                           PAPER_RESOLUTION, grid_cpu, allowed if cpu is not None else None, quiet=args.quiet,
                           batch=args.batch)
    bus = not args.no_bus
    f = {"world": world.stem, "duration_s": args.duration, "seed": args.seed, "scans": len(ir),
         "classic_range_model": str(RANGE_MODEL) if RANGE_MODEL.is_file() else None, "learner": learner.stem,
         "patches": args.patches, "turn": args.turn, "window": args.window if bus else None,
         "batch": args.batch if bus else None,
         "pinned_cpu": cpu, "grid_cpu": grid_cpu if bus and cpu is not None else None, "cpus": os.cpu_count(),
         "kinds": summary(acc, patches),
         "grid_node": {"sent": metrics["sent"], **{k: metrics.get(k) for k in
                                                  ("scans_integrated", "scans_duplicated", "patches_rejected")}}
         if metrics else None}
    where = "not pinned" if cpu is None else (
        f"this process pinned to CPU {cpu}" + (f", the grid node to CPU {grid_cpu}, the router (launcher) free"
                                               if bus else ""))
    lines = [f"irmap bench grid: patches of {f['scans']} scans of {f['world']} ({f['duration_s']:g} simulated s, "
             f"seed {f['seed']}): classic ({'deploy/range_model.json' if f['classic_range_model'] else 'lookup table'}) "
             f"and {f['learner']} (every cell in range); {f['patches']} of each kind, in turns of {f['turn']}"
             + (f", window {f['window']}, batches of {f['batch']}" if bus else "")
             + f"; {where}; {f['cpus']} CPUs on this machine",
             "", *table(f["kinds"]),
             "integrate: TiledGrid.integrate in this process; decode + integrate: codec.decode_as first"
             + ("; bus: a grid node fed over Zenoh, timed by its Progress; bus / integrate: ratio of patches/s; CPU "
                "busy: CPU time of the grid node's process, the launcher's (the router) and this one (the "
                "publisher) over the bus turns' time" if bus else "")]
    failure = None
    if (g := f["grid_node"]) is not None:
        lines.append(f"grid node: integrated {g['scans_integrated']} of the {g['sent']} patches sent (warm-up "
                     f"included), {g['scans_duplicated']} duplicated, {g['patches_rejected']} rejected")
        if g["scans_integrated"] != g["sent"]:
            failure = f"the grid node integrated {g['scans_integrated']} of the {g['sent']} patches sent"
    return Results(f, lines, failure)


def add_arguments(p: argparse.ArgumentParser) -> None:
    window = int(sim_default("window"))
    p.add_argument("--patches", type=int, default=20000, help="patches of each kind measured per mode (default 20000)")
    p.add_argument("--turn", type=int, default=500, help="patches per turn (default 500)")
    p.add_argument("--window", type=int, default=window,
                   help=f"patches published and not yet in the grid's Progress, at most (default {window}, "
                        "the simulator's)")
    p.add_argument("--batch", type=int, default=None,
                   help=f"patches per sample on the bus (docs/protocol.md 7c; default as the simulator batches its "
                        f"scans, and so a learner its patches: half the window, at most {BATCH_MAX}; 1: one a sample)")
    p.add_argument("--learner", default="nn", metavar="MODEL",
                   help="the learner whose patches are sent: a shipped model's name or an .onnx file (default nn)")
    p.add_argument("--world", default=DEFAULT_WORLD,
                   help=f"world of the scans and of the grid node (default {DEFAULT_WORLD})")
    p.add_argument("--duration", type=float, default=20.0,
                   help=f"simulated seconds of scans the patches are made from, one per {STEP_S * 1e3:g} ms "
                        "(default 20; the patches cycle through them)")
    p.add_argument("--seed", type=int, default=1, help="simulation seed (default 1)")
    p.add_argument("--no-bus", action="store_true", help="in process only: start no grid node")
    p.add_argument("--no-pin", dest="pin", action="store_false", help="pin no process to a CPU")


#: ``irmap bench grid`` (the ``irmap.benchmarks`` entry point ``grid``; framework/bench.py)
BENCHMARK = Benchmark(
    help="patches per second the grid integrates for one learner stream: in process and through the bus",
    description="""\
    irmap bench grid                              # 20000 patches of each kind, in process and through the bus
    irmap bench grid --patches 2000 --no-bus      # TiledGrid.integrate only
    irmap bench grid --learner nn_plus --window 32

Patches of the two kinds a grid is sent, made from the scans of one simulated run in --world: classic's (the
cells the nine beams cross) and a learner's (every cell in range). Three modes run in turns of --turn patches:
integrate (TiledGrid.integrate in this process), decode + integrate (codec.decode_as first), and bus: a real
grid node started by `irmap launch`, fed the encoded patches over a Zenoh router on loopback within the
simulator's flow-control window and timed by its Progress messages. This process and the grid node are each
pinned to a CPU. Prints patches/s and cells/s per kind and mode, and the bus's ratio to integrate. See
benchmarks/README.md.""",
    add_arguments=add_arguments, run=cmd_bench_grid)
