"""irmap.learners_onnx.dataset: a tiny dataset is deterministic per seed, its labels are the ground truth."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from irmap.learners_onnx.dataset import Dataset, DatasetError, make_dataset, register, run_standalone
from irmap.learners_onnx.features import cells_in_range
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.world import ground_truth, load_world, random_world

REPO = Path(__file__).resolve().parents[2]
SQUARE = REPO / "deploy" / "worlds" / "train_square.yaml"


@pytest.fixture(scope="module")
def tiny():
    return make_dataset([SQUARE, random_world(11)], duration_s=2.0, seed=3, every=5)


def test_tiny_dataset_shapes_and_meta(tiny):
    s = tiny.n_scans
    assert s == 2 * (125 // 5)  # 2 s of 16 ms steps, every 5th, two worlds
    assert tiny.ir.shape == (s, 9) and tiny.ir.dtype == np.float32
    assert tiny.pose.shape == (s, 3) and tiny.pose.dtype == np.float64
    assert tiny.scan_index.dtype == np.int32 and tiny.cells.dtype == np.int32 and tiny.labels.dtype == np.uint8
    assert np.all(np.diff(tiny.scan_index) >= 0) and tiny.scan_index[-1] == s - 1
    assert list(tiny.world) == [0] * 25 + [1] * 25
    m = tiny.meta
    assert [w["name"] for w in m["worlds"]] == ["train_square", "random_11"]
    assert m["worlds"][0]["sha256"] == hashlib.sha256(SQUARE.read_bytes()).hexdigest()
    assert len(m["worlds"][1]["sha256"]) == 64
    assert (m["seed"], m["duration_s"], m["every"], m["resolution"]) == (3, 2.0, 5, PAPER_RESOLUTION)
    assert "irmap_version" in m


def test_labels_and_cells_match_ground_truth(tiny):
    worlds = [load_world(SQUARE), random_world(11)]
    for k in (0, 7, 30, 49):
        rows = tiny.scan_index == k
        gt = ground_truth(worlds[tiny.world[k]], PAPER_RESOLUTION)
        in_range = cells_in_range(tiny.pose[k], PAPER_RESOLUTION)
        # the cells in range that lie in the world: beyond the walls is not free space
        assert np.array_equal(tiny.cells[rows], in_range[gt.inside(in_range)])
        if k == 0:
            assert len(tiny.cells[rows]) < len(in_range)  # the start, near two walls, reaches past them
        assert np.array_equal(tiny.labels[rows], gt.lookup(tiny.cells[rows]).astype(np.uint8))
    assert 0 < tiny.labels.mean() < 0.5  # the start pose of train_square is near two walls


def test_deterministic_per_seed(tiny, tmp_path):
    again = make_dataset([SQUARE, random_world(11)], duration_s=2.0, seed=3, every=5)
    assert again.to_bytes() == tiny.to_bytes()
    other = make_dataset([SQUARE], duration_s=2.0, seed=4, every=5)
    assert not np.array_equal(other.ir, tiny.ir[:25])
    sha = tiny.save(tmp_path / "d.npz")
    assert sha == hashlib.sha256((tmp_path / "d.npz").read_bytes()).hexdigest()
    back = Dataset.load(tmp_path / "d.npz")
    assert back.meta == tiny.meta and np.array_equal(back.cells, tiny.cells) and np.array_equal(back.ir, tiny.ir)


def test_a_dataset_driven_by_the_explorer_records_its_drive_and_says_so(tiny):
    """--controller explore: the scans are the explorer's drive (its true poses, step for step), meta names it;
    the wanderer's dataset (the default, the shipped models' data) has no such key, so its bytes are as before."""
    from irmap.sim_pybullet.simulation import Simulation

    world, seconds, seed = random_world(3), 20.0, 5  # 20 s: the explorer has turned away from the wanderer's path
    ds = make_dataset([world], duration_s=seconds, seed=seed, every=25, controller="explore")
    with Simulation(world, seed, drive="explore") as sim:
        poses = np.array([sim.step().pose_true for _ in range(int(round(seconds / sim.step_s)))])
    assert np.array_equal(ds.pose, poses[24::25])
    assert ds.meta["controller"] == "explore" and "controller" not in tiny.meta
    wander = make_dataset([world], duration_s=seconds, seed=seed, every=25)
    assert not np.array_equal(wander.pose, ds.pose) and "controller" not in wander.meta


def test_cli_writes_the_npz(tmp_path, capsys):
    out = tmp_path / "cli.npz"
    rc = run_standalone(register, ["--world", str(SQUARE), "--random-worlds", "1", "--duration", "0.5",
                                   "--every", "2", "--seed", "1", "--out", str(out), "--quiet"])
    assert rc == 0
    ds = Dataset.load(out)
    assert [w["name"] for w in ds.meta["worlds"]] == ["train_square", "random_2"]
    with np.load(out) as z:
        assert json.loads(str(z["meta"])) == ds.meta
    assert ds.n_scans == 30  # 0.5 s / 16 ms = 31 steps, every 2nd: 15 per world
    assert f"{out}: 30 scans" in capsys.readouterr().out
    rc = run_standalone(register, ["--world", str(SQUARE), "--duration", "0.5", "--every", "2", "--seed", "1",
                                   "--controller", "explore", "--out", str(tmp_path / "explore.npz"), "--quiet"])
    assert rc == 0 and Dataset.load(tmp_path / "explore.npz").meta["controller"] == "explore"
    assert "controller" not in ds.meta


def test_a_bad_file_is_a_dataset_error(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="cannot read"):
        Dataset.load(bad)
    np.savez(tmp_path / "other.npz", a=np.zeros(2))
    with pytest.raises(DatasetError, match="missing array 'ir'"):
        Dataset.load(tmp_path / "other.npz")
