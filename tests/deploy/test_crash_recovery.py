"""No scan lost when any one node crashes or hangs: real sessions, real SIGKILL and SIGSTOP.

Each disturbed run is compared with an undisturbed one of the same manifest
and seed: the session ends 0, every stream integrates each of the 1250
published scans exactly once, and every map is bit for bit the same. The
victim is hit mid-run (after the grid's first checkpoint, at 128 scans, and
its log says where it resumed). docs/reliability.md lists the figures.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_until

from irmap.framework.replay import CHECKPOINT_LEAD

REPO = Path(__file__).resolve().parents[2]
SCANS = 1250  # 20 simulated s, one scan per 16 ms step

MANIFEST = """\
session: {session}
nodes:
  sim:
    kind: sim
    ends_session: true
    restart: {{policy: on-failure}}
    config:
      world: {repo}/deploy/worlds/demo.yaml
      duration_s: 20
      seed: 1
      realtime: {realtime}
      consumers: [classic, nn, grid]
  classic:
    kind: classic
    restart: {{policy: on-failure}}
    config: {{range_model: {repo}/deploy/range_model.json}}
  nn:
    kind: onnx_learner
    restart: {{policy: on-failure}}
    config: {{model: {repo}/learners_onnx/models/nn.onnx}}
  grid:
    kind: grid
    restart: {{policy: on-failure}}
    config:
      learners: [classic, nn]
      world: {repo}/deploy/worlds/demo.yaml
"""


def start(tmp: Path, session: str, realtime: bool = False, *sets: str) -> tuple[subprocess.Popen, Path, Path]:
    manifest = tmp / f"{session}.yaml"
    manifest.write_text(MANIFEST.format(session=session, repo=REPO, realtime=str(realtime).lower()))
    out = tmp / session
    log = tmp / f"{session}.log"
    # a registry of its own: a module-scoped fixture runs before the autouse one that sets it
    env = dict(os.environ, IRMAP_STATE_DIR=str(tmp / f"state-{session}"))
    proc = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(out),
                             *(a for v in sets for a in ("--set", v))],
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, cwd=REPO, env=env)
    return proc, out, log


def pid_of(out: Path, node: str) -> int:
    hb = out / ".run" / f"{node}.hb.json"
    return wait_until(lambda: hb.exists() and json.loads(hb.read_text() or "{}").get("pid"), 60, f"{node} alive")


def maps(out: Path) -> dict[str, dict[str, np.ndarray]]:
    """Each learner's final map, and the scan log (every scan published, once each: the same bytes)."""
    got = {}
    for learner in ("classic", "nn"):
        with np.load(out / "maps" / f"{learner}.npz") as z:
            got[learner] = {k: z[k] for k in z.files}
    got["scans.irlog"] = {"bytes": np.frombuffer((out / "scans.irlog").read_bytes(), np.uint8)}
    return got


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("undisturbed")
    proc, out, log = start(tmp, "calm")
    assert proc.wait(timeout=300) == 0, log.read_text()
    return maps(out)


def hang_report(proc: subprocess.Popen, out: Path, log: Path) -> str:
    """What a hung session was doing: every process's stacks (SIGUSR1, framework/runner.py and the launcher), then
    the ends of the session's log and of each node's."""
    for hb in (out / ".run").glob("*.hb.json"):
        try:
            pid = int(json.loads(hb.read_text() or "{}")["pid"])
            # only a node's runner still there (it dumps its stacks): a pid since reused is left alone
            if b"irmap.framework.runner" in Path(f"/proc/{pid}/cmdline").read_bytes():
                os.kill(pid, signal.SIGUSR1)
        except (KeyError, ValueError, TypeError, OSError):
            pass
    proc.send_signal(signal.SIGUSR1)
    time.sleep(1.0)
    return log.read_text()[-20000:] + "".join(f"\n--- {f.name} ---\n" + f.read_text()[-6000:]
                                             for f in sorted((out / "logs").glob("*.log")))


#: a test's wall-clock budget for its session, under pytest's own timeout (pyproject.toml): a hang is reported
SESSION_BUDGET_S = 120


