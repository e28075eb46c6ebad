"""The explorer (sim_pybullet/controller.py): its memory and its turns by hand, then real PyBullet drives."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from irmap.framework.mapping.robot import STEP_S, shipped_robot
from irmap.framework.mapping.world import load_world, random_world
from irmap.learners_onnx.train_stage import STAGE_SIM_SEED
from irmap.sim_pybullet.cli import passed_share
from irmap.sim_pybullet.controller import CONTROLLERS, DEFAULT_CONTROLLER, Explorer, Wanderer
from irmap.sim_pybullet.sensors import IRModel
from irmap.sim_pybullet.simulation import Simulation

REPO = Path(__file__).resolve().parents[2]
K3 = shipped_robot()
MISS = float(K3.ir_lookup[-1, 1])  # what a sensor that sees nothing reads


def _misses() -> np.ndarray:
    return np.full(K3.n_ir, MISS)


def test_seeing_marks_the_cells_near_the_robot_visited_and_where_a_close_reading_ends_blocked():
    ex = Explorer(1)
    ir = _misses()
    ir[3] = float(IRModel(K3.ir_lookup).mean(0.05))  # ds3, 13.3 degrees left of ahead, sees something at 5 cm
    ex.see((1.0, 2.0, math.pi / 2), ir)
    c = ex._cell(1.0, 2.0)
    assert ex.visited[c] and ex.visited.sum() == len(ex._disk[0]) > 1
    far = ex._cell(1.0 + 2 * ex.seen_m, 2.0)
    assert not ex.visited[far]
    # the end of ds3's beam: its position on the robot, then 5 cm along its heading, the robot facing +y
    sx, sy = K3.ir_xy[3]
    h = math.pi / 2 + K3.ir_heading[3]
    end = (1.0 - sy + 0.05 * math.cos(h), 2.0 + sx + 0.05 * math.sin(h))
    assert np.argwhere(ex.blocked).tolist() == [list(ex._cell(*end))]
    ex.see((1.0, 2.0, math.pi / 2), _misses())  # nothing close: nothing more blocked
    assert ex.blocked.sum() == 1


def _walled_explorer(**kw) -> Explorer:
    """An explorer that has been everywhere west of its start's cell, and in it, and nowhere east."""
    ex = Explorer(1, random_share=0.0, **kw)
    ex.see((0.0, 0.0, 0.0), _misses())
    ex.visited[:ex._last_cell[0] + 1] = True
    return ex


def test_novelty_prefers_the_heading_towards_cells_not_visited():
    ex = _walled_explorer()
    east, north_east, north, west = ex._novelty(np.array([0.0, math.pi / 4, math.pi / 2, math.pi]))
    assert east > 0 and north_east > 0 and north == west == 0.0
    best = ex._rel[np.argmax(ex._novelty(ex._rel))]
    assert abs(math.remainder(best, 2 * math.pi)) < math.pi / 2  # the best of all 24 headings is an eastward one
    ex.blocked[ex._cell(0.1, 0.0)] = True  # a wall 10 cm ahead: the ray stops there
    assert ex._novelty(np.array([0.0]))[0] < east


def test_a_turn_goes_to_the_newest_heading_and_a_straight_way_is_kept():
    ex = Explorer(1, random_share=0.0)
    ex.see((0.0, 0.0, 0.0), _misses())
    i0, j0 = ex._last_cell
    ex.visited[:] = True
    ex.visited[i0 + 3:, j0 - 1:j0 + 2] = False  # nothing new but a corridor straight east
    ex.see((0.0, 0.0, math.pi), _misses())  # facing west
    ex._start_turn(10.0)
    assert ex.state == "turn"
    turned = (ex.until - 10.0) * ex._spin_rate  # the spin's angle, rad
    assert turned == pytest.approx(math.pi, abs=2 * math.pi / 24)  # turned round, to face east
    ex.state = "cruise"
    ex.see((0.0, 0.0, 0.0), _misses())  # facing east: the best way is ahead
    ex._start_turn(20.0)
    assert ex.state == "cruise" and ex.next_turn > 20.0


def test_a_turn_after_a_back_off_takes_the_newest_heading_on_the_side_away_from_the_obstacle():
    ex = Explorer(1, random_share=0.0)
    ex.see((0.0, 0.0, math.pi / 2), _misses())  # facing north
    i0, j0 = ex._last_cell
    ex.visited[:] = True
    ex.visited[i0 + 3:, j0 - 1:j0 + 2] = False  # a long corridor east: to the right
    for k in range(3, 7):  # a shorter one north-west: to the left
        ex.visited[i0 - k - 1:i0 - k + 2, j0 + k - 1:j0 + k + 2] = False
    ex._start_turn(5.0)
    assert ex.side == -1.0  # free to choose: the long corridor, a right turn
    ex.state = "cruise"
    ex._start_turn(6.0, side=1.0)  # a back-off says turn left
    assert ex.state == "turn" and ex.side == 1.0
    assert (ex.until - 6.0) * ex._spin_rate == pytest.approx(math.pi / 4, abs=2 * math.pi / 24)  # north-west


