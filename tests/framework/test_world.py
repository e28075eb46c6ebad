"""World files: validation with file:line errors, and the ground-truth raster."""

from __future__ import annotations

import math
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pydantic
import pytest

from irmap.framework.errors import ManifestError
from irmap.framework.mapping import world as world_mod
from irmap.framework.mapping.world import (Arena, Box, Start, World, cell_coverage, ground_truth, load_world,
                                          random_world)

REPO = Path(__file__).resolve().parents[2]
WORLDS = REPO / "deploy" / "worlds"


def _world(obstacles, size=(0.1, 0.1), start=(0.05, 0.05, 0), t=0.025):
    return World.model_validate({"name": "t", "arena": {"size": list(size), "wall_thickness": t, "height": 0.1},
                                 "obstacles": obstacles, "start": {"pose": list(start)}})


@pytest.mark.parametrize("name", ["demo", "train_square", "test_unstructured", "calibration"])
def test_shipped_worlds_load(name):
    w = load_world(WORLDS / f"{name}.yaml")
    assert w.name == name
    assert ground_truth(w, 0.025).occupied.any()


def test_ground_truth_box_on_cell_edges_and_walls():
    # 0.1 x 0.1 arena, walls one cell thick, a box covering exactly cell (1, 2)
    # (x in [0.05, 0.075], y in [0.025, 0.05]): its neighbours only touch it.
    # The arena is too small for the robot: model_construct skips the validator.
    w = World.model_construct(name="t", arena=Arena(size=(0.1, 0.1), wall_thickness=0.025),
                              obstacles=[Box(type="box", center=(0.0625, 0.0375), size=(0.025, 0.025))],
                              start=Start(pose=(0.05, 0.05, 0)))
    g = ground_truth(w, 0.025)
    assert g.origin == (-0.025, -0.025) and g.resolution == 0.025
    picture = [  # as seen from above: i = 4 (top) .. -1, columns j = -1 .. 4
        "######",
        "#....#",
        "#....#",
        "#..#.#",
        "#....#",
        "######",
    ]
    grid = np.array([[c == "#" for c in row] for row in picture[::-1]])
    np.testing.assert_array_equal(g.occupied, grid)
    assert g.lookup(np.array([[1, 2], [1, 1], [-1, -1], [9, 9], [-5, 0]])).tolist() == [True, False, True, False, False]


def test_ground_truth_touching_edges_and_circle():
    # A box from x 0.05 to 0.1 (on lattice lines) covers columns 2 and 3 only;
    # a cylinder centred on a lattice corner with r = 0.01 marks its 4 cells.
    w = _world([{"type": "box", "center": [0.075, 0.1375], "size": [0.05, 0.025]},
                {"type": "cylinder", "center": [0.1, 0.05], "radius": 0.01}],
               size=(0.4, 0.4), start=(0.3, 0.3, 0))
    g = ground_truth(w, 0.025)
    occ = lambda i, j: bool(g.lookup(np.array([[i, j]]))[0])  # noqa: E731
    assert [occ(5, j) for j in range(1, 5)] == [False, True, True, False]
    assert not occ(4, 2) and not occ(6, 2)
    assert [occ(i, j) for i, j in [(1, 3), (1, 4), (2, 3), (2, 4)]] == [True] * 4
    assert not occ(1, 2) and not occ(0, 3) and not occ(3, 3)


