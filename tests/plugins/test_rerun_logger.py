"""The ``rerun`` node: what it records, in a stand-in bus and in a real session, checked with the ``rerun`` CLI.

Every CLI call runs with ``CI=1`` (no usage analytics; tests/conftest.py sets it).
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import rerun_cli
from fakebus import FakeBus, deliver as _deliver

from irmap.framework.bus import free_port
from irmap.framework.messages import IsmPatch, MapQuality, MapSnapshot, Scan
from irmap.framework.node import NodeContext
from irmap.plugins.rerun_logger import Config, RerunLoggerNode
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import STEP_S

REPO = Path(__file__).resolve().parents[2]
RERUN_CLI = Path(sys.executable).parent / "rerun"
#: what RERUN_CLI (a Python wrapper) runs as its child: a process the test stops must be this one, or it lives on
RERUN_BIN = Path(rerun_cli.__file__).parent / "rerun"
WORLD = REPO / "deploy/worlds/demo.yaml"
#: what the blueprint shows, as entity paths (plugins/rerun_view.py); the demo's learners are classic and nn
BLUEPRINT_ENTITIES = (
    "/maps/truth", "/maps/classic", "/maps/nn",
    "/world/truth", "/world/map/classic", "/world/map/nn", "/world/robot", "/world/robot/body", "/world/robot/ir",
    "/world/ism/classic", "/world/ism/nn",
    *(f"/quality/{learner}/{name}" for learner in ("classic", "nn")
      for name in ("fitness_all", "fitness_occupied", "coverage")),
    "/events", "/scan/ir",
)


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(RERUN_CLI), *args], capture_output=True, text=True, timeout=timeout)


def _rows(path: Path) -> Counter[str]:
    done = _cli("rrd", "print", str(path))
    assert done.returncode == 0, done.stderr
    rows: Counter[str] = Counter()
    for n, entity in re.findall(r"with (\d+) rows \([^)]*\) - (/.+?) - data columns", done.stdout):
        rows[entity] += int(n)
    assert re.search(r'Blueprint,\s*"[^"]+"', done.stdout), "no blueprint in the recording"
    return rows


def _store_ids(path: Path, kind: str = "Recording") -> set[tuple[str, str]]:
    """(application id, id) of each store of ``kind`` (``Recording`` or ``Blueprint``) in ``path``."""
    done = _cli("rrd", "print", str(path))
    assert done.returncode == 0, done.stderr
    return set(re.findall(rf'StoreId\(\s*{kind},\s*"([^"]+)",\s*"([^"]+)"', done.stdout))


def _recording_ids(path: Path) -> set[str]:
    """The ids of the recordings (not the blueprints) in ``path``."""
    return {rec for _, rec in _store_ids(path)}


def _scan_seqs(path: Path) -> list[int]:
    """The ``scan`` of every row of ``/world/robot`` (one per scan logged), from ``rerun rrd print -vvv``."""
    done = _cli("rrd", "print", "-vvv", "--entity", "/world/robot", str(path))
    assert done.returncode == 0, done.stderr
    seqs, column = [], None
    for line in done.stdout.splitlines():
        cells = [c.strip() for c in line.strip("│ ").split("┆")]
        if cells[0] == "RowId":
            column = cells.index("scan")
        elif cells[0].startswith("row_"):
            seqs.append(int(cells[column]))
    return seqs


def _rrd_files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*.rrd"))


def _events(path: Path) -> list[str]:
    done = _cli("rrd", "print", "-vvv", "--entity", "/events", str(path))
    assert done.returncode == 0, done.stderr
    return re.findall(r"\[([^\[\]]+?)\]\s*│", done.stdout)


def _scan(seq: int) -> Scan:
    pose = np.array([0.3 + 0.001 * seq, 0.3, 0.01 * seq])
    return Scan(robot="k3", seq=seq, t=(seq + 1) * STEP_S, ir=np.full(9, 100.0, np.float32),
                pose_true=pose, pose_odom=pose)


def _patch(seq: int, learner: str, model_hash: str) -> IsmPatch:
    return IsmPatch(robot="k3", seq=seq, learner=learner, model_hash=model_hash, resolution=PAPER_RESOLUTION,
                    cells=np.array([[12, 12], [12, 13]], np.int32), logodds=np.array([-0.5, 0.8], np.float32))


def _snapshot(seq: int, learner: str) -> MapSnapshot:
    shape = (20, 30)
    return MapSnapshot(robot="k3", learner=learner, seq=seq, resolution=PAPER_RESOLUTION,
                       origin=np.array([0.0, 0.0]), logodds=np.full(shape, -1.0, np.float32),
                       observed=np.ones(shape, np.uint8))


def test_swaps_are_events_maps_are_rate_bounded_and_the_viewer_is_served(tmp_path: Path) -> None:
    bus = FakeBus()
    ctx = NodeContext(session="s", name="rerun", kind="rerun", bus=bus, out_dir=tmp_path,
                      log=logging.getLogger("test.rerun"))
    node = RerunLoggerNode(ctx, Config(world=WORLD, serve=True, grpc_port=0, web_port=0, map_hz=0.01, scan_every=2,
                                       patch_every=1))
    node.setup()
    try:
        assert node.viewer_url is not None and node.grpc_url is not None
        grpc_port = re.fullmatch(r"rerun\+http://127\.0\.0\.1:(\d+)/proxy", node.grpc_url).group(1)
        assert re.fullmatch(rf"http://127\.0\.0\.1:\d+/\?url=rerun%2Bhttp%3A%2F%2F127\.0\.0\.1%3A{grpc_port}%2Fproxy",
                            node.viewer_url)
        with urllib.request.urlopen(node.viewer_url, timeout=10) as page:  # the web viewer is up
            assert page.status == 200 and b"<html" in page.read().lower()
        for seq in range(40):
            _deliver(bus, _scan(seq))
            # classic is swapped at scan 25 (the hash of its patches changes); nn never is
            _deliver(bus, _patch(seq, "classic", "aaaa" if seq < 25 else "bbbb"))
            _deliver(bus, _patch(seq, "nn", "cccc"))
            if seq % 5 == 4:  # maps much faster than map_hz: the first is logged, the last when the node closes
                _deliver(bus, _snapshot(seq, "classic"))
                _deliver(bus, MapQuality(robot="k3", learner="classic", seq=seq, scans_integrated=seq + 1,
                                         fitness_all=0.9, fitness_occupied=0.5, coverage=seq / 40))
        while ctx.poll():
            pass
    finally:
        node.close()
    web_port = int(re.match(r"http://127\.0\.0\.1:(\d+)/", node.viewer_url).group(1))
    assert _listeners(web_port) == set()  # the viewer's process is stopped with the node
    assert node.maps_logged == 2
    metrics = node.metrics()["rerun"]
    assert metrics["viewer"] == node.viewer_url and metrics["grpc"] == node.grpc_url
    assert metrics["log_errors"] == 0 and metrics["dropped"] == 0
    assert node.learners == ["classic"]  # heard on the bus, added to the blueprint

    path = tmp_path / "session.rrd"
    verify = _cli("rrd", "verify", str(path))
    assert verify.returncode == 0, verify.stderr
    rows = _rows(path)
    assert rows["/world/robot"] == 20 and rows["/world/ism/classic"] == 20  # scan_every=2
    assert rows["/maps/classic"] == 2 and rows["/world/map/classic"] == 2
    assert rows["/quality/classic/fitness_all"] == 8 + 1  # + its static series name
    assert rows["/maps/truth"] == 1 and rows["/world/truth"] == 1
    events = _events(path)
    assert "classic: serving model aaaa from scan 0" in events
    assert "nn: serving model cccc from scan 0" in events
    assert "classic: model aaaa -> bbbb at scan 25" in events  # seen on a patch scan_every skips
    assert len(events) == 3


def test_a_stream_is_shown_serving_once_a_grid_maps_it_and_refused_once_a_grid_refuses_it(tmp_path: Path) -> None:
    """Model events wait until a grid speaks of the stream: ``classic`` is mapped (the grid's status counts it),
    ``rogue`` is refused (its status says so: one event, its patches no longer drawn, never shown serving), and
    ``lone``, of which no grid speaks, is shown serving when the logger closes."""
    from irmap.framework.messages import NodeStatus

    bus = FakeBus()
    ctx = NodeContext(session="s", name="rerun", kind="rerun", bus=bus, out_dir=tmp_path,
                      log=logging.getLogger("test.rerun"))
    node = RerunLoggerNode(ctx, Config(patch_every=1))
    node.setup()
    status = NodeStatus(node="grid", kind="grid", pid=1, uptime_s=1.0, received=20, rejected=10, published=5,
                        extra={"classic.integrated": 10.0, "rogue.refused": 10.0})
    try:
        for seq in range(20):
            if seq in (10, 12):  # the grid's status, twice (it comes once a second): one refusal event
                _deliver(bus, status)
            _deliver(bus, _scan(seq))
            _deliver(bus, _patch(seq, "classic", "aaaa"))
            _deliver(bus, _patch(seq, "rogue", "rrrr" if seq < 15 else "ssss"))  # swapped while refused
            _deliver(bus, _patch(seq, "lone", "llll"))
            while ctx.poll():
                pass
    finally:
        node.close()
    path = tmp_path / "session.rrd"
    events = _events(path)
    assert sorted(events) == sorted([
        "classic: serving model aaaa from scan 0",
        "grid refused stream k3/ism/rogue: not in grid.learners, its patches are not mapped",
        "lone: serving model llll from scan 0"]), events
    rows = _rows(path)
    assert (rows["/world/ism/classic"], rows["/world/ism/rogue"], rows["/world/ism/lone"]) == (20, 10, 20)
    assert node.metrics()["rerun"]["refused_streams"] == {"rogue": ["grid"]}


def test_a_real_session_records_every_entity_of_the_blueprint_and_serves_it(tmp_path: Path) -> None:
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "irmap.framework.cli", "launch", str(REPO / "deploy/demo.yaml"), "--out", str(out),
         "--session", "rerun-logger", "--set", "sim.duration_s=12", "--set", "rerun.serve=true",
         "--set", "rerun.grpc_port=0", "--set", "rerun.web_port=0"],
        cwd=REPO, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout + done.stderr
    metrics = json.loads((out / "metrics.json").read_text())["rerun"]
    assert f"watch live in a browser on this machine: {metrics['viewer']}" in done.stdout
    assert metrics["log_errors"] == 0
    path = out / "session.rrd"
    verify = _cli("rrd", "verify", str(path))
    assert verify.returncode == 0, verify.stderr
    rows = _rows(path)
    missing = [entity for entity in BLUEPRINT_ENTITIES if rows[entity] == 0]
    assert not missing, f"entities of the blueprint missing from the recording: {missing}"
    scans = 750  # 12 s of 16 ms steps, every one logged unless the logger fell behind and dropped (and counted) it
    patches = len(range(0, scans, 4))  # patch_every 4 by default: one scan's patches in four
    for entity, want in (("/world/robot", scans), ("/world/ism/classic", patches), ("/world/ism/nn", patches)):
        assert want - metrics["dropped"] <= rows[entity] <= want, (entity, rows[entity], metrics["dropped"])
    events = _events(path)
    assert any(re.fullmatch(r"nn: serving model [0-9a-f]{16} from scan 0", e) for e in events), events
    assert f"run done: last scan {scans - 1} at t={scans * STEP_S:.2f} s" in events


def test_two_runs_of_a_session_are_two_recordings_of_one_application(tmp_path: Path) -> None:
    """Each launch records under its own recording id (its ``IRMAP_RUN_ID``) and the session's name as application
    id: the files of two runs, opened (here merged) together, stay two recordings. (One run's segments keep one id:
    the restart tests.)"""
    manifest = tmp_path / "twice.yaml"
    manifest.write_text(json.dumps({"session": "twice", "nodes": {
        "sim": {"kind": "sim", "ends_session": True,
                "config": {"world": str(WORLD), "duration_s": 0.5, "wait_for": ["rerun"]}},
        "rerun": {"kind": "rerun"}}}))
    procs = {}
    try:
        for run in ("a", "b"):  # at once, each with a registry of its own: the same session twice
            procs[run] = subprocess.Popen(
                [sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(tmp_path / run)],
                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                env=dict(os.environ, IRMAP_STATE_DIR=str(tmp_path / f"registry-{run}")))
        outputs = {run: proc.communicate(timeout=180)[0] for run, proc in procs.items()}
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    ids = {}
    for run, proc in procs.items():
        assert proc.returncode == 0, outputs[run]
        path = tmp_path / run / "session.rrd"
        ids[run] = json.loads((tmp_path / run / "metrics.json").read_text())["rerun"]["recording_id"]
        assert _store_ids(path) == {("twice", ids[run])}
        assert {app for app, _ in _store_ids(path, "Blueprint")} == {"twice"}
    assert ids["a"] != ids["b"] and all(re.fullmatch(r"[0-9a-f]{32}", i) for i in ids.values())
    both = tmp_path / "both.rrd"
    merged = _cli("rrd", "merge", str(tmp_path / "a" / "session.rrd"), str(tmp_path / "b" / "session.rrd"),
                  "-o", str(both))
    assert merged.returncode == 0, merged.stderr
    assert _store_ids(both) == {("twice", ids["a"]), ("twice", ids["b"])}


@pytest.mark.parametrize("port", [65536, -1])
def test_ports_are_checked_when_the_manifest_is(port: int) -> None:
    with pytest.raises(ValueError):
        Config(serve=True, grpc_port=port)


@pytest.mark.parametrize("bind", ["localhost", "127.0.0.256", ""])
def test_the_bind_address_must_be_an_ip_address(bind: str) -> None:
    with pytest.raises(ValueError):
        Config(serve=True, bind=bind)
    assert Config().bind == "127.0.0.1" and Config(bind="::1").bind == "::1"


def test_ports_in_use_leave_the_recording_to_the_file_with_an_error_not_a_crash(tmp_path: Path, caplog) -> None:
    with socket.socket() as grpc_taken, socket.socket() as web_taken:
        for s in (grpc_taken, web_taken):
            s.bind(("0.0.0.0", 0))  # taken on every interface, so on loopback too
            s.listen()
        grpc_port, web_port = grpc_taken.getsockname()[1], web_taken.getsockname()[1]
        for cfg in (Config(serve=True, grpc_port=grpc_port), Config(serve=True, grpc_port=0, web_port=web_port)):
            out = tmp_path / str(cfg.grpc_port)
            out.mkdir()
            ctx = NodeContext(session="s", name="rerun", kind="rerun", bus=FakeBus(), out_dir=out,
                              log=logging.getLogger("test.rerun"))
            node = RerunLoggerNode(ctx, cfg)
            with caplog.at_level(logging.ERROR, logger="test.rerun"):
                node.setup()
                node.view.log_scan(_scan(0))
                node.close()
            assert node.viewer_url is None
            assert (node.grpc_url is None) == (cfg.grpc_port != 0)  # a free gRPC port still serves the native viewer
            assert _cli("rrd", "verify", str(out / "session.rrd")).returncode == 0
    messages = [r.getMessage() for r in caplog.records]
    assert any(f"cannot serve on port {grpc_port}, it is in use" in m for m in messages), messages
    assert any(f"cannot serve the web viewer on port {web_port}" in m for m in messages), messages


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_connect_streams_into_a_running_viewer_and_the_file_still_gets_everything(tmp_path: Path) -> None:
    port = free_port()
    # A headless stand-in for a running viewer: its gRPC server, writing what arrives to a file.
    viewer = subprocess.Popen([str(RERUN_BIN), "--port", str(port), "--save", str(tmp_path / "viewer.rrd")],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while not _listening(port):
            assert time.monotonic() < deadline and viewer.poll() is None, "the viewer did not start"
            time.sleep(0.1)
        ctx = NodeContext(session="s", name="rerun", kind="rerun", bus=(bus := FakeBus()), out_dir=tmp_path,
                          log=logging.getLogger("test.rerun"))
        node = RerunLoggerNode(ctx, Config(connect=f"rerun+http://127.0.0.1:{port}/proxy"))
        node.setup()
        for seq in range(12):
            _deliver(bus, _scan(seq))
        while ctx.poll():
            pass
        node.close()
        assert node.metrics()["rerun"]["viewer"] is None
        while time.monotonic() < deadline:  # the viewer writes what it received as it comes
            printed = _cli("rrd", "print", str(tmp_path / "viewer.rrd"))
            if printed.returncode == 0 and re.search(r"with 12 rows \([^)]*\) - /world/robot -", printed.stdout):
                break
            time.sleep(0.2)
    finally:
        viewer.terminate()
        viewer.wait(10)
    assert _rows(tmp_path / "viewer.rrd")["/world/robot"] == 12
    assert _rows(tmp_path / "session.rrd")["/world/robot"] == 12


# -- a logger killed mid-run ------------------------------------------------------------------------------------------

def _log_scans_then_wait(out: str, batches: list[range]) -> None:
    """Run in a child process that the test SIGKILLs: a logger (restart 0) that has logged and flushed ``batches``;
    it prints the file's size after each."""
    ctx = NodeContext(session="s", name="rerun", kind="rerun", bus=(bus := FakeBus()), out_dir=Path(out),
                      log=logging.getLogger("killed"))
    node = RerunLoggerNode(ctx, Config())
    node.setup()
    sizes = []
    for batch in batches:
        for seq in batch:
            _deliver(bus, _scan(seq))
        while ctx.poll():
            pass
        node.view.flush()  # what the logger does every tick: the scans it holds for columns go out
        node.rec.flush()
        sizes.append((Path(out) / "session.rrd").stat().st_size)
    print(*sizes, flush=True)
    time.sleep(600)


@pytest.mark.parametrize("mid_write", [False, True], ids=["killed", "killed-mid-write"])
def test_a_restarted_logger_repairs_the_dead_ones_file_and_counts_the_scans_it_lacks(
        tmp_path: Path, monkeypatch, mid_write: bool) -> None:
    run_id = "0123456789abcdef0123456789abcdef"
    here = [str(Path(__file__).parent), str(Path(__file__).parents[1])]  # this module, and tests/ for fakebus
    child = subprocess.Popen(
        [sys.executable, "-c", f"import sys; sys.path[:0] = {here!r}; "
         f"from test_rerun_logger import _log_scans_then_wait; _log_scans_then_wait({str(tmp_path)!r}, "
         "[range(0, 20), range(20, 30)])"],
        cwd=REPO, env=dict(os.environ, IRMAP_RUN_ID=run_id, IRMAP_RESTART="0"), stdout=subprocess.PIPE, text=True)
    try:
        after_first, after_second = map(int, child.stdout.readline().split())
    finally:
        child.kill()
        child.wait(30)
    path = tmp_path / "session.rrd"
    assert path.stat().st_size == after_second > after_first
    assert _cli("rrd", "verify", str(path)).returncode == 1  # no footer: what a SIGKILL leaves
    if mid_write:  # killed while it wrote the second batch: the file ends inside its first message
        path.write_bytes(path.read_bytes()[:after_first + 100])

    monkeypatch.setenv("IRMAP_RUN_ID", run_id)
    monkeypatch.setenv("IRMAP_RESTART", "1")
    ctx = NodeContext(session="s", name="rerun", kind="rerun", bus=(bus := FakeBus()), out_dir=tmp_path,
                      log=logging.getLogger("test.rerun"))
    node = RerunLoggerNode(ctx, Config())
    node.setup()
    assert node.segment == tmp_path / "session.segment1.rrd"
    assert _rrd_files(tmp_path) == ["session.rrd", "session.segment1.rrd"]
    assert _cli("rrd", "verify", str(path)).returncode == 0  # repaired before the new process records anything
    for seq in range(50, 60):
        _deliver(bus, _scan(seq))
    while ctx.poll():
        pass
    node.close()

    assert _rrd_files(tmp_path) == ["session.rrd"]
    verify = _cli("rrd", "verify", str(path))
    assert verify.returncode == 0, verify.stderr
    assert _recording_ids(path) == {run_id}
    seqs = _scan_seqs(path)
    last = max(s for s in seqs if s < 50)  # the last scan the dead process got to disk
    assert last == (19 if mid_write else 29)
    assert sorted(seqs) == [*range(last + 1), *range(50, 60)]
    metrics = node.metrics()["rerun"]
    assert metrics["gap_scans"] == 49 - last
    assert (metrics["segments"], metrics["restarts"], metrics["recording_id"]) == (2, 1, run_id)
    assert metrics["file"] == str(path) and metrics["unmerged"] == []
    assert _events(path) == [f"rerun logger restart 1: scans {last + 1}..49 not recorded ({49 - last})"]


def _listeners(port: int) -> set[str]:
    """The local addresses on which something listens on TCP ``port`` (/proc/net/tcp and tcp6)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(address)
                words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # little-endian 32-bit words
                found.add(socket.inet_ntop(socket.AF_INET if len(raw) == 4 else socket.AF_INET6, words))
    return found


def _children(pid: int) -> list[int]:
    return [int(c) for task in Path(f"/proc/{pid}/task").iterdir() for c in (task / "children").read_text().split()]


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def _wait_until(pred, what: str, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while not (value := pred()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)
    return value


def _found(find, session: str):
    try:
        return find(session)
    except Exception:  # not registered yet
        return None


def test_a_logger_killed_mid_session_leaves_one_verified_recording_and_no_viewer(tmp_path: Path) -> None:
    """SIGKILL of the served logger mid-run: its web viewer goes with it, the restart policy brings it back, and
    the session ends with one session.rrd under one recording id, lacking exactly the scans counted as the gap."""
    from irmap.framework import codec
    from irmap.framework.bus import Bus
    from irmap.framework.messages import NodeStatus
    from irmap.framework.sessions import find

    session, out, scans = "rerun-crash", tmp_path / "out", 750  # 12 simulated s of 16 ms steps, in real time
    manifest = tmp_path / "crash.yaml"
    manifest.write_text(json.dumps({"session": session, "nodes": {
        "sim": {"kind": "sim", "ends_session": True, "config": {
            "world": str(WORLD), "duration_s": 12, "realtime": True, "seed": 1,
            "consumers": ["classic"], "wait_for": ["rerun"]}},
        "classic": {"kind": "classic"},
        # max_pending: nothing dropped, so that what the recording lacks is the gap alone
        # backoff: the web port must be seen free before the restart takes it again
        "rerun": {"kind": "rerun", "restart": {"policy": "on-failure", "backoff_s": 3}, "config": {
            "learners": ["classic"], "serve": True, "grpc_port": 0, "web_port": 0, "max_pending": 100000}},
    }}))
    log = tmp_path / "launch.log"
    with log.open("w") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(out)],
                                stdout=log_file, stderr=subprocess.STDOUT, cwd=REPO)
    try:
        entry = _wait_until(lambda: _found(find, session), "the session registered")
        statuses: dict[str, NodeStatus] = {}

        def on_status(sample) -> None:
            msg = codec.decode(sample.payload, sample.encoding)
            statuses[msg.node] = msg

        with Bus.client(entry.endpoints, auth=getattr(entry, "credentials", None)) as bus:
            bus.subscribe(NodeStatus.key_pattern(session), on_status)

            def recording() -> NodeStatus | None:  # alive, and about 2 s of scans, patches and statuses received
                status = statuses.get("rerun")
                return status if status is not None and status.received > 250 else None

            first = _wait_until(recording, "the logger recording").pid
            viewer_url = re.search(r"watch live in a browser on this machine: (\S+)", log.read_text()).group(1)
            web_port, grpc_port = map(int, re.fullmatch(
                r"http://127\.0\.0\.1:(\d+)/\?url=rerun%2Bhttp%3A%2F%2F127\.0\.0\.1%3A(\d+)%2Fproxy",
                viewer_url).groups())
            assert _listeners(web_port) == {"127.0.0.1"} and _listeners(grpc_port) == {"127.0.0.1"}
            [viewer] = _children(first)
            assert Path(f"/proc/{viewer}/exe").resolve() == RERUN_BIN.resolve()  # not a wrapper around it
            os.kill(first, signal.SIGKILL)
            _wait_until(lambda: not _running(viewer), "the web viewer gone with its logger", timeout=10)
            # its main thread shows as a zombie while its other threads still close the socket
            _wait_until(lambda: _listeners(web_port) == set(), "the web port free", timeout=2)
            second = _wait_until(lambda: statuses["rerun"].pid != first and statuses["rerun"].pid, "the restart")
            [viewer2] = _wait_until(lambda: _children(second), "the restarted logger's viewer")
        assert proc.wait(timeout=120) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    urls = re.findall(r"watch live in a browser on this machine: http://127\.0\.0\.1:(\d+)/", log.read_text())
    assert len(urls) == 2 and int(urls[0]) == web_port
    assert not _running(second) and not _running(viewer2) and _listeners(int(urls[1])) == set()

    m = json.loads((out / "metrics.json").read_text())
    assert m["nodes"]["rerun"]["restarts"] == 1 and m["nodes"]["rerun"]["exit_codes"][0] == -signal.SIGKILL
    metrics = m["rerun"]
    path = out / "session.rrd"
    assert metrics["file"] == str(path) and metrics["unmerged"] == []
    assert (metrics["segments"], metrics["restarts"], metrics["dropped"], metrics["log_errors"]) == (2, 1, 0, 0)
    assert re.fullmatch(r"[0-9a-f]{32}", metrics["recording_id"])
    assert _rrd_files(out) == ["session.rrd"]
    verify = _cli("rrd", "verify", str(path))
    assert verify.returncode == 0, verify.stderr
    assert _recording_ids(path) == {metrics["recording_id"]}
    events = _events(path)
    gaps = [g for e in events if (g := re.fullmatch(r"rerun logger restart 1: scans (\d+)\.\.(\d+) not recorded "
                                                    r"\((\d+)\)", e))]
    assert len(gaps) == 1, events
    a, b, n = map(int, gaps[0].groups())
    assert 0 < a <= b < scans - 1 and n == b - a + 1 == metrics["gap_scans"]
    # before the crash from scan 0, after it to the last: every scan but the gap, each once
    assert sorted(_scan_seqs(path)) == [*range(a), *range(b + 1, scans)]
    assert f"run done: last scan {scans - 1} at t={scans * STEP_S:.2f} s" in events