def test_beyond_its_memory_the_explorer_turns_as_the_wanderer():
    ex = Explorer(1, random_share=0.0)
    ex.see((0.0, 0.0, 0.0), _misses())
    for pose in [(5.0, 0.0, 0.0), (-5.0, -1.0, 0.0)]:  # past extent_m (4 m) from the start, each side
        ex.see(pose, _misses())
        ex.state = "cruise"
        ex._start_turn(1.0)
        assert ex.state == "turn" and 0.4 <= (ex.until - 1.0) * ex._spin_rate <= math.pi
    with pytest.raises(ValueError, match="2 or more headings"):
        Explorer(1, headings=1)


def _pocket(ex: Explorer, gap: bool) -> tuple[int, int]:
    """Everything visited but a pocket north of a blocked wall, through a one-cell gap (or none); the start's cell."""
    i0, j0 = ex._last_cell
    ex.visited[:] = True
    ex.visited[i0 - 20:i0 + 20, j0 + 9:j0 + 20] = False
    ex.blocked[i0 - 20:i0 + 20, j0 + 8] = True
    ex.blocked[i0 - 21, j0 - 1:j0 + 21] = ex.blocked[i0 + 20, j0 - 1:j0 + 21] = True
    ex.blocked[i0 - 21:i0 + 21, j0 + 20] = True
    if gap:
        ex.blocked[i0, j0 + 8] = False
    return i0, j0


def test_with_nothing_new_along_any_ray_the_way_to_the_nearest_unvisited_cell_is_taken():
    ex = Explorer(1, random_share=0.0, horizon_m=0.2)
    ex.see((0.0, 0.0, 0.0), _misses())
    _pocket(ex, gap=True)
    assert ex._frontier_heading() == pytest.approx(math.pi / 2)  # straight north, through the gap
    assert ex._novelty(ex._rel).max() == 0.0  # the rays see nothing new within 0.2 m
    ex._start_turn(3.0)
    assert ex.state == "turn" and ex.side == 1.0
    assert (ex.until - 3.0) * ex._spin_rate == pytest.approx(math.pi / 2)
    walled = Explorer(1, random_share=0.0, horizon_m=0.2)
    walled.see((0.0, 0.0, 0.0), _misses())
    _pocket(walled, gap=False)
    assert walled._frontier_heading() is None  # walled off: no way, and the turn is a random one
    walled._start_turn(3.0)
    assert walled.state == "turn" and 0.4 <= (walled.until - 3.0) * walled._spin_rate <= math.pi


def test_the_controllers_are_named_and_wander_stays_the_default():
    assert CONTROLLERS == {"wander": Wanderer, "explore": Explorer} and DEFAULT_CONTROLLER == "wander"
    with pytest.raises(ValueError, match="give one of wander, explore"):
        Simulation(random_world(1), seed=1, drive="spiral")


# ---- real drives

def _path(world, drive: str, seconds: float, seed: int) -> np.ndarray:
    with Simulation(world, seed=seed, drive=drive) as sim:
        return np.array([sim.step().pose_true for _ in range(int(round(seconds / STEP_S)))])


def test_an_explorers_drive_is_the_same_bit_for_bit_and_not_the_wanderers():
    world = random_world(3)
    a, b = _path(world, "explore", 20.0, 5), _path(world, "explore", 20.0, 5)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, _path(world, "wander", 20.0, 5))


def test_every_robot_of_a_world_explores_by_its_own_pose():
    with Simulation(load_world(REPO / "deploy" / "worlds" / "two_robots.yaml"), seed=2, drive="explore") as sim:
        for _ in range(50):
            steps = sim.step_all()
        controllers = [sim.controller] + [o.controller for o in sim.others]
        assert len(controllers) >= 2 and all(isinstance(c, Explorer) for c in controllers)
        for c, s in zip(controllers, steps):
            assert c.visited[c._cell(*s.pose_true[:2])]  # it marked where it is, not where another robot is


def test_the_explorer_covers_training_arenas_faster_than_the_wanderer():
    """Training arenas random_world(1..6), their stage drives' seeds, 120 s: the share of each arena's free cells
    passed within 0.15 m.
    Measured: wander 0.64 0.90 0.79 0.84 0.78 0.67 (mean 0.77), explore 0.80 0.95 0.95 0.78 0.93 0.84 (0.88)."""
    wander, explore = [], []
    for k in range(1, 7):
        world = random_world(k)
        wander.append(passed_share(world, _path(world, "wander", 120.0, STAGE_SIM_SEED + k)))
        explore.append(passed_share(world, _path(world, "explore", 120.0, STAGE_SIM_SEED + k)))
    print("wander", np.round(wander, 2), "explore", np.round(explore, 2))
    assert np.mean(explore) > np.mean(wander) + 0.05
    assert sum(e > w for e, w in zip(explore, wander)) >= 4
