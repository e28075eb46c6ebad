"""The PyBullet Khepera III: sensor geometry, collisions, IR readings, odometry, coverage."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from irmap.framework.mapping.robot import STEP_S, shipped_robot
from irmap.sim_pybullet.sensors import IRCone, IRModel
from irmap.sim_pybullet.simulation import PHYSICS_BEFORE, Physics, Simulation
from irmap.framework.mapping.world import World, load_world

#: the shipped Khepera III's description (deploy/robots/khepera3.yaml)
K3 = shipped_robot()

WORLDS = Path(__file__).resolve().parents[2] / "deploy" / "worlds"
STEPS_60S = round(60 / STEP_S)


def _empty(size=(0.8, 0.8), start=(0.4, 0.4, 0)) -> World:
    return World.model_validate({"name": "empty", "arena": {"size": list(size)}, "start": {"pose": list(start)}})


def _hold(left=0.0, right=0.0):
    return lambda ir, t: (left, right)


def test_sensor_rays_match_the_table_at_a_known_pose():
    pose = (0.41, 0.37, math.radians(35))
    with Simulation(_empty(), seed=0, controller=_hold()) as sim:
        sim.robot.reset(pose)
        np.testing.assert_allclose(sim.robot.pose(), pose, atol=1e-9)
        start, end = sim.robot.rays(sim.robot.pose())
    c, s = math.cos(pose[2]), math.sin(pose[2])
    for k, (x, y, _z, heading) in enumerate(K3.ir_poses):
        expected = (pose[0] + c * x - s * y, pose[1] + s * x + c * y, K3.ir_height)
        np.testing.assert_allclose(start[k], expected, atol=1e-12)
        direction = (end[k] - start[k]) / K3.ir_ray_length
        h = pose[2] + math.radians(heading)
        np.testing.assert_allclose(direction, (math.cos(h), math.sin(h), 0.0), atol=1e-12)


@pytest.mark.parametrize("yaw, wheels", [(180, 19.1), (0, -19.1), (135, 19.1)], ids=["ahead", "reversing", "corner"])
def test_robot_driven_at_a_wall_stays_outside(yaw, wheels):
    # Full speed for 10 s at the x = 0 wall (head on, backwards) or into the (0, 0) corner.
    with Simulation(_empty(start=(0.3, 0.4, yaw)), seed=0, controller=_hold(wheels, wheels)) as sim:
        poses = np.array([sim.step().pose_true for _ in range(round(10 / STEP_S))])
        tilt = sim.robot.tilt()
    # The body is centred 3.5 mm ahead of the robot frame (khepera3.md).
    cx = poses[:, 0] + K3.body.center[0] * np.cos(poses[:, 2])
    cy = poses[:, 1] + K3.body.center[0] * np.sin(poses[:, 2])
    gap = np.minimum(cx, cy) - K3.body.radius
    # Measured: at most 1.8 mm into the wall for a step or two when the back hits it.
    assert gap.min() >= -0.003
    assert gap[-1] < 0.002  # it did reach the wall and stays there
    assert tilt < math.radians(3)


def test_wheels_roll_as_their_kinematics_say():
    # Straight, an arc, a spin in place: the robot's motion is what its wheel turns give.
    # Before (cylinder wheels, cone friction, 4 substeps): 19 mm aside and 4 degrees off
    # in 0.42 m straight, 1.7 % too much turn in the arc; cone friction at 16 ms: 23 %.
    for left, right in [(10.0, 10.0), (6.0, 12.0), (-8.0, 8.0)]:
        with Simulation(_empty(size=(2.0, 2.0), start=(0.5, 1.0, 0)), seed=0, controller=_hold(left, right)) as sim:
            for _ in range(30):
                sim.step()
            a0, p0 = sim.robot.wheel_angles(), sim.robot.pose()
            yaw = 0.0
            prev = p0[2]
            for _ in range(round(2.0 / STEP_S)):
                p = sim.step().pose_true
                yaw += math.remainder(p[2] - prev, 2 * math.pi)
                prev = p[2]
            dl, dr = (sim.robot.wheel_angles() - a0) * K3.wheels.radius
        want = (dr - dl) / K3.axle_length
        if left == right:
            np.testing.assert_allclose(np.hypot(*(p - p0)[:2]), (dl + dr) / 2, rtol=0.002)
            assert abs(p[1] - p0[1]) < 0.002
            assert abs(yaw) < 0.005
        else:
            assert yaw == pytest.approx(want, rel=0.005), (left, right)


def test_a_sensor_pressed_on_a_wall_reads_contact():
    # Pushed head on at the x = 0 wall, ds3 and ds4 are 2 to 3 mm from it (they sit
    # 1.9 mm behind the body's front, 13 degrees off its axis), ds8 sees nothing.
    with Simulation(_empty(start=(0.3, 0.4, 180)), seed=0, controller=_hold(19.1, 19.1)) as sim:
        for _ in range(round(3 / STEP_S)):
            sim.step()
        d = sim.table_distances(sim.robot.pose())
    assert np.all((d[[3, 4]] > 0.0015) & (d[[3, 4]] < 0.004)), d
    assert d[8] == K3.ir_ray_length


def _exact_ray_distances(world: World, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference: each 2-D ray against every footprint's edges and circles; (distance, red), inf for none."""
    dist, red = np.full(len(start), np.inf), np.ones(len(start))
    for k, (s, e) in enumerate(zip(start[:, :2], end[:, :2])):
        d = e - s
        for sh in world.footprints():
            if sh.polygon is not None:
                a, b = sh.polygon, np.roll(sh.polygon, -1, axis=0)
                edge = b - a
                den = d[0] * edge[:, 1] - d[1] * edge[:, 0]
                w = a - s
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (w[:, 0] * edge[:, 1] - w[:, 1] * edge[:, 0]) / den
                    u = (w[:, 0] * d[1] - w[:, 1] * d[0]) / den
                ok = (den != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
                hits = t[ok]
            else:
                c, r = sh.circle
                w = s - c
                qa, qb, qc = d @ d, 2 * w @ d, w @ w - r * r
                disc = qb * qb - 4 * qa * qc
                hits = np.array([(-qb - math.sqrt(disc)) / (2 * qa)]) if disc >= 0 else np.array([])
                hits = hits[(hits >= 0) & (hits <= 1)]
            if len(hits) and hits.min() * np.hypot(*d) < dist[k]:
                dist[k], red[k] = hits.min() * np.hypot(*d), sh.red
    return dist, red


def test_ir_rays_measure_the_world_exactly():
    # Random poses in the unstructured arena (boxes, cylinders, a concave bracket, dark
    # objects): the distance the table is read at is the exact one, within the 0.01 mm
    # to which circles are polygons. (Cast at Bullet's convex shapes, polygons were seen
    # 1 mm too near and grazing rays hit up to 0.3 m before any surface.)
    world = load_world(WORLDS / "test_unstructured.yaml")
    rng = np.random.default_rng(5)
    sx, sy = world.arena.size
    shapes = world.footprints()
    with Simulation(world, seed=0, controller=_hold()) as sim:
        checked = 0
        while checked < 150:
            pose = (rng.uniform(0.08, sx - 0.08), rng.uniform(0.08, sy - 0.08), rng.uniform(-math.pi, math.pi))
            if any(sh.disc_overlaps(np.array(pose[:2]), K3.body.radius + 0.01) for sh in shapes):
                continue
            checked += 1
            start, end = sim.robot.rays(pose)
            dist, red = _exact_ray_distances(world, start, end)
            want = np.where(np.isfinite(dist), dist / (0.2 + 0.8 * red), K3.ir_ray_length)
            np.testing.assert_allclose(sim.table_distances(pose), want, atol=1e-4, err_msg=str(pose))


def test_white_plate_reads_the_table_mean():
    world = load_world(WORLDS / "calibration.yaml")
    n = 1500
    with Simulation(world, seed=2, controller=_hold()) as sim:
        ir = np.array([sim.step().ir for _ in range(n)], float)
        pose = sim.robot.pose()
    model = IRModel(K3.ir_lookup)
    for k in (3, 4):  # ds3/ds4: the plate face is 0.10 m ahead of them (calibration.yaml)
        d = 0.10 / math.cos(K3.ir_heading[k] + pose[2])
        mean, rel = float(model.mean(d)), float(model.rel_noise(d))
        # 5 standard errors of the mean (rel * mean / sqrt(n), about 0.5 %).
        assert abs(ir[:, k].mean() - mean) < 5 * rel * mean / math.sqrt(n), (k, ir[:, k].mean(), mean)
        assert ir[:, k].std() / mean == pytest.approx(rel, rel=0.1)
    # ds8 looks straight back at the x = 0 wall, 0.245 m away, far in the table's tail.
    d8 = pose[0] + K3.ir_poses[8, 0]
    mean8 = float(model.mean(d8))
    assert abs(ir[:, 8].mean() - mean8) < 5 * float(model.rel_noise(d8)) * mean8 / math.sqrt(n)
    # ds1 and ds6 look sideways: the plate and walls are out of range, the last row.
    assert ir[:, [1, 6]].mean() == pytest.approx(K3.ir_lookup[-1, 1], rel=0.1)


def test_same_seed_same_run_bit_for_bit():
    world = load_world(WORLDS / "demo.yaml")

    def run(seed):
        with Simulation(world, seed) as sim:
            steps = [sim.step() for _ in range(200)]
        return np.array([np.r_[s.t, s.ir, s.pose_true, s.pose_odom] for s in steps])

    a, b = run(11), run(11)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, run(12))