def disturbed(tmp: Path, victim: str, sig: int, realtime: bool = False, *sets: str) -> tuple[Path, str]:
    t0 = time.monotonic()
    proc, out, log = start(tmp, f"hit-{victim}", realtime, *sets)
    try:
        pid = pid_of(out, victim)
        # mid-run: once the grid has checkpointed (128 scans), well before the 1250th
        wait_until(lambda: (out / "state" / "grid" / "checkpoint.npz").exists(), 120, "the grid's first checkpoint")
        os.kill(pid, sig)
        left = max(10.0, SESSION_BUDGET_S - (time.monotonic() - t0))
        try:
            rc = proc.wait(timeout=left)  # under pytest's own timeout: a hang shows the session's logs, not a stack
        except subprocess.TimeoutExpired:
            pytest.fail(f"the session did not end {left:.0f} s after {victim} was hit:\n{hang_report(proc, out, log)}")
    finally:
        if proc.poll() is None:
            proc.kill()
        if sig == signal.SIGSTOP:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
    text = log.read_text()
    assert rc == 0, text
    return out, text


def assert_nothing_lost(out: Path, undisturbed, victim: str, reason: str) -> None:
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans_published"] == SCANS
    for name in ("classic", "nn"):
        s = m["streams"][name]
        assert (s["scans_integrated"], s["scans_lost"]) == (SCANS, 0), s
    assert m["nodes"][victim]["restarts"] == 1 and m["nodes"][victim]["restart_reasons"] == [reason]
    got = maps(out)
    for learner, arrays in undisturbed.items():
        for key, want in arrays.items():
            assert np.array_equal(got[learner][key], want), f"{learner}.{key} differs from the undisturbed run"


@pytest.mark.parametrize("victim", ["grid", "nn", "classic", "sim"])
def test_sigkill_of_any_one_node_loses_nothing_and_changes_no_bit(tmp_path, undisturbed, victim):
    out, text = disturbed(tmp_path, victim, signal.SIGKILL)
    assert f"{victim} exited (signal 9); restarting" in text
    assert_nothing_lost(out, undisturbed, victim, "signal 9")
    log = (out / "logs" / f"{victim}.log").read_text()  # the node's own log file, both processes in it
    if victim == "grid":
        seq = int(re.search(r"restored checkpoint \d+: every stream up to scan (\d+)", log).group(1))
    else:
        found = re.search(r"restarted: resuming at scan (\d+) \(slowest progress heard (\d+), rewound by up to (\d+)",
                          log)
        resume, seq, rewind = map(int, found.groups())
        # a learner goes back far enough for the grid's next restart to find its patches; the sim does not
        assert (resume, rewind) == (max(0, seq + 1 - CHECKPOINT_LEAD), CHECKPOINT_LEAD) if victim != "sim" \
            else (resume, rewind) == (seq + 1, 0)
    assert 0 < seq < SCANS - 1


@pytest.mark.parametrize("victim", ["grid"])
def test_on_zeromq_a_sigkill_loses_nothing_and_the_maps_are_those_of_zenoh_to_the_bit(tmp_path, undisturbed, victim):
    """The same session on the second transport, its grid killed mid-run (the learners' replay rings answer the
    restarted grid over it): the undisturbed Zenoh run's maps and log."""
    out, text = disturbed(tmp_path, victim, signal.SIGKILL, False, "bus.transport=zeromq")
    assert f"{victim} exited (signal 9); restarting" in text
    assert_nothing_lost(out, undisturbed, victim, "signal 9")
    assert json.loads((out / "metrics.json").read_text())["bus"] == {"transport": "zeromq", "refused_connections": 0}


def test_a_replaying_simulator_killed_mid_run_loses_nothing_either(tmp_path, undisturbed):
    """The shipped log is this manifest's drive (tests/sim_pybullet/test_scan_replay.py): replayed, with the simulator
    killed mid-run, it gives the undisturbed maps and log to the bit."""
    out, text = disturbed(tmp_path, "sim", signal.SIGKILL, False, f"sim.replay={REPO}/deploy/logs/demo_20s.irlog")
    assert "sim exited (signal 9); restarting" in text
    assert_nothing_lost(out, undisturbed, "sim", "signal 9")
    assert json.loads((out / "metrics.json").read_text())["sim"]["replay"].endswith("demo_20s.irlog")


def test_a_hung_learner_is_killed_restarted_and_loses_nothing(tmp_path, undisturbed):
    out, text = disturbed(tmp_path, "nn", signal.SIGSTOP)
    assert "WARNING nn is hung (no heartbeat for" in text
    assert_nothing_lost(out, undisturbed, "nn", "hung")


