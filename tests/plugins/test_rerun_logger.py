"""The ``rerun`` node: what it records, in a stand-in bus and in a real session, checked with the ``rerun`` CLI.

Every CLI call runs with ``CI=1`` (no usage analytics; tests/conftest.py sets it).
"""

from __future__ import annotations

import json
import logging
import re
import socket
import subprocess
import sys
import time
import urllib.request
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from framework import codec
from framework.bus import Received, free_port
from framework.messages import IsmPatch, MapQuality, MapSnapshot, Scan
from framework.node import NodeContext
from plugins.rerun_logger import Config, RerunLoggerNode
from sim_pybullet import khepera3

REPO = Path(__file__).resolve().parents[2]
RERUN_CLI = Path(sys.executable).parent / "rerun"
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


class FakeBus:
    """Only what NodeContext calls for this node."""

    def __init__(self) -> None:
        self.subs: list[tuple[str, object]] = []

    def subscribe(self, key, cb) -> None:
        self.subs.append((key, cb))


def _deliver(bus: FakeBus, msg, session: str = "s") -> None:
    payload, encoding = codec.encode(msg)
    key = msg.key(session)
    for _, cb in bus.subs:  # each subscription refuses what is not its type
        cb(Received(key, payload, encoding))


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(RERUN_CLI), *args], capture_output=True, text=True, timeout=timeout)


def _rows(path: Path) -> Counter[str]:
    done = _cli("rrd", "print", str(path))
    assert done.returncode == 0, done.stderr
    rows: Counter[str] = Counter()
    for n, entity in re.findall(r"with (\d+) rows \([^)]*\) - (/.+?) - data columns", done.stdout):
        rows[entity] += int(n)
    assert re.search(r'Blueprint,\s*"irmap"', done.stdout), "no blueprint in the recording"
    return rows


def _events(path: Path) -> list[str]:
    done = _cli("rrd", "print", "-vvv", "--entity", "/events", str(path))
    assert done.returncode == 0, done.stderr
    return re.findall(r"\[([^\[\]]+?)\]\s*│", done.stdout)


def _scan(seq: int) -> Scan:
    pose = np.array([0.3 + 0.001 * seq, 0.3, 0.01 * seq])
    return Scan(robot="k3", seq=seq, t=(seq + 1) * khepera3.STEP_S, ir=np.full(9, 100.0, np.float32),
                pose_true=pose, pose_odom=pose)


def _patch(seq: int, learner: str, model_hash: str) -> IsmPatch:
    return IsmPatch(robot="k3", seq=seq, learner=learner, model_hash=model_hash, resolution=khepera3.PAPER_RESOLUTION,
                    cells=np.array([[12, 12], [12, 13]], np.int32), logodds=np.array([-0.5, 0.8], np.float32))


def _snapshot(seq: int, learner: str) -> MapSnapshot:
    shape = (20, 30)
    return MapSnapshot(robot="k3", learner=learner, seq=seq, resolution=khepera3.PAPER_RESOLUTION,
                       origin=np.array([0.0, 0.0]), logodds=np.full(shape, -1.0, np.float32),
                       observed=np.ones(shape, np.uint8))


def test_swaps_are_events_maps_are_rate_bounded_and_the_viewer_is_served(tmp_path: Path) -> None:
    bus = FakeBus()
    ctx = NodeContext(session="s", name="rerun", kind="rerun", bus=bus, out_dir=tmp_path,
                      log=logging.getLogger("test.rerun"))
    node = RerunLoggerNode(ctx, Config(world=WORLD, serve=True, grpc_port=0, web_port=0, map_hz=0.01, scan_every=2))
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


def test_a_real_session_records_every_entity_of_the_blueprint_and_serves_it(tmp_path: Path) -> None:
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "framework.cli", "launch", str(REPO / "deploy/demo.yaml"), "--out", str(out),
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
    for entity in ("/world/robot", "/world/ism/classic", "/world/ism/nn"):
        assert scans - metrics["dropped"] <= rows[entity] <= scans, (entity, rows[entity], metrics["dropped"])
    events = _events(path)
    assert any(re.fullmatch(r"nn: serving model [0-9a-f]{16} from scan 0", e) for e in events), events
    assert f"run done: last scan {scans - 1} at t={scans * khepera3.STEP_S:.2f} s" in events


@pytest.mark.parametrize("port", [65536, -1])
def test_ports_are_checked_when_the_manifest_is(port: int) -> None:
    with pytest.raises(ValueError):
        Config(serve=True, grpc_port=port)


def test_ports_in_use_leave_the_recording_to_the_file_with_an_error_not_a_crash(tmp_path: Path, caplog) -> None:
    with socket.socket() as grpc_taken, socket.socket() as web_taken:
        for s in (grpc_taken, web_taken):
            s.bind(("0.0.0.0", 0))  # the web viewer binds every interface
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
    viewer = subprocess.Popen([str(RERUN_CLI), "--port", str(port), "--save", str(tmp_path / "viewer.rrd")],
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