@pytest.fixture(scope="module")
def wander_60s():
    with Simulation(load_world(WORLDS / "demo.yaml"), seed=4) as sim:
        steps, tilt = [], 0.0
        for _ in range(STEPS_60S):
            steps.append(sim.step())
            tilt = max(tilt, sim.robot.tilt())
    return np.array([s.pose_true for s in steps]), np.array([s.pose_odom for s in steps]), tilt


def test_odometry_drifts_within_bounds(wander_60s):
    true, odom, _ = wander_60s
    travelled = np.hypot(*np.diff(true[:, :2], axis=0).T).sum()
    err = np.hypot(*(true[:, :2] - odom[:, :2]).T)
    # Measured (seed 4, 60 s, 8.8 m travelled): the error peaks at 0.13 m (1.5 %),
    # from wheel slip when reversing and turning; seeds 0-7 peak at 1 to 3 % (with
    # the former cone friction and 4 substeps: 2 to 17 %). Bound: 5 % of the
    # distance travelled; and it must drift at all (encoder ticks).
    print(f"travelled {travelled:.2f} m, odometry error max {err.max():.3f} m, final {err[-1]:.3f} m")
    assert travelled > 6.0
    assert err.max() < 0.05 * travelled
    assert err[-1] > 1e-3


def test_wandering_robot_stays_upright(wander_60s):
    # Measured: 0.4 degrees at most (seeds 0-7 in the three shipped worlds: 0.5).
    assert wander_60s[2] < math.radians(3)


