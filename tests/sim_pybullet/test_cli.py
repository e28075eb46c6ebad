"""``irmap world``: random worlds that read back, checks that name lines, pictures."""

from __future__ import annotations

import numpy as np

from irmap.framework.cli import main
from irmap.framework.mapping.world import ground_truth, load_world


def test_random_world_is_valid_deterministic_and_seed_dependent(tmp_path, capsys):
    a, b, c = tmp_path / "a.yaml", tmp_path / "b.yaml", tmp_path / "c.yaml"
    assert main(["world", "random", "--seed", "7", "--out", str(a)]) == 0
    assert main(["world", "random", "--seed", "7", "--out", str(b)]) == 0
    assert main(["world", "random", "--seed", "8", "--out", str(c), "--obstacles", "5", "--size", "2", "1.5"]) == 0
    assert a.read_text() == b.read_text() != c.read_text()
    w = load_world(c)
    assert len(w.obstacles) == 5 and w.arena.size == (2.0, 1.5)
    assert ground_truth(w, 0.025).occupied.any()
    assert "random_7, 8 obstacles" in capsys.readouterr().out


def test_check_names_the_line_of_a_broken_world(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: w\narena: {size: [1, 1]}\nobstacles:\n  - {type: box, center: [2, 2], size: [0.1, 0.1]}\n"
                   "start: {pose: [0.5, 0.5, 0]}\n")
    assert main(["world", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:4 obstacles.0: obstacle lies outside the arena" in err and "Traceback" not in err


def test_show_writes_a_png(tmp_path):
    out = tmp_path / "w.png"
    assert main(["world", "show", "deploy/worlds/demo.yaml", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 200


def test_still_stretches_finds_where_the_robot_stood():
    from irmap.sim_pybullet.cli import still_stretches

    step = 0.016
    t = np.arange(int(20 / step)) * step
    x = np.where(t < 10, 0.05 * t, np.where(t < 16, 0.5, 0.5 + 0.05 * (t - 16)))  # moves, stands 6 s, moves
    poses = np.stack([x, np.zeros_like(t), np.zeros_like(t)], 1)
    total, longest, since = still_stretches(poses, step)
    assert total == longest and 4.0 <= longest <= 6.0 and 10.0 <= since <= 12.0
    spin = poses.copy()
    spin[:, 2] = t  # turning in place is not standing still
    spin[:, 0] = 0.0
    assert still_stretches(spin, step)[0] == 0.0


def test_world_drive_drives_as_the_simulator_and_reports_stillness(capsys):
    import json

    from irmap.framework.mapping.robot import STEP_S
    from irmap.sim_pybullet.simulation import Simulation

    assert main(["world", "drive", "deploy/worlds/demo.yaml", "--seed", "1", "--duration", "20", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["duration_s"] == 20.0 and 0 <= report["longest_still_s"] <= report["still_s"] < 20
    with Simulation(load_world("deploy/worlds/demo.yaml"), seed=1) as sim:
        for _ in range(int(round(20 / STEP_S))):
            pose = sim.step().pose_true
    assert report["final_pose"] == [round(float(v), 4) for v in pose[:3]]  # the session's drive, not another
    assert report["controller"] == "wander" and 0 < report["passed_share"] <= 1


def test_world_drive_drives_with_the_controller_it_is_given(capsys, tmp_path):
    import json

    from irmap.framework.mapping.robot import STEP_S
    from irmap.sim_pybullet.cli import passed_share
    from irmap.sim_pybullet.simulation import Simulation

    world = load_world("deploy/worlds/demo.yaml")
    plot = tmp_path / "path.png"
    assert main(["world", "drive", "deploy/worlds/demo.yaml", "--seed", "1", "--duration", "20", "--controller",
                 "explore", "--plot", str(plot), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    with Simulation(world, seed=1, drive="explore") as sim:
        poses = np.array([sim.step().pose_true for _ in range(int(round(20 / STEP_S)))])
    assert report["controller"] == "explore" and report["final_pose"] == [round(float(v), 4) for v in poses[-1]]
    assert report["passed_share"] == round(passed_share(world, poses), 4)
    # the path over the ground truth: blue where it began, red where it ended, the rest the world as `show` draws it
    from irmap.sim_pybullet.cli import PATH_END, PATH_START, draw_path, render

    assert report["plot"] == str(plot) and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img, bare = draw_path(world, poses), render(world, 0.025)
    assert img.shape == bare.shape
    gt = ground_truth(world, 0.025)
    h = img.shape[0]
    for pose, colour in [(poses[0], PATH_START), (poses[-1], PATH_END)]:
        r = h - 1 - int((pose[1] - gt.origin[1]) / 0.025 * 4)
        c = int((pose[0] - gt.origin[0]) / 0.025 * 4)
        assert np.abs(img[r, c].astype(int) - colour).max() <= 8  # (a pose moments later may be drawn over it)
    changed = np.any(img != bare, axis=2)
    assert 0 < changed.mean() < 0.2  # a path, not a repainted world
    assert main(["world", "drive", "deploy/worlds/demo.yaml", "--duration", "2"]) == 0
    assert "the robot passed within 0.15 m of" in capsys.readouterr().out
