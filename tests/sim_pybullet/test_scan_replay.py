"""sim.replay: a finished session's scan log published again in place of the simulation; the same learners make the
same maps, bit for bit, and the replay's own log is the same bytes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from irmap.framework.errors import ManifestError
from irmap.framework.launcher import launch
from irmap.framework.manifest import load_manifest
from irmap.framework.scanlog import read_scan_log
from irmap.learners_onnx.evaluate import build_manifest

REPO = Path(__file__).resolve().parents[2]
WORLD = str(REPO / "deploy" / "worlds" / "demo.yaml")


def run(tmp: Path, name: str, manifest: dict) -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(manifest))
    assert launch(load_manifest(path), tmp / name) == 0
    return tmp / name


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    return run(tmp, "original", build_manifest(WORLD, 3.0, 1, ["nn_plus"])), tmp


def test_a_replayed_log_maps_the_same_bit_for_bit(original):
    out, tmp = original
    manifest = build_manifest(WORLD, 3.0, 99, ["nn_plus"])  # another seed: nothing is simulated
    del manifest["nodes"]["sim"]["config"]["duration_s"]  # the whole log
    manifest["nodes"]["sim"]["config"]["replay"] = str(out / "scans.irlog")
    again = run(tmp, "again", manifest)
    for stream in ("classic", "nn_plus"):
        with np.load(out / "maps" / f"{stream}.npz") as a, np.load(again / "maps" / f"{stream}.npz") as b:
            assert all(np.array_equal(a[k], b[k]) for k in a.files), stream
    assert (again / "scans.irlog").read_bytes() == (out / "scans.irlog").read_bytes()
    m = json.loads((again / "metrics.json").read_text())
    assert m["scans_published"] == 188 and m["sim"]["replay"] == str(out / "scans.irlog")
    assert m["streams"]["nn_plus"]["scans_integrated"] == 188 and m["streams"]["nn_plus"]["scans_lost"] == 0


def test_duration_cuts_a_replay(original):
    out, tmp = original
    manifest = build_manifest(WORLD, 1.0, 1, [])
    manifest["nodes"]["sim"]["config"]["replay"] = str(out / "scans.irlog")
    cut = run(tmp, "cut", manifest)
    assert [s.seq for s in read_scan_log(cut / "scans.irlog")] == list(range(62))  # as a 1 s simulation: 62 steps
    assert (cut / "scans.irlog").read_bytes() == (out / "scans.irlog").read_bytes()[:(cut / "scans.irlog").stat().st_size]


def test_a_file_that_is_not_a_scan_log_is_a_manifest_error(tmp_path):
    bad = tmp_path / "notes.txt"
    bad.write_text("hello")
    manifest = build_manifest(WORLD, 1.0, 1, [])
    manifest["nodes"]["sim"]["config"]["replay"] = str(bad)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(manifest))
    with pytest.raises(ManifestError, match="not an irmap scan log"):
        load_manifest(path)


def test_the_shipped_replay_maps_as_the_session_that_recorded_its_log(tmp_path):
    """deploy/logs/demo_20s.irlog is what 20 s of the demo's drive write (the same bytes); deploy/replay.yaml
    publishes it to the demo's learners and dt_plus, and the demo's learners make the recording session's maps."""
    recorded = run(tmp_path, "recorded", build_manifest(WORLD, 20.0, 1, ["nn", "nn_plus"]))
    shipped = REPO / "deploy" / "logs" / "demo_20s.irlog"
    assert (recorded / "scans.irlog").read_bytes() == shipped.read_bytes(), \
        "the shipped log is stale: irmap launch deploy/demo.yaml --set sim.duration_s=20, copy its scans.irlog"
    assert launch(load_manifest(REPO / "deploy" / "replay.yaml"), tmp_path / "replayed") == 0
    for stream in ("classic", "nn", "nn_plus"):
        with np.load(recorded / "maps" / f"{stream}.npz") as a, np.load(tmp_path / "replayed" / "maps" / f"{stream}.npz") as b:
            assert all(np.array_equal(a[k], b[k]) for k in a.files), stream
    m = json.loads((tmp_path / "replayed" / "metrics.json").read_text())
    assert m["streams"]["dt_plus"]["scans_integrated"] == 1250 and m["streams"]["dt_plus"]["scans_lost"] == 0


def _renumbered(scans, start_seq: int):
    from irmap.framework.mapping.robot import STEP_S
    return [s.model_copy(update={"seq": start_seq + k, "t": (start_seq + k + 1) * STEP_S}) for k, s in enumerate(scans)]


def test_a_log_longer_than_the_default_duration_replays_whole(tmp_path):
    from irmap.framework.scanlog import ScanLogWriter

    shipped = list(read_scan_log(REPO / "deploy" / "logs" / "demo_20s.irlog"))
    long_log = tmp_path / "long.irlog"
    w = ScanLogWriter(long_log)
    for k in range(4):  # 80 simulated s: past the 60 s a simulation drives by default
        for s in _renumbered(shipped, k * len(shipped)):
            w.append(s)
    w.close()
    manifest = build_manifest(WORLD, 1.0, 1, [])
    del manifest["nodes"]["sim"]["config"]["duration_s"]
    manifest["nodes"]["sim"]["config"]["replay"] = str(long_log)
    out = run(tmp_path, "long", manifest)
    assert json.loads((out / "metrics.json").read_text())["scans_published"] == 5000
    assert (out / "scans.irlog").read_bytes() == long_log.read_bytes()


def test_a_log_that_is_not_one_run_of_this_robot_is_refused_with_what_to_give(tmp_path):
    from irmap.framework.scanlog import ScanLogWriter

    shipped = list(read_scan_log(REPO / "deploy" / "logs" / "demo_20s.irlog"))[:50]
    twice = tmp_path / "twice.irlog"
    w = ScanLogWriter(twice)
    for s in shipped + shipped[-1:]:
        w.append(s)
    w.close()
    cases = [({"replay": str(twice)}, "scan 49 of k3 is in it twice"),
             ({"replay": str(REPO / "deploy" / "logs" / "demo_20s.irlog"),
               "description": str(REPO / "deploy" / "robots" / "epuck.yaml")}, "has 9 IR readings"),
             ({"replay": str(tmp_path / "own" / "scans.irlog")}, "is this session's own scan log")]
    (tmp_path / "own").mkdir()
    (tmp_path / "own" / "scans.irlog").write_bytes((REPO / "deploy" / "logs" / "demo_20s.irlog").read_bytes())
    for k, (sets, why) in enumerate(cases):
        manifest = build_manifest(WORLD, 1.0, 1, [])
        manifest["nodes"]["sim"]["config"].update(sets)
        manifest["nodes"]["sim"]["restart"] = {"policy": "never"}
        path = tmp_path / f"bad{k}.yaml"
        path.write_text(yaml.safe_dump(manifest))
        out = tmp_path / ("own" if "own" in why else f"bad{k}")
        assert launch(load_manifest(path), out) != 0
        assert why in (out / "logs" / "sim.log").read_text(), why