def test_wandering_covers_the_demo_arena(wander_60s):
    true, _, _ = wander_60s
    sx, sy = load_world(WORLDS / "demo.yaml").arena.size
    cx, cy = np.meshgrid(np.arange(0.05, sx, 0.1), np.arange(0.05, sy, 0.1))
    cells = np.c_[cx.ravel(), cy.ravel()]
    dist = np.hypot(cells[:, None, 0] - true[None, ::5, 0], cells[:, None, 1] - true[None, ::5, 1])
    coverage = (dist.min(1) < 0.2).mean()
    # Measured over seeds 0..7: 0.82 to 0.96 of the 80 cells of 10 cm.
    print(f"coverage {coverage:.2f}")
    assert coverage >= 0.6


def test_concave_polygon_is_solid_where_it_is_not_its_hull():
    import pybullet as p

    u = [[0.3, 0.3], [0.6, 0.3], [0.6, 0.6], [0.5, 0.6], [0.5, 0.4], [0.4, 0.4], [0.4, 0.6], [0.3, 0.6]]
    world = World.model_validate({"name": "u", "arena": {"size": [1.0, 1.0]},
                                  "obstacles": [{"type": "polygon", "points": u, "red": 0.3}],
                                  "start": {"pose": [0.15, 0.85, 0]}})
    with Simulation(world, seed=0, controller=_hold()) as sim:
        down_notch, down_arm = p.rayTestBatch([[0.45, 0.9, 0.02], [0.35, 0.9, 0.02]], [[0.45, 0.0, 0.02], [0.35, 0.0, 0.02]],
                                              physicsClientId=sim.client)
        # Down the notch the ray reaches the U's bottom at y = 0.4; down an arm, its top at y = 0.6.
        assert down_notch[3][1] == pytest.approx(0.4, abs=2e-3)
        assert down_arm[3][1] == pytest.approx(0.6, abs=2e-3)
        assert sim.red[down_notch[0]] == 0.3


