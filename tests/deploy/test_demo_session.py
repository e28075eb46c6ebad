"""End to end: the demo manifest's real processes over real Zenoh, judged by the map they made."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from irmap.framework.mapping.occupancy import load_npz, probability
from irmap.framework.mapping.world import ground_truth, load_world

REPO = Path(__file__).resolve().parents[2]
RERUN = Path(sys.executable).parent / "rerun"


def run_demo(out: Path, *sets: str, session: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "irmap.framework.cli", "launch", str(REPO / "deploy/demo.yaml"), "--out", str(out),
            "--session", session]
    for s in sets:
        args += ["--set", s]
    # a registry of its own: a module-scoped fixture runs before the autouse one that sets it
    env = dict(os.environ, IRMAP_STATE_DIR=str(out.parent / f"state-{session}"))
    return subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=REPO, env=env)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    proc = run_demo(out, "sim.duration_s=20", session="e2e")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, proc


def test_no_scan_is_lost_and_the_summary_says_so(demo):
    out, proc = demo
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans_published"] == 1250  # 20 s at one scan per 16 ms step
    s = m["streams"]["classic"]
    assert s["scans_integrated"] == 1250 and s["scans_lost"] == 0 and s["scans_duplicated"] == 0
    assert [h["first_seq"] for h in s["models"].values()] == [0]
    nn = m["streams"]["nn"]  # the learned model beside it, fed the same scans
    assert nn["scans_integrated"] == 1250 and nn["scans_lost"] == 0 and nn["scans_duplicated"] == 0
    assert m["learners"]["nn"]["step_ms_median"] > 0
    assert "scans published 1250; classic: integrated 1250, lost 0" in proc.stdout


def test_walls_are_occupied_and_open_floor_is_free(demo):
    out, _ = demo
    logodds, observed, res, origin = load_npz(out / "maps/classic.npz")
    truth = ground_truth(load_world(REPO / "deploy/worlds/demo.yaml"), res)
    rows, cols = np.nonzero(observed)
    cells = np.stack([rows + int(round(origin[1] / res)), cols + int(round(origin[0] / res))], axis=1)
    occ_truth = truth.lookup(cells)
    p = probability(logodds[rows, cols])
    assert occ_truth.sum() >= 40 and (~occ_truth).sum() >= 300  # the robot saw a fair part of the arena
    assert np.mean(p[occ_truth] > 0.5) >= 0.75, "observed wall/obstacle cells should mostly be occupied"
    assert np.mean(p[~occ_truth] < 0.5) >= 0.95, "observed open floor should be free"
    m = json.loads((out / "metrics.json").read_text())["streams"]["classic"]
    assert m["fitness_all"] > 0.85 and m["fitness_occupied"] > 0.6
    assert 0.2 < m["coverage"] <= 1.0


def test_outputs_exist_and_the_recording_verifies(demo):
    out, _ = demo
    for name in ("classic.npz", "classic.yaml", "classic.pgm"):
        assert (out / "maps" / name).stat().st_size > 0
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(out / "session.rrd")], capture_output=True, text=True,
                            timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_same_seed_same_map_whatever_the_pacing_and_the_bus(tmp_path):
    """Flow control makes the map independent of timing: a window of 1 scan vs 64 gives the same bytes, on Zenoh
    or on ZeroMQ."""
    a = run_demo(tmp_path / "a", "sim.duration_s=8", "sim.window=64", session="det-a")
    # the other pacing and the other bus in one run (the suite's time): a window of 1, the logger at every fifth
    # scan, on ZeroMQ
    z = run_demo(tmp_path / "z", "sim.duration_s=8", "sim.window=1", "rerun.scan_every=5", "bus.transport=zeromq",
                 session="det-z")
    assert a.returncode == 0 and z.returncode == 0, a.stdout + z.stdout
    for learner in ("classic", "nn", "nn_plus", "refined_plus"):
        ma, mb = load_npz(tmp_path / f"a/maps/{learner}.npz"), load_npz(tmp_path / f"z/maps/{learner}.npz")
        assert np.array_equal(ma.logodds, mb.logodds) and np.array_equal(ma.observed, mb.observed), learner
        assert np.array_equal(ma.origin, mb.origin)
    assert json.loads((tmp_path / "z/metrics.json").read_text())["bus"]["transport"] == "zeromq"
    # the Rerun logger on ZeroMQ: its recording verifies (the blueprint's every entity: test_rerun_logger.py)
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(tmp_path / "z/session.rrd")], capture_output=True,
                            text=True, timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    ma = load_npz(tmp_path / "a/maps/classic.npz")
    c = run_demo(tmp_path / "c", "sim.duration_s=8", "sim.seed=2", session="det-c")
    assert c.returncode == 0
    mc = load_npz(tmp_path / "c/maps/classic.npz")
    assert mc.logodds.shape != ma.logodds.shape or not np.array_equal(mc.logodds, ma.logodds)


# A node killed mid-run, with exact counts and maps compared bit for bit: tests/deploy/test_crash_recovery.py
