"""``irmap bench session``: whole sessions, side by side, against a session that holds only the simulator.

    irmap bench session                              # sim, demo, compare: 60 simulated s each, then the demo live
    irmap bench session --duration 300 --rounds 2    # longer, twice in turns
    irmap bench session --sessions sim demo --live 0 # no live-pace run

Each session is a shipped manifest (``demo``, ``compare``) or the simulator
alone (``sim``), launched as ``irmap launch`` launches it, on the same world,
seed and simulated time (``--world``, ``--seed``, ``--duration``); they run
one after the other, ``--rounds`` times in turns, so that a change of load on
a shared machine falls on all alike. For each it prints:

* the simulator's run time (first scan to its slowest consumer's last
  progress: ``metrics.json`` ``sim.run_wall_s``), its speed (simulated s per
  wall s), and that speed as a ratio to the simulator-only session's (whose
  run, well under a second, is the median of three);
* the session's whole wall time (process starts, imports and shutdown
  included);
* each process's CPU during the run (``nodes.<name>.cpu_s``: from the end of
  its setup to its exit, every thread) and its share of them all, and the
  launcher's own (what the session's process tree used, less its nodes);
* the bus share of a scan's path (framework/trace.py: end-to-end minus the
  learners' and the grid's handlers, over end-to-end), from every 16th scan.

``--live S`` also runs the demo at live pace (``realtime: true``, the
simulator's default ``realtime_burst``) for S simulated seconds and prints
how many cores its processes use (their run CPU over the run's wall time)
and the logger's share; then again with ``sim.realtime_burst`` set to
``--burst`` (default 1: each scan as soon as it is due), and the ratio of
the two. No test asserts these
figures: they are measured, on whatever machine runs them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from irmap.benchmarks.sim import resolve_world
from irmap.framework.bench import Benchmark, BenchError, Results, progress_bar
from irmap.framework.paths import manifest_path

SESSIONS = ("sim", "demo", "compare")
#: the simulator alone runs this many times a round (its run is short: its timing is noisy); the median is the
#: round's baseline
SIM_RUNS = 3
#: every this many scans are stamped along their path (framework/trace.py)
TRACE_EVERY = 16


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def default_burst() -> int:
    """The simulator's default ``realtime_burst``: how the shipped manifests run at live pace."""
    from irmap.sim_pybullet.node import Config  # its config only: it imports no PyBullet

    return int(Config.model_fields["realtime_burst"].default)