def _pole_world() -> World:
    """The robot faces +x in a 1.2 m arena (the far wall out of IR range); a pole of 3 mm
    radius stands 5 cm from ds3, 4 degrees to the left of its axis: ds3's one ray passes
    it 3.5 mm off, the rays of a 10 degree fan 2.5 and 5 degrees left of the axis hit it."""
    x, y = 0.3, 0.6
    sx, sy = x + K3.ir_poses[3, 0], y + K3.ir_poses[3, 1]
    h = K3.ir_heading[3] + math.radians(4)
    pole = [sx + 0.05 * math.cos(h), sy + 0.05 * math.sin(h)]
    return World.model_validate({"name": "pole", "arena": {"size": [1.2, 1.2]},
                                 "obstacles": [{"type": "cylinder", "center": pole, "radius": 0.003}],
                                 "start": {"pose": [x, y, 0]}})


def test_ir_cone_sees_a_thin_pole_the_single_ray_misses():
    world, n = _pole_world(), 600
    single = Simulation(world, seed=1, controller=_hold())
    cone = Simulation(world, seed=1, controller=_hold(), ir_cone=IRCone(rays=5, aperture_deg=10))
    with single, cone:
        d1, d5 = single.table_distances(single.robot.pose()), cone.table_distances(cone.robot.pose())
        r1 = np.array([single.step().ir for _ in range(n)], float)[:, 3]
        r5 = np.array([cone.step().ir for _ in range(n)], float)[:, 3]
    assert d1[3] == K3.ir_ray_length  # the single ray misses the pole
    # Two of the five rays meet it about 5 cm away, the three others nothing (Webots'
    # weighted mean distance, IRCone): D = 0.445 (0.176 + 0.212 + 0.225) + 0.05 (0.212 + 0.176).
    w = IRCone(rays=5, aperture_deg=10).weights
    assert d5[3] == pytest.approx(K3.ir_ray_length * w[:3].sum() + 0.05 * w[3:].sum(), abs=2e-3)
    model = IRModel(K3.ir_lookup)
    assert r1.mean() == pytest.approx(float(model.mean(K3.ir_ray_length)), abs=5 * r1.std() / math.sqrt(n))
    assert r5.mean() - r1.mean() > 5 * math.hypot(r1.std(), r5.std()) / math.sqrt(n)


def test_default_sensor_is_one_ray_and_a_cone_is_deterministic():
    world = load_world(WORLDS / "demo.yaml")

    def run(**kw):
        with Simulation(world, 3, **kw) as sim:
            return np.array([np.r_[s.ir, s.pose_true, s.pose_odom] for s in (sim.step() for _ in range(150))])

    one = run()
    # One ray, explicitly or as Webots collapses rays with no aperture, is the default, bit for bit.
    assert np.array_equal(one, run(ir_cone=IRCone()))
    assert np.array_equal(one, run(ir_cone=IRCone(rays=7, aperture_deg=0)))
    fan = run(ir_cone=IRCone(rays=5, aperture_deg=20))
    assert np.array_equal(fan, run(ir_cone=IRCone(rays=5, aperture_deg=20)))
    assert not np.array_equal(fan, one)