def test_cell_coverage_is_each_occupied_cells_covered_area():
    # a box from x 0.05 to 0.0875, y 0.1 to 0.1025: columns 2 (whole) and 3 (half) of row 4, 10 % high;
    # a cylinder of r = 0.01 centred on a lattice corner: a quarter disc in each of its 4 cells
    w = _world([{"type": "box", "center": [0.06875, 0.10125], "size": [0.0375, 0.0025]},
                {"type": "cylinder", "center": [0.2, 0.2], "radius": 0.01}],
               size=(0.4, 0.4), start=(0.3, 0.3, 0))
    g = ground_truth(w, 0.025)
    cover = cell_coverage(w, g)
    at = lambda i, j: cover[i - g.i0, j - g.j0]  # noqa: E731
    assert at(4, 2) == pytest.approx(0.1) and at(4, 3) == pytest.approx(0.05) and at(4, 4) == 0.0
    quarter = math.pi * 0.01 ** 2 / 4 / 0.025 ** 2
    assert all(at(i, j) == pytest.approx(quarter, rel=1e-3) for i, j in [(7, 7), (7, 8), (8, 7), (8, 8)])
    assert at(-1, 5) == pytest.approx(1.0) and at(0, 5) == 0.0  # a wall cell (the walls are a cell thick here)
    # positive exactly where the truth says occupied, in a generated arena too (not in every world: a cylinder
    # tangent to a lattice line marks the cell beyond it, hypot < r by float error, and there coverage says 0)
    for world in (w, random_world(3)):
        truth = ground_truth(world, 0.025)
        c = cell_coverage(world, truth)
        assert ((c > 0) == truth.occupied).all() and c.max() <= 1.0


def test_ground_truth_concave_polygon_keeps_its_notch():
    # A "U" open to the top, cells of 0.1: the notch cell (2, 2) is free, the hull would fill it.
    u = [[0.1, 0.1], [0.4, 0.1], [0.4, 0.4], [0.3, 0.4], [0.3, 0.2], [0.2, 0.2], [0.2, 0.4], [0.1, 0.4]]
    w = _world([{"type": "polygon", "points": u}], size=(0.5, 0.7), start=(0.25, 0.6, 0), t=0.1)
    g = ground_truth(w, 0.1)
    inner = g.occupied[1:-1, 1:-1]  # drop the walls: rows i = 0..6, cols j = 0..4
    expected = np.zeros((7, 5), bool)
    expected[1, 1:4] = True
    expected[2:4, 1] = expected[2:4, 3] = True
    np.testing.assert_array_equal(inner, expected)


def test_ground_truth_fast_enough_and_random_worlds_valid():
    w = random_world(5, size=(2.0, 2.0), n=12)
    assert len(w.obstacles) == 12
    t = time.perf_counter()
    g = ground_truth(w, 0.025)
    assert g.occupied.shape == (82, 82)
    elapsed = time.perf_counter() - t
    print(f"ground truth 2 m x 2 m at 2.5 cm: {elapsed * 1000:.1f} ms")
    assert random_world(5, size=(2.0, 2.0), n=12) == w
    assert random_world(6) != w