def manifest(name: str, world: Path, duration: float, seed: int, realtime: bool = False,
             burst: int = 1) -> dict[str, Any]:
    """The session ``name`` as a manifest of absolute paths, on ``world`` for ``duration`` simulated s
    (at live pace with ``realtime``, in bursts of ``burst`` scans)."""
    if name == "sim":
        return {"session": "bench-sim", "nodes": {"sim": {"kind": "sim", "ends_session": True, "config": {
            "world": str(world), "duration_s": duration, "seed": seed, "realtime": realtime}}}}
    src = manifest_path(name)
    sets = [f"sim.world={world}", f"sim.duration_s={duration}", f"sim.seed={seed}", f"sim.realtime={str(realtime).lower()}",
            f"sim.realtime_burst={burst}"]
    raw = yaml.safe_load(src.read_text())
    for node, spec in raw["nodes"].items():
        if "world" in (spec.get("config") or {}) and node != "sim":
            sets.append(f"{node}.world={world}")
    args = [sys.executable, "-m", "irmap.framework.cli", "check", str(src), "--json"]
    for s in sets:
        args += ["--set", s]
    done = subprocess.run(args, capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        raise BenchError(f"bench session: {src} does not check with {' '.join(sets)}", [done.stderr.strip()])
    checked = json.loads(done.stdout)
    for node, spec in raw["nodes"].items():
        spec["config"] = checked["nodes"][node]["config"]  # every path absolute: it runs from anywhere
    raw["session"] = f"bench-{name}"
    return raw


def run_session(name: str, spec: dict[str, Any], folder: Path) -> dict[str, Any]:
    """Launch one session; its times, each process's CPU and the path of its scans."""
    from irmap.framework.trace import scan_path, weighted_share

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = folder / name
    env = dict(os.environ, CI="1", IRMAP_STATE_DIR=str(folder / f"state-{name}"), IRMAP_TRACE_EVERY=str(TRACE_EVERY))
    cpu0, t0 = _children_cpu(), time.monotonic()
    done = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(path), "--out", str(out), "-q"],
                          capture_output=True, text=True, timeout=3600, env=env)
    wall, tree_cpu = time.monotonic() - t0, _children_cpu() - cpu0
    if done.returncode != 0:
        raise BenchError(f"bench session: the {name} session failed (exit {done.returncode})",
                         [(done.stdout + done.stderr).strip()[-2000:]])
    m = json.loads((out / "metrics.json").read_text())
    cpu = {n: part.get("cpu_s") for n, part in (m.get("nodes") or {}).items() if part.get("cpu_s") is not None}
    run_wall, simulated = m["sim"]["run_wall_s"], m["sim"]["simulated_s"]
    paths = scan_path(out)
    e2e = [p["median_ms"]["e2e"] for p in paths.values()]
    return {"session": name, "wall_s": wall, "run_wall_s": run_wall, "simulated_s": simulated,
            "speed": simulated / run_wall, "scans": m["scans_published"], "cpu_s": cpu,
            "launcher_cpu_s": max(0.0, tree_cpu - sum(cpu.values())), "tree_cpu_s": tree_cpu,
            "bus_share": weighted_share(paths),
            "median_e2e_ms": sorted(e2e)[len(e2e) // 2] if e2e else None, "paths": paths}


def cmd_bench_session(args: argparse.Namespace) -> Results:
    unknown = [s for s in args.sessions if s not in SESSIONS]
    if unknown:
        raise BenchError(f"bench session: unknown session(s) {', '.join(unknown)}", [f"known: {', '.join(SESSIONS)}"])
    if not args.duration > 0 or args.rounds < 1 or args.live < 0 or not 1 <= args.burst <= 64:
        raise BenchError("bench session: --duration must be > 0, --rounds >= 1, --live >= 0, --burst 1 to 64")
    world = resolve_world(args.world).resolve()
    names = list(dict.fromkeys(["sim", *args.sessions]))  # the simulator alone first: ratios are to it
    specs = {n: manifest(n, world, args.duration, args.seed) for n in names}
    runs: dict[str, list[dict]] = {n: [] for n in names}
    live, bursts = None, list(dict.fromkeys([default_burst(), args.burst]))
    with tempfile.TemporaryDirectory(prefix="irmap-bench-session-") as tmp, \
            progress_bar(len(names) * args.rounds + (len(bursts) if args.live else 0), "bench session", "session",
                         quiet=args.quiet) as bar:
        for r in range(args.rounds):
            for n in names:
                if n == "sim":  # a run of well under a second: the median of SIM_RUNS is the round's baseline
                    tries = sorted((run_session(n, specs[n], Path(tmp) / f"r{r}-{k}") for k in range(SIM_RUNS)),
                                   key=lambda x: x["speed"])
                    runs[n].append(tries[len(tries) // 2])
                else:
                    runs[n].append(run_session(n, specs[n], Path(tmp) / f"r{r}"))
                bar.update(1)
        for burst in bursts if args.live else ():
            spec = manifest("demo", world, args.live, args.seed, realtime=True, burst=burst)
            run = run_session("demo", spec, Path(tmp) / f"live{burst}")
            run["burst"] = burst
            run["cores"] = sum(run["cpu_s"].values()) / run["run_wall_s"]
            run["logger_share"] = run["cpu_s"].get("rerun", 0.0) / max(1e-9, sum(run["cpu_s"].values()))
            live = live or run  # the first: as the shipped manifests run (the simulator's default burst)
            if run is not live:
                live["burst_run"] = run
            bar.update(1)
    base = [x["speed"] for x in runs["sim"]]
    sessions = []
    for n in names:
        rs = runs[n]
        sessions.append({"session": n, "runs": rs, "speed": [x["speed"] for x in rs],
                         "ratio": [x["speed"] / b for x, b in zip(rs, base)]})
    figures = {"world": str(world), "seed": args.seed, "duration_s": args.duration, "rounds": args.rounds,
               "cpus": os.cpu_count(), "trace_every": TRACE_EVERY, "sessions": sessions, "live": live}
    return Results(figures, table(figures))


def _cpu_line(run: dict) -> str:
    total = sum(run["cpu_s"].values()) or 1e-9
    parts = sorted(run["cpu_s"].items(), key=lambda kv: -kv[1])
    return ", ".join(f"{k} {v:.2f} s ({v / total:.0%})" for k, v in parts) + f"; launcher {run['launcher_cpu_s']:.2f} s"


def table(f: dict) -> list[str]:
    """The printed text of ``irmap bench session``, from its figures."""
    lines = [f"irmap bench session: {Path(f['world']).name}, seed {f['seed']}, {f['duration_s']:g} simulated s per "
             f"session, {f['rounds']} round(s) in turns, {f['cpus']} CPUs; speed = simulated s / run wall s"]
    lines.append(f"\n{'session':<9} {'run wall s':>10} {'speed':>8} {'ratio to sim':>12} {'session wall s':>14} "
                 f"{'bus share':>9} {'e2e ms':>7}")
    for s in f["sessions"]:
        for x, ratio in zip(s["runs"], s["ratio"]):
            share = f"{x['bus_share']:.2f}" if x["bus_share"] is not None else "-"
            e2e = f"{x['median_e2e_ms']:.1f}" if x["median_e2e_ms"] is not None else "-"
            lines.append(f"{s['session']:<9} {x['run_wall_s']:>10.2f} {x['speed']:>8.1f} {ratio:>12.3f} "
                         f"{x['wall_s']:>14.1f} {share:>9} {e2e:>7}")
    lines.append("\nCPU during the run, per process (share of the nodes' total), last round:")
    for s in f["sessions"]:
        lines.append(f"  {s['session']}: {_cpu_line(s['runs'][-1])}")
    if f["live"]:
        lv = f["live"]
        share = f"{lv['bus_share']:.2f}" if lv["bus_share"] is not None else "-"
        lines.append(f"\nlive pace (realtime: true, sim.realtime_burst={lv['burst']}, the default), demo, "
                     f"{lv['simulated_s']:g} simulated s in {lv['run_wall_s']:.1f} s: "
                     f"{lv['cores']:.3f} cores in all, the logger {lv['logger_share']:.1%} of them; bus share {share}")
        lines.append(f"  {_cpu_line(lv)}")
        b = lv.get("burst_run")
        if b:
            lines.append(f"  with sim.realtime_burst={b['burst']}: {b['cores']:.3f} cores "
                         f"({b['cores'] / lv['cores']:.2f} of the default's), the logger {b['logger_share']:.1%}")
    lines.append("bus share: (end-to-end - learner and grid handlers) / end-to-end, over every "
                 f"{f['trace_every']}th scan (framework/trace.py)")
    return lines


def add_arguments(s: argparse.ArgumentParser) -> None:
    s.add_argument("--sessions", nargs="+", default=list(SESSIONS[1:]), metavar="NAME",
                   help="sessions besides the simulator alone: demo, compare (default both)")
    s.add_argument("--world", default="demo", help="world name in deploy/worlds/ or a world file (default demo)")
    s.add_argument("--duration", type=float, default=60.0, help="simulated seconds per session (default 60)")
    s.add_argument("--seed", type=int, default=1, help="simulation seed (default 1)")
    s.add_argument("--rounds", type=int, default=1, help="run every session this many times, in turns (default 1)")
    s.add_argument("--burst", type=int, default=1,
                   help="the live run, at the simulator's default burst, again with sim.realtime_burst this "
                        "(default 1: each scan as soon as it is due)")
    s.add_argument("--live", type=float, default=20.0,
                   help="also run the demo at live pace for this many simulated s and measure its cores "
                        "(default 20; 0: skip)")


#: ``irmap bench session`` (the ``irmap.benchmarks`` entry point ``session``; framework/bench.py)
BENCHMARK = Benchmark(
    help="whole sessions against the simulator alone: speed ratio, CPU per process, bus share",
    description="Runs the simulator alone, the demo and the compare session on the same world, seed and "
                "simulated time, in turns, and prints each one's speed as a ratio to the simulator alone, "
                "each process's CPU and the bus share of a scan's path; --live also measures the demo's cores "
                "at live pace. See benchmarks/README.md and docs/performance.md.",
    add_arguments=add_arguments, run=cmd_bench_session)