def test_physics_before_is_still_selectable():
    # The former settings (4 substeps of 4 ms, cone friction), which `irmap bench sim` compares.
    world = load_world(WORLDS / "demo.yaml")
    with Simulation(world, 0, physics=PHYSICS_BEFORE) as sim:
        poses = np.array([sim.step().pose_true for _ in range(200)])
    assert np.hypot(*(poses[-1] - poses[0])[:2]) > 0.1
    with pytest.raises(ValueError):
        Physics(substeps=0)


def test_sim_node_config_takes_an_ir_cone():
    from pydantic import ValidationError

    from irmap.sim_pybullet.node import Config

    base = {"world": str(WORLDS / "demo.yaml")}
    assert Config.model_validate(base).ir_cone is None
    cfg = Config.model_validate({**base, "ir_cone": {"rays": 5, "aperture_deg": 10}})
    assert (cfg.ir_cone.rays, cfg.ir_cone.aperture_deg, cfg.ir_cone.gaussian_width) == (5, 10.0, 1.0)
    for bad, match in [({"rays": 5}, "aperture_deg > 0"), ({"rays": 0, "aperture_deg": 10}, "rays"),
                       ({"rays": 3, "aperture_deg": 10, "width": 2}, "width"),
                       ({"rays": 3, "aperture_deg": -1}, "aperture_deg")]:
        with pytest.raises(ValidationError, match=match):
            Config.model_validate({**base, "ir_cone": bad})


def test_sim_node_config_names_its_controller(tmp_path):
    import yaml

    from irmap.framework.errors import ManifestError
    from irmap.framework.manifest import load_manifest
    from irmap.sim_pybullet.node import Config

    base = {"world": str(WORLDS / "demo.yaml")}
    assert Config.model_validate(base).controller == "wander"
    assert Config.model_validate({**base, "controller": "explore"}).controller == "explore"
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({"session": "s", "nodes": {"sim": {"kind": "sim", "config": {
        **base, "controller": "spiral"}}}}, sort_keys=False))
    with pytest.raises(ManifestError) as err:
        load_manifest(path)
    text = str(err.value)
    assert str(path) in text and "controller" in text and "'wander' or 'explore'" in text


def test_bench_sim_prints_each_worlds_rtf_and_ratios(capsys):
    from irmap.framework.cli import main

    rc = main(["bench", "sim", "--duration", "0.4", "--worlds", "demo", str(WORLDS / "calibration.yaml"),
               "--variants", "before", "cone", "--no-pin", "--breakdown"])
    out = capsys.readouterr().out
    assert rc == 0, out
    header = next(line for line in out.splitlines() if line.startswith("world"))
    assert header.split()[1:] == ["default", "before", "cone"]
    for world in ("demo", str(WORLDS / "calibration.yaml")):
        row = next(line for line in out.splitlines() if line.startswith(world))
        cells = re.findall(r"(\d+\.\d) \((\d\.\d\d)\)", row)
        assert len(cells) == 3 and cells[0][1] == "1.00" and all(float(rtf) > 0 for rtf, _ in cells)
    assert "physics (Bullet step)" in out and "controller (Wanderer)" in out
    assert main(["bench", "sim", "--worlds", "no_such_world", "--no-pin"]) == 2


