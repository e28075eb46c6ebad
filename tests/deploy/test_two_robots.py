"""Two robots, one map: one simulator drives both, each robot has its learners, one grid fuses their maps.

Real sessions (Zenoh on loopback, PyBullet, ONNX Runtime); the fused map is
checked against an independent fusion of the two robots' own maps, and two
runs that interleave the robots' patches differently give the same maps bit
for bit.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from irmap.framework.mapping.occupancy import DEFAULT_CLAMP
from irmap.framework.mapping.world import World, load_world
from irmap.sim_pybullet.simulation import Simulation

REPO = Path(__file__).resolve().parents[2]
MANIFEST = REPO / "deploy" / "two_robots.yaml"
ROBOTS = ("k3a", "k3b")
LEARNERS = ("classic", "nn_plus")
#: simulated seconds of each run: enough for the fused map to cover more than either robot's
DURATION_S = 10


def launch(out: Path, *sets: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "irmap.framework.cli", "launch", str(MANIFEST), "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    env = dict(os.environ, IRMAP_STATE_DIR=str(out.parent / f"state-{out.name}"), CI="1")
    return subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=out.parent, env=env)


def _maps(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with np.load(path) as z:
        return z["logodds"], z["observed"].astype(bool), z["origin"]


def _fused_by_hand(parts: list[Path], resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's map placed in one frame, log-odds summed in the robots' order, clamped, cropped."""
    loaded = [_maps(p) for p in parts]
    cells = [(int(round(o[1] / resolution)), int(round(o[0] / resolution))) for _l, _ob, o in loaded]
    i0 = min(i for i, _ in cells)
    j0 = min(j for _, j in cells)
    i1 = max(i + lo.shape[0] for (i, _), (lo, _ob, _o) in zip(cells, loaded))
    j1 = max(j + lo.shape[1] for (_, j), (lo, _ob, _o) in zip(cells, loaded))
    total = np.zeros((i1 - i0, j1 - j0), np.float32)
    seen = np.zeros_like(total, bool)
    for (i, j), (lo, ob, _o) in zip(cells, loaded):
        total[i - i0:i - i0 + lo.shape[0], j - j0:j - j0 + lo.shape[1]] += lo
        seen[i - i0:i - i0 + lo.shape[0], j - j0:j - j0 + lo.shape[1]] |= ob
    np.clip(total, *DEFAULT_CLAMP, out=total)
    rows, cols = np.nonzero(seen.any(axis=1))[0], np.nonzero(seen.any(axis=0))[0]
    crop = np.s_[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    return total[crop], seen[crop]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The shipped manifest, DURATION_S simulated s, twice: the second with a window of one scan (other interleavings)."""
    base = tmp_path_factory.mktemp("two")
    done = {}
    for name, sets in (("wide", ()), ("narrow", ("sim.window=1",))):
        out = base / name
        proc = launch(out, f"sim.duration_s={DURATION_S}", *sets)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        done[name] = (out, proc.stdout + proc.stderr)
    return done


def test_every_scan_of_each_robot_is_integrated_once_into_one_fused_map_per_learner(runs):
    out, output = runs["wide"]
    m = json.loads((out / "metrics.json").read_text())
    n = m["scans_published"]
    assert n == round(DURATION_S / 0.016) and m["sim"]["robots"] == list(ROBOTS)
    assert f"scans published {n} by each of 2 robots" in output
    for learner in LEARNERS:
        s = m["streams"][learner]
        assert (s["scans_integrated"], s["scans_lost"]) == (2 * n, 0), learner
        for robot in ROBOTS:
            assert (s["robots"][robot]["scans_integrated"], s["robots"][robot]["scans_lost"]) == (n, 0)
        # the fused map is the robots' maps added in log-odds, clamped once (occupancy.fuse), computed here apart
        logodds, observed, _origin = _maps(out / "maps" / f"{learner}.npz")
        want_l, want_o = _fused_by_hand([out / "maps" / f"{learner}.{r}.npz" for r in ROBOTS], 0.025)
        np.testing.assert_array_equal(observed, want_o)
        np.testing.assert_array_equal(logodds, want_l)
        assert (out / "maps" / f"{learner}.yaml").exists()  # the fused map is the one ROS gets


def test_the_fused_map_covers_more_than_either_robot_and_scores_at_least_as_well(runs):
    m = json.loads((runs["wide"][0] / "metrics.json").read_text())
    for learner in LEARNERS:
        s = m["streams"][learner]
        each = [s["robots"][r] for r in ROBOTS]
        assert s["coverage"] > max(e["coverage"] for e in each), learner
        for key in ("fitness_all", "fitness_occupied"):
            assert s[key] >= min(e[key] for e in each), (learner, key)
        assert s["fitness_all"] >= max(e["fitness_all"] for e in each) - 0.01, learner


def test_the_maps_do_not_depend_on_how_the_robots_patches_interleave(runs):
    for learner in LEARNERS:
        for name in (learner, *(f"{learner}.{r}" for r in ROBOTS)):
            a, b = (_maps(runs[k][0] / "maps" / f"{name}.npz") for k in ("wide", "narrow"))
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y, err_msg=name)


def test_the_recording_shows_both_robots(runs):
    out = runs["wide"][0]
    rerun = Path(sys.executable).with_name("rerun")
    done = subprocess.run([str(rerun), "rrd", "print", str(out / "session.rrd")], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, RERUN_ANALYTICS="0"))
    assert done.returncode == 0, done.stderr
    for entity in ("/world/robot", "/world/robots/k3b", "/world/robots/k3b/ir", "/maps/classic", "/maps/nn_plus"):
        assert f" - {entity} - " in done.stdout, entity


def test_robots_see_and_block_each_other():
    two = load_world(REPO / "deploy" / "worlds" / "two_robots.yaml")
    assert [rid for rid, _ in two.starts()] == list(ROBOTS)
    face = {"name": "face", "arena": {"size": [1.0, 0.6]}}
    alone = World.model_validate({**face, "start": {"pose": [0.3, 0.3, 0]}})
    pair = World.model_validate({**face, "robots": [{"id": "a", "pose": [0.3, 0.3, 0]},
                                                    {"id": "b", "pose": [0.5, 0.3, 180]}]})
    hold = lambda ir, t: (0.0, 0.0)  # noqa: E731
    with Simulation(alone, seed=1, controller=hold) as s1, Simulation(pair, seed=1, controller=hold) as s2:
        front = [k for k, h in enumerate(s1.description.ir_heading) if abs(h) < 0.3]
        ir1, (a, b) = s1.step().ir, s2.step_all()
        # a's front sensors see b 0.2 m ahead (centre to centre); alone they see the far wall or nothing
        assert all(a.ir[k] > 2 * ir1[k] for k in front), (a.ir, ir1)
        assert all(b.ir[k] > 2 * ir1[k] for k in front)
        # not itself: its rear sensors read as when alone (the same noise stream, a world of its own)
        rear = [k for k, h in enumerate(s1.description.ir_heading) if abs(abs(h) - np.pi) < 0.3]
        np.testing.assert_allclose(a.ir[rear], ir1[rear], rtol=0.2)
    drive = lambda ir, t: (0.1, 0.1)  # noqa: E731
    with Simulation(pair, seed=1, controller=drive) as sim:
        sim.others[0].controller = drive  # b drives towards a as well
        for _ in range(200):
            a, b = sim.step_all()
        # they met and stopped each other: their centres no nearer than two radii, less a little contact
        assert np.hypot(*(a.pose_true[:2] - b.pose_true[:2])) > 2 * sim.description.body.radius - 0.005


def test_a_world_that_names_its_robots_refuses_a_sim_robot_before_anything_starts(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(MANIFEST), "--out",
                           str(tmp_path / "out"), "--set", "sim.robot=k3"], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path, env=dict(os.environ, IRMAP_STATE_DIR=str(tmp_path / "state")))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "nodes.sim.config" in proc.stderr
    assert "names its robots (k3a, k3b): robot: k3 has no meaning; remove it" in proc.stderr
    assert not (tmp_path / "out" / "logs").exists()  # no process started