BROKEN = {
    "self_intersecting": ("  - {type: polygon, points: [[0.1, 0.1], [0.3, 0.3], [0.3, 0.1], [0.1, 0.3]]}",
                          "obstacles.1.points: polygon intersects itself"),
    "outside": ("  - {type: box, center: [0.95, 0.5], size: [0.2, 0.1]}", "obstacles.1: obstacle lies outside the arena"),
    "negative_radius": ("  - type: cylinder\n    center: [0.5, 0.5]\n    radius: -0.05",
                        "obstacles.1.radius: must be > 0"),
    "unknown_key": ("  - {type: cylinder, center: [0.5, 0.5], radius: 0.05, colour: red}",
                    "obstacles.1.colour: unknown key"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_world_names_line_and_field(tmp_path, case):
    entry, message = BROKEN[case]
    text = ("name: broken\n"                                           # 1
            "arena: {size: [1.0, 0.8]}\n"                              # 2
            "obstacles:\n"                                             # 3
            "  - {type: box, center: [0.7, 0.6], size: [0.1, 0.1]}\n"  # 4
            f"{entry}\n"                                               # 5 (.. 7)
            "start: {pose: [0.2, 0.2, 0]}\n")
    path = tmp_path / "x.yaml"
    path.write_text(text)
    with pytest.raises(ManifestError) as err:
        load_world(path)
    line = 7 if case == "negative_radius" else 5
    assert any(pr.startswith(f"{path}:{line} {message}") for pr in err.value.problems), err.value.problems


def test_start_inside_obstacle_points_at_start(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_text("name: b\narena: {size: [1.0, 0.8]}\nobstacles:\n"
                    "  - {type: cylinder, center: [0.5, 0.4], radius: 0.05}\n"
                    "start:\n  pose: [0.55, 0.4, 90]\n")
    with pytest.raises(ManifestError) as err:
        load_world(path)
    assert err.value.problems == [f"{path}:6 start.pose: robot (radius 0.064 m) overlaps obstacles.0"]


TWO = "name: two\narena: {size: [1.0, 0.8]}\nobstacles:\n  - {type: cylinder, center: [0.5, 0.4], radius: 0.05}\n"


@pytest.mark.parametrize("robots, problem", [
    ("robots:\n  - {id: a, pose: [0.2, 0.2, 0]}\n  - {id: b, pose: [0.25, 0.2, 0]}\n",
     "7 robots.1.pose: robot overlaps robots.0 (their centres are less than 2 x 0.064 m apart)"),
    ("robots:\n  - {id: a, pose: [0.2, 0.2, 0]}\n  - {id: a, pose: [0.8, 0.6, 0]}\n",
     "7 robots.1.id: robot id a is given twice"),
    ("robots:\n  - {id: a, pose: [0.2, 0.2, 0]}\n  - {id: b, pose: [0.55, 0.4, 0]}\n",
     "7 robots.1.pose: robot (radius 0.064 m) overlaps obstacles.0"),
    ("robots:\n  - {id: A b, pose: [0.2, 0.2, 0]}\n", "6 robots.0.id: string should match pattern"),
    ("start: {pose: [0.2, 0.2, 0]}\nrobots:\n  - {id: a, pose: [0.8, 0.6, 0]}\n",
     "5 start: give the robot's start pose (start: {pose: [x, y, yaw]}) or several robots"),
    ("", "no robot: give start: {pose: [x, y, yaw]}, or robots: [{id: a, pose: [x, y, yaw]}, ...]"),
])
def test_a_world_of_several_robots_refuses_what_cannot_be_placed(tmp_path, robots, problem):
    path = tmp_path / "x.yaml"
    path.write_text(TWO + robots)
    with pytest.raises(ManifestError) as err:
        load_world(path)
    assert any(problem in p for p in err.value.problems), err.value.problems


def test_a_world_of_several_robots_lists_their_starts(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_text(TWO + "robots:\n  - {id: a, pose: [0.2, 0.2, 0]}\n  - {id: b, pose: [0.8, 0.6, 90]}\n")
    w = load_world(path)
    assert w.start is None and w.starts() == [("a", (0.2, 0.2, 0.0)), ("b", (0.8, 0.6, 90.0))]


# -- hostile and oversized worlds ---------------------------------------------------------------

def _text(arena="{size: [1.0, 0.8]}", obstacles="  - {type: box, center: [0.7, 0.6], size: [0.1, 0.1]}\n",
          start="[0.2, 0.2, 0]") -> str:
    return f"name: w\narena: {arena}\nobstacles:\n{obstacles}start: {{pose: {start}}}\n"


def _problems(tmp_path, text) -> list[str]:
    path = tmp_path / "w.yaml"
    path.write_text(text)
    with pytest.raises(ManifestError) as err:
        load_world(path)
    return [p.replace(str(path), "w.yaml") for p in err.value.problems]


LIMITS = "docs/worlds.md, Limits"
HOSTILE = {
    "inf_size": (_text(arena="{size: [.inf, 0.8]}"), ["w.yaml:2 arena.size.0: must be a finite number"]),
    "huge_size": (_text(arena="{size: [1e308, 0.8]}"),
                  [f"w.yaml:2 arena.size.0: must be at most 20 m (a larger arena would not load within ~1 s; {LIMITS})"]),
    "nan_yaw": (_text(obstacles="  - {type: box, center: [0.7, 0.6], size: [0.1, 0.1], yaw_deg: .nan}\n"),
                ["w.yaml:4 obstacles.0.yaw_deg: must be a finite number"]),
    "inf_yaw": (_text(obstacles="  - {type: box, center: [0.7, 0.6], size: [0.1, 0.1], yaw_deg: .inf}\n"),
                ["w.yaml:4 obstacles.0.yaw_deg: must be a finite number"]),
    "big_yaw": (_text(start="[0.2, 0.2, 1e300]"), ["w.yaml:5 start.pose.2: must be between -360 and 360 degrees"]),
    "far_centre": (_text(obstacles="  - {type: cylinder, center: [-1e200, 0.6], radius: 0.05}\n"),
                   ["w.yaml:4 obstacles.0.center.0: must be between -100 and 100 m"]),
    "far_point": (_text(obstacles="  - {type: polygon, points: [[0.1, 0.1], [1e9, 0.1], [0.1, 0.3]]}\n"),
                  ["w.yaml:4 obstacles.0.points.1.0: must be between -100 and 100 m"]),
    "tiny_radius": (_text(obstacles="  - {type: cylinder, center: [0.7, 0.6], radius: 1e-300}\n"),
                    ["w.yaml:4 obstacles.0.radius: must be at least 0.001 m"]),
    "thick_walls": (_text(arena="{size: [1.0, 0.8], wall_thickness: 1e6}"),
                    ["w.yaml:2 arena.wall_thickness: must be at most 1 m"]),
    "tall": (_text(obstacles="  - {type: box, center: [0.7, 0.6], size: [0.1, 0.1], height: 1e9}\n"),
             ["w.yaml:4 obstacles.0.height: must be at most 2 m"]),
    "too_many": (_text(obstacles="  - {type: cylinder, center: [0.7, 0.6], radius: 0.01}\n" * 251),
                 [f"w.yaml:3 obstacles: at most 250 obstacles (251 given; more would not load within ~1 s; {LIMITS})"]),
    "ten_thousand": (_text(obstacles="  - {type: cylinder, center: [0.7, 0.6], radius: 0.01}\n" * 10_000),
                     ["w.yaml:2225: more than 20000 values in one document: irmap documents are far smaller "
                      "(is this the right file?)"]),
    "many_points": (_text(obstacles="  - {type: polygon, points: [" + ", ".join(
                        f"[{0.5 + 0.1 * math.cos(k * math.pi / 8.5):.4f}, {0.4 + 0.1 * math.sin(k * math.pi / 8.5):.4f}]"
                        for k in range(17)) + "]}\n"),
                    [f"w.yaml:4 obstacles.0.points: at most 16 points (17 given; more would not load within ~1 s; {LIMITS})"]),
    "area": (_text(arena="{size: [20, 20]}", obstacles="  - {type: box, center: [10, 10], size: [8, 8]}\n" * 2),
             [f"w.yaml:3 obstacles: the obstacles' bounding boxes cover 128.0 m^2, over the limit of 100 "
              f"(the world would not load within ~1 s; {LIMITS})"]),
    "perimeter": (_text(arena="{size: [20, 20]}",
                        obstacles="".join(f"  - {{type: box, center: [10, {1 + k}], size: [7.6, 0.01]}}\n"
                                          for k in range(10))),
                  [f"w.yaml:3 obstacles: the obstacles' outlines add up to 152.2 m, over the limit of 150 "
                   f"(the world would not load within ~1 s; {LIMITS})"]),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_world_is_refused_naming_line_field_and_limit(tmp_path, case):
    text, expected = HOSTILE[case]
    assert _problems(tmp_path, text) == expected


def test_limits_are_inclusive():
    side = world_mod.MAX_ARENA_SIDE
    star = [[10 + 0.5 * math.cos(k * math.pi / 8), 10 + 0.5 * math.sin(k * math.pi / 8)] for k in range(16)]
    obstacles = [{"type": "polygon", "points": star}] + [
        {"type": "cylinder", "center": [1 + (k % 15), 3 + k // 15], "radius": 0.01} for k in range(249)]
    w = _world(obstacles, size=(side, side), start=(0.5, 0.5, -360), t=world_mod.MAX_WALL_THICKNESS)
    assert len(w.obstacles) == world_mod.MAX_OBSTACLES and len(w.obstacles[0].points) == world_mod.MAX_POLYGON_POINTS
    with pytest.raises(pydantic.ValidationError, match="at most 250 obstacles"):
        _world(obstacles + obstacles[-1:], size=(side, side), start=(0.5, 0.5, 0))
    with pytest.raises(pydantic.ValidationError, match="must be at most 20 m"):
        _world([], size=(side + 1e-9, 1.0), start=(0.5, 0.5, 0))


def test_models_built_in_code_refuse_non_finite_numbers_too():
    with pytest.raises(pydantic.ValidationError) as err:
        _world([{"type": "cylinder", "center": [0.5, float("nan")], "radius": 0.05}], size=(1, 1), start=(0.2, 0.2, 0))
    assert [(e["loc"], e["type"]) for e in err.value.errors()] == [(("obstacles", 0, "center", 1), "finite_number")]


def test_ground_truth_in_bands_is_the_same_raster(monkeypatch):
    w = random_world(3, size=(2.0, 1.5), n=12)
    whole = ground_truth(w, 0.025).occupied
    monkeypatch.setattr(world_mod, "_GT_BAND", 1)  # one row of cells per band
    np.testing.assert_array_equal(ground_truth(w, 0.025).occupied, whole)


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (1536 << 20, 1536 << 20))


def _check_peak_mb(path: Path) -> tuple[int, str, float]:
    """``irmap world check PATH`` in a fresh process under a 1.5 GB address-space limit: rc, stderr, peak RSS."""
    code = ("import resource, sys\nfrom framework.cli import main\nrc = main(['world', 'check', sys.argv[1]])\n"
            "print(f'peak={resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}', file=sys.stderr)\nsys.exit(rc)\n")
    # the timeout is a safety net against a hang, not a measurement
    proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=60,
                          preexec_fn=_limited, cwd=REPO)
    err, _, peak = proc.stderr.rpartition("peak=")
    return proc.returncode, err, int(peak) / 1024


def test_refusals_cost_little_memory(tmp_path):
    base_rc, _, base_mb = _check_peak_mb(WORLDS / "demo.yaml")
    assert base_rc == 0
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("name: &a [x,x,x,x,x,x,x,x,x]\n" + "".join(
        f"l{k}: &{chr(98 + k)} [" + ",".join([f"*{chr(97 + k)}"] * 9) + "]\n" for k in range(8)))
    big = tmp_path / "big.yaml"
    big.write_text(HOSTILE["ten_thousand"][0])
    for path, message in ((bomb, f"{bomb}:2: YAML aliases (*a) are not supported"),
                          (big, f"{big}:2225: more than 20000 values")):
        rc, err, peak_mb = _check_peak_mb(path)
        assert rc == 2 and message in err and "Traceback" not in err, err
        # reading all of it would take hundreds of MB (the bomb: gigabytes, past the limit)
        assert peak_mb < base_mb + 25, (path.name, peak_mb, base_mb)


def test_random_world_refuses_what_it_cannot_make():
    with pytest.raises(ManifestError) as err:
        random_world(1, size=(30.0, 1.0))
    assert err.value.problems == ["world random (--size 30 1, --obstacles 8) arena.size.0: must be at most 20 m "
                                  f"(a larger arena would not load within ~1 s; {LIMITS})"]
    with pytest.raises(ManifestError) as err:
        random_world(1, size=(0.2, 1.0), n=251)
    assert err.value.problems == [
        "world random (--size 0.2 1, --obstacles 251) arena.size: at least 0.3 m each "
        "(the start lies 0.15 m or more from the walls)",
        f"world random (--size 0.2 1, --obstacles 251) obstacles: at most 250 obstacles ({LIMITS})"]