def test_the_robots_urdf_file_is_removed_once_loaded(tmp_path):
    """PyBullet loads a robot from a file: the simulator writes it to a temporary file and removes it once
    loaded. It used to stay in /tmp after every simulator process (a node leaves with os._exit, past atexit:
    hundreds of files after a test suite)."""
    import os
    import subprocess
    import sys

    script = ("from irmap.framework.mapping.world import load_world\n"
              "from irmap.sim_pybullet.simulation import Simulation\n"
              "import glob, os, sys\n"
              f"with Simulation(load_world({str(Path(__file__).resolve().parents[2] / 'deploy/worlds/demo.yaml')!r}), "
              "seed=0) as sim:\n"
              "    sim.step()\n"
              "    print(len(glob.glob(sys.argv[1] + '/*.urdf')), flush=True)\n"
              "os._exit(0)  # as the node runner leaves\n")
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "TMPDIR": str(tmp_path)})
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[-1] == "0"  # gone while the simulation runs
    assert list(tmp_path.glob("*")) == []


def test_a_robot_pinned_between_obstacles_gets_free():
    from irmap.framework.mapping.world import random_world

    # protocol arena 26's drive, where the wanderer pinned the robot at (0.451, 0.459) from about 100 s on,
    # backing off into an obstacle behind and cutting every turn short, until its escape (controller.py)
    with Simulation(random_world(100026), seed=200026) as sim:
        poses = [sim.step().pose_true[:2].copy() for _ in range(int(round(160 / STEP_S)))]
    at_110, at_160 = poses[int(110 / STEP_S)], poses[-1]
    assert np.hypot(*(at_160 - at_110)) > 0.05, (at_110, at_160)


def _written(tmp_path: Path, seed: int) -> World:
    """``random_world(seed)`` written to a file and read back, as the protocol and the stage drives load it (a
    world read back drives differently from the one in memory)."""
    from irmap.framework.mapping.world import dump_world, random_world

    path = tmp_path / f"random_{seed}.yaml"
    path.write_text(dump_world(random_world(seed)))
    return load_world(path)


@pytest.mark.parametrize("loose", [True, False])
def test_a_robot_pinned_loosely_gets_free_only_by_the_loose_count(tmp_path, monkeypatch, loose):
    """Protocol arena 37's drive (its world file, as ``irmap world random --seed 100037`` writes it): from about
    348 s the front cut each turn two or three steps in, so the first-step count never fired and the robot stood
    still for 188 s. The loose count (``LOOSE_PINNED_CUTS`` turns cut within ``LOOSE_CUT_S``) frees it."""
    from irmap.sim_pybullet import controller
    from irmap.sim_pybullet.cli import still_stretches

    if not loose:
        monkeypatch.setattr(controller, "LOOSE_PINNED_CUTS", 10**9)
    with Simulation(_written(tmp_path, 100037), seed=200037) as sim:
        poses = np.array([sim.step().pose_true[:3].copy() for _ in range(int(round(420 / STEP_S)))])
    _, longest, since = still_stretches(poses, STEP_S)
    if loose:
        assert longest < 20, (longest, since)
    else:  # without it, the pin this test is about (and the test would not see a regression)
        assert longest >= 60 and 340 <= since <= 360, (longest, since)


def test_the_loose_count_leaves_a_drive_it_never_fires_in_the_same_pose_by_pose(tmp_path, monkeypatch):
    """Map-stage arena ``random_10``'s drive (its world file, seed 300010): the first count frees its robot from
    about 182 s on and the loose count never fires, so the drive is the one the shipped stages were trained on,
    pose by pose, with the loose count and without it."""
    from irmap.sim_pybullet import controller

    world = _written(tmp_path, 10)

    def drive() -> tuple[np.ndarray, int]:
        escapes, last = 0, None
        poses = []
        with Simulation(world, seed=300010) as sim:
            for _ in range(int(round(240 / STEP_S))):
                poses.append(sim.step().pose_true[:3].copy())
                state = sim.controller.state
                escapes += state == "escape" and last != "escape"
                last = state
        return np.array(poses), escapes

    with_loose, escapes = drive()
    monkeypatch.setattr(controller, "LOOSE_PINNED_CUTS", 10**9)
    without, escapes_without = drive()
    assert escapes == escapes_without >= 1  # the first count fired: the drive is one the counts touch
    assert np.array_equal(with_loose, without)