def test_at_live_pace_a_killed_grid_loses_nothing_either(tmp_path, undisturbed):
    out, text = disturbed(tmp_path, "grid", signal.SIGKILL, realtime=True)
    assert_nothing_lost(out, undisturbed, "grid", "signal 9")


def test_ctrl_c_mid_run_leaves_a_summary_that_adds_up(tmp_path):
    proc, out, log = start(tmp_path, "interrupted")
    wait_until(lambda: (out / "state" / "grid" / "checkpoint.npz").exists(), 120, "the grid's first checkpoint")
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=120)
    text = log.read_text()
    m = json.loads((out / "metrics.json").read_text())
    published = m["scans_published"]
    assert 128 <= published < SCANS
    for name in ("classic", "nn"):
        s = m["streams"][name]
        assert s["scans_integrated"] + s["scans_lost"] == published
    lost = sum(m["streams"][n]["scans_lost"] for n in ("classic", "nn"))
    # the launcher lets the nodes finish the scans in flight: normally none is lost; if one is, it says so
    assert (rc, "WARNING scans lost" in text) == ((3, True) if lost else (0, False)), text


def test_sigkill_of_the_launcher_leaves_parts_the_next_command_merges_into_a_summary_that_adds_up(tmp_path):
    from irmap.framework.sessions import pid_alive

    proc, out, log = start(tmp_path, "orphaned")
    wait_until(lambda: (out / "state" / "grid" / "checkpoint.npz").exists(), 120, "the grid's first checkpoint")
    pids = [json.loads((out / ".run" / f"{n}.hb.json").read_text())["pid"] for n in ("sim", "classic", "nn", "grid")]
    proc.kill()
    proc.wait(timeout=30)
    # the nodes notice (SIGHUP from the kernel, or their parent gone) and stop, each writing its part
    wait_until(lambda: not any(pid_alive(p) for p in pids), 60, "every node stopped")
    assert not (out / "metrics.json").exists()
    env = dict(os.environ, IRMAP_STATE_DIR=str(tmp_path / "state-orphaned"))
    nodes = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "nodes"], capture_output=True, text=True,
                           cwd=REPO, env=env, timeout=60)
    assert nodes.returncode == 2 and "no irmap session is running" in nodes.stderr  # the stale entry is gone
    assert list((tmp_path / "state-orphaned").glob("*.json")) == []
    m = json.loads((out / "metrics.json").read_text())
    assert m["launcher"] == {"pid": proc.pid, "killed": True}
    published = m["scans_published"]
    assert 128 <= published < SCANS
    for name in ("classic", "nn"):
        s = m["streams"][name]
        assert s["scans_integrated"] + s["scans_lost"] == published, s
    assert (out / "maps" / "classic.npz").exists()  # the grid wrote its maps as it stopped


def test_a_simulator_that_fails_by_exception_is_not_taken_for_the_end_of_the_run(tmp_path, undisturbed):
    """The grid frozen past the simulator's stall timeout: the simulator fails (exit 2) and restarts; its failure
    must not tell the grid the run is over, or every later patch would be refused as after its end."""
    proc, out, log = start(tmp_path, "stall", False, "sim.stall_timeout_s=2", "grid.hang_timeout_s=60")
    grid = pid_of(out, "grid")
    wait_until(lambda: (out / "state" / "grid" / "checkpoint.npz").exists(), 120, "the grid's first checkpoint")
    os.kill(grid, signal.SIGSTOP)
    try:
        wait_until(lambda: "sim exited (code 2); restarting" in log.read_text(), 60, "the simulator's stall")
    finally:
        os.kill(grid, signal.SIGCONT)
    assert proc.wait(timeout=300) == 0, log.read_text()
    assert "no progress from the consumers for 2 s" in log.read_text()
    assert_nothing_lost(out, undisturbed, "sim", "code 2")


def test_a_grid_killed_as_the_run_ends_is_restarted_and_writes_its_maps(tmp_path, undisturbed):
    """Killed once the simulator has finished (its part of the metrics is written): the session is ending,
    yet the grid comes back, catches up from its checkpoint and the replay, and writes every map."""
    proc, out, log = start(tmp_path, "late")
    grid = pid_of(out, "grid")
    wait_until(lambda: (out / "metrics" / "sim.json").exists(), 300, "the end of the run")
    os.kill(grid, signal.SIGKILL)
    assert proc.wait(timeout=300) == 0, log.read_text()
    assert_nothing_lost(out, undisturbed, "grid", "signal 9")
